"""End-to-end runs of `mfsgen run` on generated photos with the built-in depth model."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from mfsgen.common.codecs import decode_exr
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import RunError, run
from mfsgen.shards.members import FIELDS
from tests.helpers.isal import printed_with_the_stream_address_taken
from tests.helpers.onnx_models import FOCAL_OUTPUT_SPEC, METRIC_WITHOUT_FOCAL_SPEC, NAN_ON_BLACK_SPEC
from tests.helpers.photos import photo, write_messy_folder, write_photos
from tests.helpers.shards import disparity_tolerance


def make_manifest(inputs, out, **sections):
    raw = {"name": "t", "seed": 7, "inputs": inputs, "output": {"dir": str(out), "samples_per_shard": 3}}
    raw["executor"] = {"backend": "loky", "n_jobs": 1}
    for key, value in sections.items():
        raw[key] = value
    return manifest_module.validate(raw)


def tar_bytes(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.tar"))}


def member_digests(out: Path) -> dict[str, str]:
    digests = {}
    for path in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                digests[member.name] = hashlib.sha256(tar.extractfile(member).read()).hexdigest()
    return digests


@pytest.fixture(scope="module")
def messy_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("messy")
    folder = write_messy_folder(tmp / "photos")
    out = tmp / "out"
    summary = run(make_manifest([{"path": str(folder)}], out), progress=False)
    return folder, out, summary


def test_every_input_is_a_sample_or_a_failure_row(messy_run):
    folder, out, summary = messy_run
    index = pq.read_table(out / "index.parquet").to_pylist()
    assert len(index) == 11 == summary["images"]
    by_source = {row["source"]: row for row in index}
    assert by_source["broken.jpg"]["status"] == "failed"
    assert by_source["broken.jpg"]["error"].startswith("decode:")
    assert by_source["tiny.png"]["error"].startswith("resize: image too small")
    ok = [row for row in index if row["status"] == "ok"]
    assert len(ok) == 9 == summary["ok"]
    assert summary["failures_by_stage"] == {"decode": 1, "resize": 1}
    assert [row["index"] for row in index] == list(range(11))
    for row in ok:
        assert row["width"] >= 608 and row["height"] >= 320
        assert row["model"] == "builtin" and len(row["model_sha256"]) == 64
        assert 50 <= row["scale"] <= 225
        assert row["background"] != row["source"]
    assert (out / "manifest.resolved.yaml").exists() and (out / "summary.json").exists()


def test_index_offsets_read_members_with_one_seek(messy_run):
    _, out, _ = messy_run
    rows = [r for r in pq.read_table(out / "index.parquet").to_pylist() if r["status"] == "ok"]
    rng = np.random.default_rng(0)
    for row in rng.choice(rows, size=5, replace=False):
        with tarfile.open(out / row["tar"]) as tar, open(out / row["tar"], "rb") as handle:
            for field in FIELDS:
                prefix = field.split(".")[0]
                handle.seek(row[f"{prefix}_offset"])
                data = handle.read(row[f"{prefix}_size"])
                assert data == tar.extractfile(f"{row['key']}.{field}").read()
                assert hashlib.sha256(data).hexdigest() == row[f"{prefix}_sha256"]


def test_members_decode_to_consistent_arrays(messy_run):
    _, out, _ = messy_run
    row = next(r for r in pq.read_table(out / "index.parquet").to_pylist() if r["status"] == "ok")
    with tarfile.open(out / row["tar"]) as tar:
        read = lambda field: tar.extractfile(f"{row['key']}.{field}").read()  # noqa: E731
        left = cv2.imdecode(np.frombuffer(read("left.png"), np.uint8), cv2.IMREAD_COLOR)
        disparity = decode_exr(read("disp.exr"))
        mask = cv2.imdecode(np.frombuffer(read("mask.png"), np.uint8), cv2.IMREAD_UNCHANGED)
        provenance = json.loads(read("json"))
    assert left.shape[:2] == disparity.shape == mask.shape == (row["height"], row["width"])
    assert disparity.dtype == np.float32 and np.isfinite(disparity).all()
    # disp_max is the synthesised map's; the stored one is rounded to the recorded precision
    assert disparity.max() == pytest.approx(row["disp_max"], rel=1e-5, abs=disparity_tolerance(provenance))
    assert provenance["source"] == row["source"] and provenance["seed"] == row["seed"]
    assert provenance["settings"]["fill"] == "background"
    resolved = yaml.safe_load((out / "manifest.resolved.yaml").read_text())
    assert provenance["encode"] == resolved["encode"] and set(resolved["encode"]) == {
        "png_encoder",
        "png_level",
        "disparity_precision",
        "optional_members",
    }


def test_webdataset_reads_the_shards(messy_run):
    webdataset = pytest.importorskip("webdataset")
    _, out, summary = messy_run
    urls = [str(p) for p in sorted((out / "shards").glob("*.tar"))]
    samples = list(webdataset.WebDataset(urls, shardshuffle=False))
    assert len(samples) == summary["ok"]
    assert all(set(s) >= {"__key__", *FIELDS} for s in samples)


def test_same_bytes_whatever_the_number_of_workers(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 5)
    one = run(make_manifest([{"path": str(folder)}], tmp_path / "one"), progress=False)
    two = run(make_manifest([{"path": str(folder)}], tmp_path / "two", executor={"n_jobs": 2}), progress=False)
    assert one["ok"] == two["ok"] == 5
    assert tar_bytes(tmp_path / "one") == tar_bytes(tmp_path / "two")
    assert pq.read_table(tmp_path / "one" / "index.parquet").equals(pq.read_table(tmp_path / "two" / "index.parquet"))


def test_rerun_skips_complete_shards_and_refuses_another_manifest(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 4)
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out")
    first = run(manifest, progress=False)
    again = run(manifest, progress=False)
    assert first["shards_processed"] == 2 and again["shards_processed"] == 0
    assert again["ok"] == 4
    other = make_manifest([{"path": str(folder)}], tmp_path / "out", seed=8)
    with pytest.raises(RunError, match="different manifest"):
        run(other, progress=False)
    assert run(other, overwrite=True, progress=False)["shards_processed"] == 2


def test_a_run_where_the_output_cannot_be_locked_goes_on_with_a_warning(tmp_path, monkeypatch, caplog):
    """Lustre without -o flock and some FUSE file systems have no flock: the run says so and
    goes on (before, it stopped with a bare "[Errno 38] Function not implemented")."""

    def unlockable(descriptor, operation):
        raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))

    write_photos(tmp_path / "photos", 2)
    manifest = make_manifest([{"path": str(tmp_path / "photos")}], tmp_path / "out", executor={"backend": "sequential"})
    monkeypatch.setattr("mfsgen.common.locking.fcntl.flock", unlockable)
    assert run(manifest, progress=False)["ok"] == 2
    assert "cannot be locked on its file system (Function not implemented): two runs" in caplog.text


def test_overwrite_never_empties_a_foreign_folder(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 1)
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("years of work")
    with pytest.raises(RunError, match="does not hold an mfsgen run"):
        run(make_manifest([{"path": str(folder)}], tmp_path / "precious"), overwrite=True, progress=False)
    assert (tmp_path / "precious" / "thesis.tex").exists()


def test_retry_failed_redoes_only_the_failed_rows(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 4)
    good = (folder / "photo_01.jpg").read_bytes()
    (folder / "photo_01.jpg").write_bytes(b"truncated")
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out")
    first = run(manifest, progress=False)
    assert first["failed"] == 1
    before = member_digests(tmp_path / "out")
    (folder / "photo_01.jpg").write_bytes(good)
    assert run(manifest, progress=False)["failed"] == 1  # a plain rerun keeps complete shards
    retried = run(manifest, retry_failed=True, progress=False)
    assert retried["failed"] == 0 and retried["shards_processed"] == 1
    after = member_digests(tmp_path / "out")
    assert {k: v for k, v in after.items() if not k.startswith("000000001.")} == before
    assert {f"000000001.{f}" for f in FIELDS} <= set(after)


def test_a_retry_failed_killed_while_it_rewrites_a_shard_resumes_to_the_uninterrupted_bytes(tmp_path, monkeypatch):
    """Killed mid-shard, the retry left the shard without its marker, and the resume made every
    sample of it anew: good samples that had drawn the unreadable file as a background drew it now."""
    from mfsgen.runner import shard as shard_module

    folder = tmp_path / "photos"
    write_photos(folder, 6)
    good = (folder / "photo_02.jpg").read_bytes()
    (folder / "photo_02.jpg").write_bytes(b"truncated")
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out", executor={"backend": "sequential"})
    assert run(manifest, progress=False)["failed"] == 1
    (folder / "photo_02.jpg").write_bytes(good)
    shutil.copytree(tmp_path / "out", tmp_path / "killed")
    assert run(manifest, retry_failed=True, progress=False)["failed"] == 0  # uninterrupted

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # the marker is gone, the tar not yet rewritten

    with monkeypatch.context() as patched:
        patched.setattr(shard_module, "_write_batches", killed)
        with pytest.raises(KeyboardInterrupt):
            run(manifest, out_dir=tmp_path / "killed", retry_failed=True, progress=False)
    assert run(manifest, out_dir=tmp_path / "killed", retry_failed=True, progress=False)["failed"] == 0
    assert tar_bytes(tmp_path / "killed") == tar_bytes(tmp_path / "out")


def test_limit_then_full_run(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 5)
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out")
    assert run(manifest, limit=3, progress=False)["images"] == 3  # one complete shard of 3
    full = run(manifest, progress=False)
    # Both shards are redone: the trial drew its backgrounds from 3 images, the full run from 5.
    assert full["images"] == 5 and full["shards_processed"] == 2
    reference = run(manifest, out_dir=tmp_path / "ref", progress=False)
    assert reference["ok"] == 5
    assert tar_bytes(tmp_path / "out") == tar_bytes(tmp_path / "ref")


def test_killed_run_resumes_to_the_same_result(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 8)
    manifest_path = tmp_path / "m.yaml"
    raw = {
        "name": "kill",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(tmp_path / "killed"), "samples_per_shard": 1},
        "executor": {"backend": "sequential", "n_jobs": 1},
    }
    manifest_path.write_text(json.dumps(raw))
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest_path), "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    marker = tmp_path / "killed" / "shards" / "000002_stats.json"
    deadline = time.monotonic() + 120
    while not marker.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert process.poll() is None, "the run finished before it could be killed"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    assert not (tmp_path / "killed" / "index.parquet").exists()
    # what the kill left is whole (written under temporary names, renamed once complete); a shard
    # without its marker (NNNNNN_stats.json, written last) is redone on resume
    for leftover in (tmp_path / "killed" / "shards").glob("0*"):
        if leftover.suffix == ".tar":
            with tarfile.open(leftover) as tar:
                assert tar.getnames()
        elif leftover.suffix == ".parquet":
            assert pq.read_table(leftover).num_rows == 1

    resumed = subprocess.run(command, capture_output=True, text=True, check=True)
    assert "output:" in resumed.stdout
    reference = run(manifest_module.validate(raw), out_dir=tmp_path / "reference", progress=False)
    assert reference["ok"] == 8
    assert tar_bytes(tmp_path / "killed") == tar_bytes(tmp_path / "reference")
    assert pq.read_table(tmp_path / "killed" / "index.parquet").equals(pq.read_table(tmp_path / "reference" / "index.parquet"))


def test_dask_backend_gives_the_same_shards(tmp_path):
    pytest.importorskip("dask.distributed")
    folder = tmp_path / "photos"
    write_photos(folder, 4)
    local = run(make_manifest([{"path": str(folder)}], tmp_path / "loky"), progress=False)
    dask = run(
        make_manifest([{"path": str(folder)}], tmp_path / "dask", executor={"backend": "dask", "n_jobs": 2}),
        progress=False,
    )
    assert local["ok"] == dask["ok"] == 4
    assert tar_bytes(tmp_path / "loky") == tar_bytes(tmp_path / "dask")


def test_depth_cache_is_reused_by_a_run_with_other_settings(tmp_path):
    from mfsgen.common.codecs import encode_exr

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    cache = tmp_path / "cache"
    depth = {"model": "builtin", "cache": True, "cache_dir": str(cache)}
    run(make_manifest([{"path": str(folder)}], tmp_path / "a", depth=depth), progress=False)
    rows = pq.read_table(tmp_path / "a" / "index.parquet").to_pylist()
    cached = [Path(r["depth_cache"]) for r in rows]
    assert all(p.is_file() and p.is_relative_to(cache) for p in cached)
    # Replace one cached map by a known one: a second run must use it instead of inferring again.
    height, width = rows[0]["height"], rows[0]["width"]
    known = np.tile(np.linspace(1.0, 2.0, width, dtype=np.float32), (height, 1))
    cached[0].write_bytes(encode_exr(known))
    run(
        make_manifest([{"path": str(folder)}], tmp_path / "b", depth=depth, synthesis={"sharpen": False, "rule": "released"}),
        progress=False,
    )
    row = pq.read_table(tmp_path / "b" / "index.parquet").to_pylist()[0]
    with tarfile.open(tmp_path / "b" / row["tar"]) as tar:
        disparity = decode_exr(tar.extractfile(f"{row['key']}.disp.exr").read())
        provenance = json.loads(tar.extractfile(f"{row['key']}.json").read())
    assert disparity_tolerance(provenance) > 0  # the default precision rounds
    np.testing.assert_allclose(disparity, known / 2.0 * row["scale"], rtol=1e-5, atol=disparity_tolerance(provenance))


def test_online_reads_a_shared_depth_cache_of_a_run_and_of_its_merge(tmp_path):
    """A row's depth_cache below an absolute depth.cache_dir is read where it is, by the run's
    folder and by a merge of it (which leaves such a cache in place), not below the folder."""
    from mfsgen.loaders.reader import open_dataset
    from mfsgen.runner.merge import merge

    depth = {"model": "builtin", "cache": True, "cache_dir": str(tmp_path / "cache")}
    for part, seed in (("a", 0), ("b", 2)):
        write_photos(tmp_path / f"photos_{part}", 2, start_seed=seed)
        run(make_manifest([{"path": str(tmp_path / f"photos_{part}")}], tmp_path / part, depth=depth), progress=False)
    merge([tmp_path / "a", tmp_path / "b"], tmp_path / "merged")
    for out in (tmp_path / "a", tmp_path / "merged"):
        ds = open_dataset(out)
        for i in range(len(ds)):
            cached = Path(ds.index["depth_cache"][i].as_py())
            np.testing.assert_array_equal(ds.depth(i), decode_exr(cached.read_bytes()))


def test_a_model_that_does_not_match_its_spec_fails_before_any_image(tmp_path):
    from tests.helpers.onnx_models import make_midas_small_like

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    model = make_midas_small_like(tmp_path / "midas.onnx")
    spec = {
        "input": "image",
        "normalisation": "none",
        "output_kind": "inverse_depth",
        "size": {"policy": "fixed", "size": [256, 256]},
    }
    depth = {"model": str(model), "spec": spec}
    with pytest.raises(RunError, match="depth:.*image"):
        run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth), progress=False)
    assert not (tmp_path / "out").exists()  # the folder it made, with nothing but its lock, is gone
    (tmp_path / "kept").mkdir()
    with pytest.raises(RunError, match="depth:.*image"):
        run(make_manifest([{"path": str(folder)}], tmp_path / "kept", depth=depth), progress=False)
    assert [p.name for p in (tmp_path / "kept").iterdir()] == [".lock"]  # the user's folder stays, with the lock


def test_unpulled_zoo_model_says_how_to_pull_it(tmp_path, monkeypatch):
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "empty-cache"))
    folder = tmp_path / "photos"
    write_photos(folder, 1)
    with pytest.raises(RunError, match="mfsgen models pull midas_v21_small"):
        run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth={"model": "midas_v21_small"}), progress=False)


def test_precomputed_pixel_disparity_is_used_as_is(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    maps = tmp_path / "gt"
    maps.mkdir()
    for i in range(2):
        # a smooth ground-truth-like map at the image's size: 20 px at the top to 60 px at the bottom
        np.save(maps / f"photo_{i:02d}.npy", np.repeat(np.linspace(20, 60, 400, dtype=np.float32)[:, None], 640, 1))
    depth = {"model": "precomputed", "precomputed": {"pattern": str(maps / "{stem}.npy"), "kind": "disparity"}}
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth), progress=False)
    assert summary["ok"] == 2
    row = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()[0]
    assert row["model"] == "precomputed"
    assert row["disp_min"] == pytest.approx(20, abs=0.05) and row["disp_max"] == pytest.approx(60, abs=0.05)
    assert row["scale"] == pytest.approx(60, abs=0.05)  # no random scale was drawn


def test_a_kitti_disparity_png_s_zeros_are_no_value_and_a_sparse_map_is_refused(tmp_path):
    """KITTI's 16-bit disparity PNGs store 256 x pixels, 0 where there is no measurement: a 0 was read
    as infinitely far (64 % of a LiDAR map's target a false 0 px, its right view a speckle)."""
    folder, maps = tmp_path / "photos", tmp_path / "gt"
    write_photos(folder, 2)
    maps.mkdir()
    dense = np.repeat(np.round(256 * np.linspace(20, 60, 400))[:, None], 640, 1).astype(np.uint16)
    dense[:40] = 0  # the top tenth without a return: filled, not 0 px
    sparse = dense.copy()
    sparse[np.random.default_rng(0).random(sparse.shape) < 0.7] = 0
    for name, values in (("photo_00", dense), ("photo_01", sparse)):
        cv2.imwrite(str(maps / f"{name}.png"), values)
    files = {"pattern": str(maps / "{stem}.png"), "kind": "disparity", "scale": 1 / 256}
    run(
        make_manifest([{"path": str(folder)}], tmp_path / "out", depth={"model": "precomputed", "precomputed": files}),
        progress=False,
    )
    rows = {r["source"]: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    # the top rows take the farthest value there is, the first row measured: not 0 px
    assert rows["photo_00.jpg"]["status"] == "ok" and rows["photo_00.jpg"]["disp_min"] == pytest.approx(
        20 + 40 * 40 / 399, abs=0.2
    )
    assert rows["photo_01.jpg"]["error_code"] == "depth.invalid"
    assert "has a value at 27 % of its pixels, under the 50 % of depth.precomputed.max_holes 0.5" in rows["photo_01.jpg"]["error"]


def test_precomputed_files_a_pattern_gives_several_images_are_failure_rows(tmp_path):
    folder = tmp_path / "drives"  # KITTI-like: every drive's frames are 0000.jpg, 0001.jpg...
    write_photos(folder / "drive_a", 2)
    write_photos(folder / "drive_b", 1, start_seed=5)
    maps = tmp_path / "gt"
    maps.mkdir()
    for i in range(2):
        np.save(maps / f"photo_{i:02d}.npy", np.repeat(np.linspace(20, 60, 400, dtype=np.float32)[:, None], 640, 1))
    depth = {"model": "precomputed", "precomputed": {"pattern": str(maps / "{stem}.npy"), "kind": "disparity"}}
    run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth), progress=False)
    rows = {r["source"]: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    assert rows["drive_a/photo_01.jpg"]["status"] == "ok"  # its file is its own
    for source, other in (
        ("drive_a/photo_00.jpg", "drive_b/photo_00.jpg (input 2)"),
        ("drive_b/photo_00.jpg", "drive_a/photo_00.jpg (input 0)"),
    ):
        assert rows[source]["error_code"] == "depth.ambiguous"
        assert f"gives this image the same file as {other}: name the files by {{relpath}}" in rows[source]["error"]


def test_an_unexpected_error_on_one_image_becomes_a_failure_row(tmp_path, monkeypatch):
    from mfsgen.images.step import ImageLoader

    folder = tmp_path / "photos"
    write_photos(folder, 3)
    real_load = ImageLoader.load

    def failing_load(self, item, **options):  # the images step's loader hits a decoder bug on one file
        if item.source == "photo_01.jpg":
            raise RuntimeError("decoder exploded")
        return real_load(self, item, **options)

    monkeypatch.setattr(ImageLoader, "load", failing_load)
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", executor={"backend": "sequential"}), progress=False)
    assert summary["ok"] == 2
    assert summary["failures_by_reason"] == {"images: unexpected RuntimeError: decoder exploded": 1}
    assert summary["failures_by_code"] == {"images.unexpected": 1}
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert [r["error_code"] for r in rows if r["status"] == "failed"] == ["images.unexpected"]
    assert all(r["background"] != "photo_01.jpg" for r in rows if r["status"] == "ok")


def test_a_model_returning_nan_for_one_image_makes_only_that_row_fail(tmp_path):
    from tests.helpers.onnx_models import make_nan_on_black_model

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    cv2.imwrite(str(folder / "photo_black.png"), np.zeros((400, 640, 3), np.uint8))
    spec = NAN_ON_BLACK_SPEC
    depth = {"model": str(make_nan_on_black_model(tmp_path / "nan.onnx")), "spec": spec, "batch_size": 3}
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth), progress=False)
    rows = {r["source"]: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    assert rows["photo_black.png"]["status"] == "failed"
    assert rows["photo_black.png"]["error"] == "depth: depth model returned NaN"
    assert summary["ok"] == 2 and rows["photo_00.jpg"]["model_sha256"]


def test_online_training_from_a_real_run_with_the_depth_cache(tmp_path):
    torch_loader = pytest.importorskip("mfsgen.loaders.torch")
    folder = tmp_path / "photos"
    write_photos(folder, 3)
    depth = {"model": "builtin", "cache": True}
    run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth), progress=False)
    dataset = torch_loader.MfsDataset(tmp_path / "out", online=True, seed=0)
    first = dataset[0]
    dataset.set_epoch(1)
    second = dataset[0]
    assert first["left"].shape == (3, 320, 608) and first["disparity"].shape == (320, 608)
    assert not np.array_equal(first["disparity"].numpy(), second["disparity"].numpy())  # a fresh scale
    offline = torch_loader.MfsDataset(tmp_path / "out", online=False, seed=0)
    assert len(offline) == len(dataset) == 3


