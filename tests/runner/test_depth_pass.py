"""executor.depth: pass: one session in the main process fills the depth cache ahead of the workers.

Forced on the CPU it must write the bytes of an inline run: the same tars, the same index rows.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.depth import onnx_model
from mfsgen.depth import step as depth_step
from mfsgen.depth.cache import load_cached_with_focal, store_cached
from mfsgen.depth.depth_pass import resolve_mode
from mfsgen.onnx import runtime
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import RunError, run
from tests.helpers.onnx_models import (
    FOCAL_OUTPUT_SPEC,
    NAN_ON_BLACK_SPEC,
    make_focal_output_like,
    make_nan_on_black_model,
)
from tests.helpers.photos import write_messy_folder, write_photos
from tests.runner.test_runner import make_manifest, tar_bytes


def index_rows(out):
    return pq.read_table(out / "index.parquet")


def assert_same_output(a, b):
    assert tar_bytes(a) == tar_bytes(b)
    assert index_rows(a).equals(index_rows(b))


def test_pass_writes_the_bytes_of_an_inline_run_failures_included(tmp_path):
    folder = write_messy_folder(tmp_path / "photos")
    cv2.imwrite(str(folder / "photo_black.png"), np.zeros((400, 640, 3), np.uint8))
    depth = {"model": str(make_nan_on_black_model(tmp_path / "nan.onnx")), "spec": NAN_ON_BLACK_SPEC, "batch_size": 3}
    inputs = [{"path": str(folder)}]
    inline = run(make_manifest(inputs, tmp_path / "inline", depth=depth, executor={"backend": "sequential"}), progress=False)
    passed = run(make_manifest(inputs, tmp_path / "pass", depth=depth, executor={"n_jobs": 2, "depth": "pass"}), progress=False)
    assert inline["depth"] == {"mode": "inline"} and passed["depth"]["mode"] == "pass"
    assert passed["depth"]["images"] == 12  # every input once, in the one process
    assert_same_output(tmp_path / "inline", tmp_path / "pass")
    rows = {r["source"]: r for r in index_rows(tmp_path / "pass").to_pylist()}
    assert rows["photo_black.png"]["error_code"] == "depth.invalid"
    assert rows["broken.jpg"]["status"] == "failed" and passed["ok"] == inline["ok"] == 9
    assert all(r["depth_cache"] is None for r in rows.values())
    # the transport cache and its markers are gone once every shard is complete
    assert not (tmp_path / "pass" / "depth_pass").exists()
    assert not list((tmp_path / "pass" / "shards").glob("*_depth.json"))


def test_retry_failed_passes_only_the_rows_it_redoes(tmp_path):
    folder = write_messy_folder(tmp_path / "photos")
    depth = {"model": str(make_nan_on_black_model(tmp_path / "nan.onnx")), "spec": NAN_ON_BLACK_SPEC}
    manifest = make_manifest(
        [{"path": str(folder)}], tmp_path / "out", depth=depth, executor={"backend": "sequential", "depth": "pass"}
    )
    first = run(manifest, progress=False)
    tars, rows = tar_bytes(tmp_path / "out"), index_rows(tmp_path / "out")
    again = run(manifest, retry_failed=True, progress=False)
    assert first["failed"] == 2 and again["depth"]["images"] == 2  # broken.jpg and tiny.png, again
    assert tar_bytes(tmp_path / "out") == tars and index_rows(tmp_path / "out").equals(rows)


def test_pass_keeps_a_model_focal_length_exactly(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    depth = {"model": str(make_focal_output_like(tmp_path / "focal.onnx", size=56, focal=50.3)), "spec": FOCAL_OUTPUT_SPEC}
    synthesis = {"rule": "metric", "baseline": [0.1, 0.2], "fill": "black"}
    for mode in ("inline", "pass"):
        executor = {"backend": "sequential", "depth": mode}
        run(
            make_manifest([{"path": str(folder)}], tmp_path / mode, depth=depth, synthesis=synthesis, executor=executor),
            progress=False,
        )
    assert_same_output(tmp_path / "inline", tmp_path / "pass")


def test_pass_with_the_depth_cache_loads_the_network_once_and_keeps_the_maps(tmp_path, monkeypatch):
    folder = tmp_path / "photos"
    write_photos(folder, 4)
    depth = {"model": "builtin", "cache": True}
    inputs = [{"path": str(folder)}]
    run(make_manifest(inputs, tmp_path / "inline", depth=depth, executor={"backend": "sequential"}), progress=False)

    def no_network(*args, **kwargs):
        raise AssertionError("a shard task loaded the depth network")

    monkeypatch.setattr(depth_step, "NetworkSource", no_network)  # what DepthStep would make in a worker
    before = runtime.sessions_created()
    summary = run(
        make_manifest(inputs, tmp_path / "pass", depth=depth, executor={"backend": "sequential", "depth": "pass"}),
        progress=False,
    )
    assert runtime.sessions_created() - before == 1
    assert summary["ok"] == 4
    assert_same_output(tmp_path / "inline", tmp_path / "pass")
    rows = index_rows(tmp_path / "pass").to_pylist()
    assert all(r["depth_cache"].startswith("depth_cache/") for r in rows)  # the user's cache: kept, named
    markers = sorted((tmp_path / "pass" / "shards").glob("*_depth.json"))
    assert [m.name for m in markers] == ["000000_depth.json", "000001_depth.json"]
    assert json.loads(markers[0].read_text())["cache_dir"] == "depth_cache"


def test_a_map_missing_from_the_cache_fails_only_its_sample(tmp_path, monkeypatch):
    folder = tmp_path / "photos"
    write_photos(folder, 3)
    stored = []

    def store_all_but_the_first(self, prediction, path):
        stored.append(path)
        return prediction if len(stored) == 1 else original(self, prediction, path)

    original = onnx_model.DepthModel.store
    monkeypatch.setattr(onnx_model.DepthModel, "store", store_all_but_the_first)
    executor = {"backend": "sequential", "depth": "pass"}
    summary = run(make_manifest([{"path": str(folder)}], tmp_path / "out", executor=executor), progress=False)
    rows = index_rows(tmp_path / "out").to_pylist()
    assert [r["status"] for r in rows] == ["failed", "ok", "ok"] and summary["ok"] == 2
    assert rows[0]["error_code"] == "depth.cache_missing"
    assert "the depth pass left no map of photo_00.jpg" in rows[0]["error"]


def test_killed_pass_run_resumes_to_the_same_result(tmp_path):
    folder = tmp_path / "photos"
    write_photos(folder, 8)
    raw = {
        "name": "kill",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(tmp_path / "killed"), "samples_per_shard": 1},
        "executor": {"backend": "sequential", "depth": "pass"},
    }
    manifest_path = tmp_path / "m.yaml"
    manifest_path.write_text(json.dumps(raw))
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest_path), "--no-progress"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    shards = tmp_path / "killed" / "shards"
    deadline = time.monotonic() + 120
    while not (shards / "000002_stats.json").exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert process.poll() is None, "the run finished before it could be killed"
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    undone = [k for k in range(8) if not (shards / f"{k:06d}_stats.json").exists()]
    depth_ready = [k for k in undone if (shards / f"{k:06d}_depth.json").exists()]
    assert undone

    subprocess.run(command, capture_output=True, text=True, check=True)
    resumed = json.loads((tmp_path / "killed" / "summary.json").read_text())
    # the pass skipped the shards whose depth marker was complete, and did the others once
    assert resumed["depth"]["images"] == len(undone) - len(depth_ready)
    reference = run(
        manifest_module.validate({**raw, "executor": {"backend": "sequential", "depth": "inline"}}),
        out_dir=tmp_path / "reference",
        progress=False,
    )
    assert reference["ok"] == resumed["ok"] == 8
    assert_same_output(tmp_path / "killed", tmp_path / "reference")
    assert not list(shards.glob("*_depth.json")) and not (tmp_path / "killed" / "depth_pass").exists()


def test_auto_chooses_the_pass_on_an_accelerator_only(tmp_path):
    on = lambda provider: SimpleNamespace(providers=[provider, "CPUExecutionProvider"])  # noqa: E731
    assert resolve_mode("auto", on("CPUExecutionProvider")) == "inline"
    assert all(resolve_mode("auto", on(p)) == "pass" for p in runtime.ACCELERATOR_PROVIDERS)
    assert resolve_mode("pass", on("CPUExecutionProvider")) == "pass"
    assert resolve_mode("auto", None) == "inline"
    folder = tmp_path / "photos"
    write_photos(folder, 1)
    depth = {"model": "precomputed", "precomputed": {"pattern": "{stem}.png", "kind": "disparity"}}
    with pytest.raises(RunError, match="executor.depth: 'pass' needs a depth network; this run's depth is precomputed"):
        run(make_manifest([{"path": str(folder)}], tmp_path / "out", depth=depth, executor={"depth": "pass"}), progress=False)


def test_the_cache_keeps_a_focal_length_to_the_last_bit(tmp_path):
    focal = 1234.567890123456
    store_cached(tmp_path / "map.exr", np.ones((3, 4), np.float32), focal)
    assert load_cached_with_focal(tmp_path / "map.exr")[1] == focal


def test_pass_feeds_dask_workers(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    folder = tmp_path / "photos"
    write_photos(folder, 3)
    inputs = [{"path": str(folder)}]
    run(make_manifest(inputs, tmp_path / "inline", executor={"backend": "sequential"}), progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False) as cluster:
        executor = {"backend": "dask", "address": cluster.scheduler_address, "depth": "pass"}
        summary = run(make_manifest(inputs, tmp_path / "dask", executor=executor), progress=False)
    assert summary["depth"]["mode"] == "pass" and summary["ok"] == 3
    assert_same_output(tmp_path / "inline", tmp_path / "dask")


def test_pass_through_object_storage(tmp_path):
    from tests.helpers.s3 import bucket_storage, s3_bucket

    folder = tmp_path / "photos"
    write_photos(folder, 3)
    with s3_bucket("mfsgen-pass") as options:
        out = "s3://mfsgen-pass/out"
        raw = {
            "name": "s3",
            "inputs": [{"path": str(folder)}],
            "output": {"dir": out, "samples_per_shard": 2, "storage_options": options},
            "executor": {"backend": "sequential", "depth": "pass"},
            "images": {"min_size": [128, 80], "max_long_side": 200},
        }
        assert run(manifest_module.validate(raw), progress=False)["ok"] == 3
        local = {**raw, "output": {"dir": str(tmp_path / "local"), "samples_per_shard": 2}, "executor": {"backend": "sequential"}}
        run(manifest_module.validate(local), progress=False)
        store = bucket_storage("mfsgen-pass", options)
        remote = {Path(u).name: store.read_bytes(u) for u in store.glob(f"{out}/shards", "*.tar")}
        assert remote == tar_bytes(tmp_path / "local")
        assert not store.glob(f"{out}/shards", "*_depth.json") and not store.glob(out, "depth_pass/**")


def test_a_rerun_of_a_complete_pass_run_removes_the_maps_a_kill_left_in_transit(tmp_path, monkeypatch):
    """A run killed once every shard was written, before the pass removed its transit maps: the
    rerun has no shard to do, and still removes them (and their markers), and only them: files
    of the user's in depth_pass/ stay, and the folders they are in."""
    from mfsgen.depth.depth_pass import DepthPassService

    folder = tmp_path / "photos"
    write_photos(folder, 3)
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out", executor={"backend": "sequential", "depth": "pass"})
    with monkeypatch.context() as killed:  # what the kill skipped: the pass's tidying
        killed.setattr(DepthPassService, "shard_done", lambda self, shard: None)
        killed.setattr(DepthPassService, "stop", lambda self, completed: None)
        run(manifest, progress=False)
    out = tmp_path / "out"
    assert list((out / "shards").glob("*_depth.json")) and list((out / "depth_pass").rglob("*.exr"))
    made = tar_bytes(out)
    mine = [out / "depth_pass" / "notes.txt", out / "depth_pass" / "000000" / "mine.txt", out / "depth_pass" / "keep" / "a.exr"]
    for path in mine:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"the user's")
    rerun = run(manifest, progress=False)
    assert rerun["shards_processed"] == 0 and tar_bytes(out) == made
    assert not list((out / "shards").glob("*_depth.json"))
    assert sorted(p for p in (out / "depth_pass").rglob("*") if p.is_file()) == sorted(mine)
    assert all(path.read_bytes() == b"the user's" for path in mine)


