"""The sttr layout (FlyingThings3D as STTR reads it, with both views' occlusion masks) and the
middlebury layout's right-view ground truth, read by ports of STTR's own file finding and
decoding (tests/loaders/formats.py: sttr_flyingthings, sttr_middlebury) and compared with
open_dataset's values for every sample."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mfsgen.loaders.export import export
from mfsgen.loaders.exports.base import right_disparity
from mfsgen.loaders.reader import open_dataset
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, left_occlusion
from tests.helpers.shards import build_output
from tests.loaders.formats import exported_real_output, read_pfm, sttr_flyingthings, sttr_middlebury


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """A real output with occ.png and disp_right.exr, its samples, and its sttr export."""
    return exported_real_output(tmp_path_factory, "sttr", "FlyingThings3D")


def key_of(path: str) -> str:
    return path.rsplit("/", 1)[1].removesuffix(".png")


def test_sttr_finds_every_sample_with_its_values_and_occlusion(real):
    root, samples, dest, summary = real
    assert summary["written"] == len(samples) and not summary["notes"]
    found = sttr_flyingthings(str(dest))
    assert sorted(key_of(item["path"]) for item in found) == sorted(samples)
    for item in found:
        sample = samples[key_of(item["path"])]
        assert np.array_equal(item["left"], sample["left"]) and np.array_equal(item["right"], sample["right"])
        assert np.array_equal(item["occ_mask"], sample["occluded"])  # occ.png itself
        assert np.array_equal(item["occ_mask_right"], ~sample["covered"])  # no left pixel reaches them
        trained = ~item["trained_occ"]
        # STTR trains on the stored disparity where no occlusion masks it: exact (PFM)
        assert np.array_equal(item["disp"][trained], sample["disparity"][trained])
        assert trained.mean() > 0.5


def test_the_occlusion_of_an_output_without_occ_png_follows_occ_png_s_rule(real, tmp_path):
    root, samples, _, _ = real
    for sample in samples.values():  # the rule the export applies without occ.png gives occ.png
        right = np.where(sample["disparity_right"] > 0, sample["disparity_right"], np.nan)
        assert np.array_equal(left_occlusion(sample["disparity"], right, np.isfinite(right)), sample["occluded"])
    built = build_output(tmp_path / "out", 3, failed=(1,))
    export(built.root, tmp_path / "sttr", "sttr", progress=False)
    found = {key_of(item["path"]): item for item in sttr_flyingthings(str(tmp_path / "sttr"))}
    dataset = open_dataset(built.root)
    assert sorted(found) == [dataset.key(i) for i in range(len(dataset))]  # not the failed input
    for i in range(len(dataset)):
        sample = dataset[i]
        discontinuity = sample["provenance"]["settings"].get("discontinuity", DEFAULT_DISCONTINUITY)
        item, right = found[sample["key"]], right_disparity(sample["left"], sample["disparity"], discontinuity)
        assert np.array_equal(item["occ_mask"], left_occlusion(sample["disparity"], right, np.isfinite(right)))
        assert np.array_equal(item["occ_mask_right"], ~np.isfinite(right))
        stored = read_pfm(next((tmp_path / "sttr/disparity/TRAIN/mfsgen").glob(f"*/right/{sample['key']}.pfm")))
        assert (stored[~np.isfinite(right)] == 1e9).all()  # Scene Flow's none, which STTR's x + d > width marks occluded


def test_sttr_s_middlebury_reader_finds_the_right_view_s_ground_truth_at_every_level(real, tmp_path):
    root, samples, _, _ = real
    summary = export(root, tmp_path / "MiddEval3", "middlebury", progress=False)
    assert not summary["notes"]  # the output's own disp_right.exr
    for level in "FHQ":
        found = sttr_middlebury(str(tmp_path / "MiddEval3" / f"training{level}"))
        assert sorted(Path(item["path"]).parent.name for item in found) == sorted(samples)
        for item in found:
            sample = samples[Path(item["path"]).parent.name]
            stored = item["disp_right"]
            assert stored.shape == item["disp"].shape and np.isfinite(stored).mean() > 0.5
            assert not item["occ_mask_right"].any()  # a right pixel with a disparity is seen from the left
            if level == "F":
                assert np.array_equal(item["left"], sample["left"]) and np.array_equal(item["right"], sample["right"])
                assert np.array_equal(
                    np.nan_to_num(stored, posinf=0.0), sample["disparity_right"]
                )  # inf = none (0 in the member)
                assert np.array_equal(item["occ_mask"], sample["occluded"] & np.isfinite(item["disp"]))