def test_dask_backend_at_a_scheduler_address(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster:
        executor = {"backend": "dask", "address": cluster.scheduler_address}
        summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", executor=executor), progress=False)
    assert summary["ok"] == 2
    reference = run(make_manifest([{"path": str(folder)}], tmp_path / "ref"), progress=False)
    assert reference["ok"] == 2
    assert tar_bytes(tmp_path / "out") == tar_bytes(tmp_path / "ref")


def test_summary_counts_images_per_dataset_and_warns_about_incomplete_recipes(tmp_path, caplog):
    coco = tmp_path / "coco"
    write_photos(coco / "train2017", 2)
    summary = run(make_manifest([{"path": str(coco), "recipe": "coco2017"}], tmp_path / "out"), progress=False)
    assert summary["datasets"] == {"coco2017": {"images": 2, "paper_count": 118_287}}
    assert "recipe coco2017 listed 2 images" in caplog.text


def test_a_recipe_whose_list_names_files_that_are_not_there_is_warned_of(caplog):
    from mfsgen.runner.run import _dataset_counts
    from mfsgen.sources.listing import InputImage

    # DIW's CSV lists 415,772 images; a partial download holds 2 of them: the rest are list.missing rows
    inputs = [InputImage(i, "/data/diw", f"{i}.jpg", "diw", *(("gone", "list.missing") if i > 1 else ())) for i in range(415_000)]
    datasets = _dataset_counts([{"path": "/data/diw", "recipe": "diw"}], inputs, limited=False)
    assert datasets == {"diw": {"images": 415_000, "paper_count": 415_772}}  # the summary's count is unchanged
    assert "recipe diw listed 2 images under /data/diw (and 414998 entries the listing rules out" in caplog.text


@pytest.mark.parametrize(
    ("depth", "given"),
    [
        ({}, "depth.model builtin (relative depth)"),
        (
            {"model": "precomputed", "precomputed": {"pattern": "/nowhere/{stem}.npy", "kind": "depth"}},
            "depth.precomputed.kind depth",
        ),
    ],
)
def test_metric_rule_with_relative_depth_stops_before_any_image(tmp_path, depth, given):
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth, synthesis={"rule": "metric"})
    with pytest.raises(RunError, match=f"synthesis.rule: 'metric' .* needs depth in metres, and {re.escape(given)} gives none"):
        run(manifest, progress=False)
    assert not (tmp_path / "out" / "shards").exists()  # before any image: every one would fail as synthesis.invalid