@pytest.mark.parametrize("where", ["cache", "pass"])
def test_a_shard_made_again_with_part_of_a_batch_s_maps_in_place_gives_the_same_bytes(tmp_path, monkeypatch, where):
    """A run killed while the maps of a batch were being written keeps some of them (in
    depth.cache, or the pass's transit folder): the shard made again infers the batch whole, as
    the first run did, so its bytes are an uninterrupted run's (the network's floats depend on
    the batch an image runs in)."""
    from mfsgen.depth.depth_pass import DepthPassService

    folder = tmp_path / "photos"
    write_photos(folder, 3)
    executor = {"backend": "sequential", "depth": "pass" if where == "pass" else "inline"}
    manifest = make_manifest([{"path": str(folder)}], tmp_path / "out", executor=executor, depth={"cache": where == "cache"})
    out = tmp_path / "out"
    with monkeypatch.context() as killed:  # the pass's transit maps stay, as a kill leaves them
        killed.setattr(DepthPassService, "shard_done", lambda self, shard: None)
        killed.setattr(DepthPassService, "stop", lambda self, completed: None)
        run(manifest, progress=False)
    made = tar_bytes(out)
    maps = sorted((out / ("depth_cache" if where == "cache" else "depth_pass")).rglob("*.exr"))
    assert len(maps) == 3
    for path in [maps[0], out / "shards/000000_stats.json", out / "shards/000000_depth.json"]:
        path.unlink(missing_ok=True)  # one map of the batch never written; the shard not complete
    assert run(manifest, progress=False)["shards_processed"] == 1
    assert tar_bytes(out) == made
