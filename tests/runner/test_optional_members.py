"""Optional members chosen in the pipeline: occ.png (left pixels the right view does not see) and
disp_right.exr (right-view disparity), exposed by the index and the reader."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.photos import write_photos


def test_optional_members_are_written_indexed_and_read(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 3)
    raw = {
        "name": "o",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(tmp_path / "out")},
        "executor": {"backend": "sequential"},
    }
    manifest = manifest_module.validate(
        raw, assignments=["encode.optional_members=[occ.png, disp_right.exr]", "encode.disparity_precision=exact"]
    )
    assert run(manifest, progress=False)["ok"] == 3
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert all(r["occ_size"] > 0 and r["disp_right_size"] > 0 for r in rows)
    dataset = open_dataset(tmp_path / "out", verify=True)
    assert dataset.fields[-2:] == ("occ.png", "disp_right.exr")
    sample = dataset[0]
    disparity, right_disparity, occluded = sample["disparity"], sample["disparity_right"], sample["occluded"]
    height, width = disparity.shape
    ys, xs = np.nonzero(~occluded)
    target = np.rint(xs - disparity[ys, xs]).astype(int)
    # a visible left pixel lands inside the right view, on the surface it belongs to
    assert target.min() >= 0 and target.max() < width
    assert np.abs(right_disparity[ys, target] - disparity[ys, xs]).max() <= 2.0
    # the right border strip the warp cannot reach has no left pixel in view
    assert occluded[:, : int(np.ceil(disparity.max()))].any()
    assert 0.0 < occluded.mean() < 0.5


def test_outputs_without_optional_members_read_as_before(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 1)
    raw = {
        "name": "o",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(tmp_path / "out")},
        "executor": {"backend": "sequential"},
    }
    run(manifest_module.validate(raw), progress=False)
    dataset = open_dataset(tmp_path / "out")
    assert "occluded" not in dataset[0] and dataset.fields == ("left.png", "right.png", "disp.exr", "mask.png", "json")


def test_optional_members_come_from_their_producers_in_the_members_table(monkeypatch):
    from mfsgen.shards import members
    from mfsgen.shards.step import EncodeSettings
    from mfsgen.synthesis.warp import left_occlusion, warp_with_zbuffer

    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)
    disparity = np.full((12, 20), 3.0, np.float32)
    disparity[4:8, 6:12] = 6.0
    warp = warp_with_zbuffer(left, disparity)
    calls = []
    monkeypatch.setattr(members, "warp_with_zbuffer", lambda *a, **k: calls.append(1) or warp_with_zbuffer(*a, **k))
    confidence = rng.random((12, 20), dtype=np.float32)
    views = members.SampleViews(
        left, disparity, warp.covered, None, {"depth_confidence": confidence}
    )  # the method kept no right-view disparity
    values = members.produce_optional(members.optional_fields(), views)
    assert len(calls) == 1  # one warp, shared by both producers
    np.testing.assert_array_equal(values["disp_right.exr"], warp.right_disparity)
    np.testing.assert_array_equal(values["occ.png"], left_occlusion(disparity, warp.right_disparity, warp.covered))
    np.testing.assert_array_equal(values["conf.png"], confidence)
    # every optional member tells loaders how to move it, and the encode setting lists exactly these
    assert all(m.view in ("left", "right") and m.resample for m in members.optional_members())
    assert EncodeSettings(optional_members=members.optional_fields()).optional_members == members.optional_fields()
    with pytest.raises(ValueError, match="disp.exr is not an optional member"):
        members.produce_optional(["disp.exr"], views)