def test_metric_rule_takes_the_focal_length_from_exif_else_the_fov(tmp_path):
    from PIL import Image

    from mfsgen.depth.onnx_model import load_depth_model
    from tests.helpers.onnx_models import make_metric_like

    folder = tmp_path / "photos"
    folder.mkdir()
    exif = Image.Exif()
    exif[0x8769] = {0xA405: 26}  # FocalLengthIn35mmFilm, as a phone writes it
    for seed, name, tags in ((3, "exif.jpg", exif.tobytes()), (4, "plain.jpg", b"")):
        Image.fromarray(cv2.cvtColor(photo(seed), cv2.COLOR_BGR2RGB)).save(folder / name, quality=95, exif=tags)
    model = make_metric_like(tmp_path / "metric.onnx")
    depth = {"model": str(model), "spec": METRIC_WITHOUT_FOCAL_SPEC}
    synthesis = {"rule": "metric", "baseline": [0.1, 0.2], "fill": "black", "sharpen": False, "fov": 60.0}
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth, synthesis=synthesis), progress=False)
    assert summary["ok"] == 2
    rows = {r["source"]: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    # 640 x 400 stays as it is: 26 mm on the 43.27 mm full-frame diagonal is 26 / 43.27 of 754.7 px.
    assert rows["exif.jpg"]["focal_source"] == "exif"
    assert rows["exif.jpg"]["focal_px"] == pytest.approx(26 * np.hypot(640, 400) / 43.2666, rel=1e-5)
    assert rows["plain.jpg"]["focal_source"] == "fov"
    assert rows["plain.jpg"]["focal_px"] == pytest.approx(320 / np.tan(np.radians(30)), rel=1e-6)
    network = load_depth_model(depth, threads=1)
    for row in rows.values():
        with tarfile.open(tmp_path / "out" / row["tar"]) as tar:
            png = np.frombuffer(tar.extractfile(f"{row['key']}.left.png").read(), np.uint8)
            left = cv2.cvtColor(cv2.imdecode(png, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            disparity = decode_exr(tar.extractfile(f"{row['key']}.disp.exr").read())
            provenance = json.loads(tar.extractfile(f"{row['key']}.json").read())
        assert provenance["stats"]["focal_source"] == row["focal_source"]
        metres = network.predict([left])[0].depth
        expected = row["focal_px"] * row["baseline"] / metres  # d = f B / Z
        np.testing.assert_allclose(disparity, expected, rtol=1e-5, atol=disparity_tolerance(provenance))


def test_metric_rule_with_a_point_map_model_uses_its_fitted_focal_over_exif(tmp_path):
    from PIL import Image

    from mfsgen.depth import zoo
    from tests.helpers.onnx_models import MOGE_FOCAL, make_moge2_like

    folder = tmp_path / "photos"
    folder.mkdir()
    exif = Image.Exif()
    exif[0x8769] = {0xA405: 26}
    Image.fromarray(cv2.cvtColor(photo(5), cv2.COLOR_BGR2RGB)).save(folder / "exif.jpg", quality=95, exif=exif.tobytes())
    depth = {"model": str(make_moge2_like(tmp_path / "moge.onnx")), "spec": zoo.ZOO["moge2_vits"].spec, "cache": True}
    manifest = make_manifest(
        [{"path": str(folder)}], tmp_path / "out", depth=depth, synthesis={"rule": "metric", "fill": "black"}
    )
    assert run(manifest, progress=False)["ok"] == 1
    (row,) = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    # The 640 x 400 photo runs at 826 x 518 (x14): the graph's camera, 1.2 half diagonals there, in image pixels.
    assert row["focal_source"] == "model" and row["inference_size"] == "826x518"
    assert row["focal_px"] == pytest.approx(MOGE_FOCAL * np.hypot(826, 518) / 2 * 640 / 826, rel=1e-4)
    # Under focal: exif the photo's own 26 mm equivalent is used instead.
    exif_manifest = make_manifest(
        [{"path": str(folder)}], tmp_path / "exif", depth=depth, synthesis={"rule": "metric", "fill": "black", "focal": "exif"}
    )
    assert run(exif_manifest, progress=False)["ok"] == 1
    (row,) = pq.read_table(tmp_path / "exif" / "index.parquet").to_pylist()
    assert row["focal_source"] == "exif" and row["focal_px"] == pytest.approx(26 * np.hypot(640, 400) / 43.2666, rel=1e-5)


def test_metric_rule_from_a_model_with_a_focal_output(tmp_path):
    from tests.helpers.onnx_models import make_focal_output_like

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    model = make_focal_output_like(tmp_path / "depth_pro_like.onnx", size=56, focal=50.0)
    spec = FOCAL_OUTPUT_SPEC
    depth = {"model": str(model), "spec": spec}
    synthesis = {"rule": "metric", "baseline": [0.1, 0.2], "fill": "black"}
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth, synthesis=synthesis), progress=False)
    assert summary["ok"] == 2
    for row in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist():
        # 50 px at the 56-px input's scale is 50 x 640 / 56 px of the 640-px wide image.
        assert row["focal_px"] == pytest.approx(50 * 640 / 56, rel=1e-6) and row["focal_source"] == "model"
        assert 0.1 * 0.99 <= row["baseline"] <= 0.2
        # The model's depth is >= 1 m, so no disparity exceeds f B / 1 m.
        assert 0 < row["disp_max"] <= row["focal_px"] * row["baseline"] * 1.0001
    plain = run(make_manifest([{"path": str(folder)}], tmp_path / "plain", depth=depth), progress=False)
    assert plain["ok"] == 2
    assert all(r["baseline"] is None for r in pq.read_table(tmp_path / "plain" / "index.parquet").to_pylist())


@pytest.mark.parametrize("threads", [1, 3])
def test_executor_threads_sets_the_threads_of_each_worker(tmp_path, threads):
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    before = cv2.getNumThreads()
    try:
        manifest = make_manifest(
            [{"path": str(folder)}], tmp_path / "out", executor={"backend": "sequential", "threads": threads}
        )
        assert run(manifest, progress=False)["ok"] == 2
        assert cv2.getNumThreads() == threads  # the sequential backend's worker is this process
    finally:
        cv2.setNumThreads(before)


def test_same_bytes_whatever_the_cores(tmp_path, monkeypatch):
    # ONNX Runtime's floats depend on its thread count (this Softplus head's map of a 640 x 400
    # photo, 416 x 256 in the network, differs between 1 and 3 threads), so the count must come
    # from the manifest, not from the cores of the machine.
    from tests.helpers.onnx_models import CONV_DEPTH_SPEC, make_conv_depth_like

    folder = tmp_path / "photos"
    write_photos(folder, 2)
    model = make_conv_depth_like(tmp_path / "conv.onnx")
    sections = {
        "executor": {"backend": "sequential", "n_jobs": 1},
        "depth": {"model": str(model), "spec": CONV_DEPTH_SPEC, "batch_size": 1},
        "encode": {"disparity_precision": "exact"},
    }
    for cores in (1, 3):
        monkeypatch.setattr("mfsgen.runner.run.usable_cores", lambda cores=cores: cores)
        assert run(make_manifest([{"path": str(folder)}], tmp_path / f"cores{cores}", **sections), progress=False)["ok"] == 2
    assert member_digests(tmp_path / "cores1") == member_digests(tmp_path / "cores3")


def test_shard_indexes_are_snappy_and_the_merged_index_zstd(messy_run):
    _, out, _ = messy_run

    def compression(path):
        return pq.ParquetFile(path).metadata.row_group(0).column(0).compression

    shard_indexes = sorted((out / "shards").glob("*.parquet"))
    assert shard_indexes and {compression(p) for p in shard_indexes} == {"SNAPPY"}
    assert compression(out / "index.parquet") == "ZSTD"


def test_the_isal_encoder_writes_the_same_pixels_and_records_itself(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 3)
    outs = {}
    for encoder in ("libdeflate", "isal"):
        outs[encoder] = tmp_path / encoder
        manifest = make_manifest([{"path": str(folder)}], outs[encoder], encode={"png_encoder": encoder})
        assert run(manifest, progress=False)["ok"] == 3
    decoded = {}
    for encoder, out in outs.items():
        members = {}
        for path in sorted((out / "shards").glob("*.tar")):
            with tarfile.open(path) as tar:
                members |= {m.name: tar.extractfile(m).read() for m in tar.getmembers()}
        decoded[encoder] = members
    names = sorted(decoded["isal"])
    assert names == sorted(decoded["libdeflate"]) and len(names) == 3 * len(FIELDS)
    for name in names:
        isal, libdeflate = decoded["isal"][name], decoded["libdeflate"][name]
        if name.endswith(".png"):
            assert isal != libdeflate  # each deflated by its own library ...
            flags = cv2.IMREAD_UNCHANGED
            np.testing.assert_array_equal(
                cv2.imdecode(np.frombuffer(isal, np.uint8), flags), cv2.imdecode(np.frombuffer(libdeflate, np.uint8), flags)
            )
        elif name.endswith(".exr"):
            np.testing.assert_array_equal(decode_exr(isal), decode_exr(libdeflate))  # ... to the same pixels
        elif name.endswith(".json"):
            assert json.loads(isal)["encode"]["png_encoder"] == "isal"


def test_an_isal_encoder_that_cannot_map_its_stream_stops_the_run_before_any_image():
    printed = printed_with_the_stream_address_taken("""
from mfsgen.shards.step import EncodeSettings, EncodeStep
print(EncodeStep.problems(EncodeSettings()), EncodeStep.problems(EncodeSettings(png_encoder="libdeflate")))
""")
    assert printed.startswith("['encode.png_encoder: the isal encoder needs") and printed.rstrip().endswith("[]")


def test_a_run_of_more_workers_than_usable_cores_warns_before_any_image(tmp_path, monkeypatch, caplog):
    write_photos(tmp_path / "photos", 2)
    monkeypatch.setattr("mfsgen.runner.run.usable_cores", lambda: 1)
    manifest = make_manifest([{"path": str(tmp_path / "photos")}], tmp_path / "out", executor={"backend": "loky", "n_jobs": 2})
    assert run(manifest, progress=False)["ok"] == 2
    assert "executor.n_jobs 2 is above the 1 cores this process may use" in caplog.text
