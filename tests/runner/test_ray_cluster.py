"""Runs on a Ray cluster of separate processes, as on several machines (executor.backend: ray).

A head node and a worker node are started with ``ray start`` on 127.0.0.1, each in a folder of
its own, and share nothing with the run but an S3 server (moto, on 127.0.0.1): inputs, output and
depth cache are on it. A worker process killed mid-shard loses nothing (the output is
byte-identical to a local loky run's); with ``allowed_failures: 0`` the run stops with one error
line; a CLI killed mid-run leaves no task of its own on the cluster, which stays up; a node that
does not see a local output folder is refused before any shard starts; and every shipped pipeline
runs on the cluster with the bytes of a sequential run. One cluster serves the whole module.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mfsgen.common import storage
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.pipeline import list_pipelines
from mfsgen.runner.run import RunError, run
from tests.helpers import onnx_models as om
from tests.helpers.photos import write_photos
from tests.helpers.ray_cluster import DEADLINE, connected, environment, ray_cluster, task_processes
from tests.helpers.s3 import assert_same_run, bucket_storage, s3_bucket
from tests.runner.test_runner import make_manifest, tar_bytes

ray = pytest.importorskip("ray")

BUCKET = "mfsgen-ray"
IMAGES = 6
SMALL = {"min_size": [128, 80], "max_long_side": 160}


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    with ray_cluster(tmp_path_factory.mktemp("ray")) as started:
        yield started


def _manifest(inputs: str, out: str, options: dict | None, executor: dict, **sections) -> dict:
    with_options = {} if options is None else {"storage_options": options}
    return {
        "name": "ray",
        "seed": 5,
        "inputs": [{"path": inputs, **with_options}],
        "output": {"dir": out, "samples_per_shard": 1, **with_options},
        "executor": executor,
        "images": SMALL,
        "depth": {"model": "builtin", "cache": True},
        **sections,
    }


def _cli(manifest: Path, folder: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--no-progress"]
    folder.mkdir(parents=True, exist_ok=True)
    env = environment(folder)
    return subprocess.Popen(command, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _busy_task(after_shard: str, store: storage.Storage):
    """Once a first shard is complete, a Ray worker process that is running a shard task."""
    deadline = time.monotonic() + DEADLINE
    while not store.glob(after_shard, "*_stats.json"):
        assert time.monotonic() < deadline, "no shard finished"
        time.sleep(0.1)
    while not (busy := task_processes()):
        assert time.monotonic() < deadline, "no shard task running"
        time.sleep(0.05)
    return busy[0]


def _run_killing_a_task(manifest: Path, out: str, store: storage.Storage, folder: Path):
    cli = _cli(manifest, folder)
    try:
        _busy_task(storage.join(out, "shards"), store).kill()
        stdout, stderr = cli.communicate(timeout=DEADLINE)  # a run that hangs fails here
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.communicate()
    return cli.returncode, stdout, stderr


@pytest.fixture(scope="module")
def on_s3(tmp_path_factory):
    with s3_bucket(BUCKET) as options:
        store = bucket_storage(BUCKET, options)
        for path in write_photos(tmp_path_factory.mktemp("photos"), IMAGES):
            store.put_bytes(f"s3://{BUCKET}/photos/{path.name}", path.read_bytes())
        yield options, store


@pytest.mark.slow
def test_a_cluster_of_processes_on_s3_loses_nothing_when_a_worker_dies(cluster, on_s3, tmp_path):
    options, store = on_s3
    photos = f"s3://{BUCKET}/photos/"
    reference = f"s3://{BUCKET}/loky"
    run(manifest_module.validate(_manifest(photos, reference, options, {"backend": "loky", "n_jobs": 2})), progress=False)
    out = f"s3://{BUCKET}/ray"
    manifest = tmp_path / "ray.yaml"
    manifest.write_text(json.dumps(_manifest(photos, out, options, {"backend": "ray", "address": cluster.address, "n_jobs": 2})))
    code, stdout, stderr = _run_killing_a_task(manifest, out, store, tmp_path / "cli")
    assert code == 0, stderr
    assert f"{IMAGES} samples, 0 failed" in stdout, stdout

    assert_same_run(out, reference, store, IMAGES, tmp_path / "copy")


@pytest.mark.slow
def test_a_shard_ray_gives_up_on_stops_the_run_with_one_error_line(cluster, on_s3, tmp_path):
    options, store = on_s3
    out = f"s3://{BUCKET}/given_up"
    executor = {"backend": "ray", "address": cluster.address, "n_jobs": 2, "allowed_failures": 0}
    manifest = tmp_path / "ray.yaml"
    manifest.write_text(json.dumps(_manifest(f"s3://{BUCKET}/photos/", out, options, executor)))
    code, _, stderr = _run_killing_a_task(manifest, out, store, tmp_path / "cli")
    errors = [line for line in stderr.splitlines() if line.startswith("mfsgen: error:")]
    assert code == 1 and "Traceback" not in stderr and len(errors) == 1, stderr
    assert "every Ray worker that ran it died" in errors[0] and "rerun the same command to resume" in errors[0]


@pytest.mark.slow
def test_a_killed_cli_leaves_no_task_on_the_cluster_which_stays_up(cluster, tmp_path):
    photos = tmp_path / "photos"
    write_photos(photos, 2 * IMAGES)
    out = tmp_path / "out"
    manifest = tmp_path / "ray.yaml"
    # full-size images: shards that take long enough to be caught running once the first is done
    executor = {"backend": "ray", "address": cluster.address}
    manifest.write_text(json.dumps(_manifest(str(photos), str(out), None, executor, images={})))
    cli = _cli(manifest, tmp_path / "cli")
    try:
        _busy_task(str(out / "shards"), storage.Storage())
        os.kill(cli.pid, signal.SIGKILL)
        cli.communicate(timeout=DEADLINE)
    finally:
        if cli.poll() is None:
            cli.kill()
    deadline = time.monotonic() + DEADLINE
    while task_processes():  # Ray ends the tasks of a driver that is gone
        assert time.monotonic() < deadline, "shard tasks were left running"
        time.sleep(0.1)
    with connected(cluster.address):
        assert len([node for node in ray.nodes() if node.get("Alive")]) == 2


@pytest.mark.slow
def test_a_local_output_a_node_does_not_see_is_refused(cluster, tmp_path):
    """A node in another mount namespace, with an empty folder over the output's parent: it does
    not see the output folder the run's process writes, as a machine without a shared file
    system would not; the run stops before any shard, naming the fix."""
    parent = tmp_path / "disk"
    out = parent / "out"
    out.mkdir(parents=True)
    hide = f'mount -t tmpfs none {parent} && exec "$@"'
    try:
        subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", hide, "sh", "true"], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("this machine cannot make mount namespaces (unshare)")
    node = cluster.start_node("blind", wrap=["unshare", "--mount", "--propagation", "private", "sh", "-c", hide, "sh"])
    try:
        cluster.wait_for_nodes(3)
        photos = tmp_path / "photos"
        write_photos(photos, 2)
        executor = {"backend": "ray", "address": cluster.address}
        resolved = manifest_module.validate(_manifest(str(photos), str(out), None, executor))
        refused = "the Ray nodes at .*: output.dir .* is a local folder it does not see.*object storage"
        with pytest.raises(RunError, match=refused):
            run(resolved, progress=False)
        assert not list((out / "shards").glob("*.tar")) and not list(out.glob(".worker-probe-*"))
        assert not ray.is_initialized()  # the refused run let go of the cluster it joined
    finally:
        cluster.stop_node(node)


def _pipeline_sections(name: str, folder: Path) -> dict:
    """What a pipeline needs beyond the photos: depth files for ground_truth, an inpainting model
    for the model fill (a small random-weight one)."""
    if name == "ground_truth":
        return {"depth": {"model": "precomputed", "precomputed": {"pattern": str(folder / "depth" / "{stem}.npy")}}}
    resolved = manifest_module.validate({"name": "probe", "inputs": [{"path": "."}], "pipeline": name})
    if getattr(resolved.settings("synthesis"), "fill", None) != "inpaint_model":
        return {}
    model = om.make_conv_inpaint_like(folder / "conv.onnx", width=4)
    spec = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 8}}
    return {"synthesis": {"inpaint_model": {"model": str(model), "spec": spec}}}


@pytest.mark.slow
def test_every_shipped_pipeline_runs_on_the_cluster_with_the_bytes_of_a_sequential_run(cluster, tmp_path):
    import numpy as np

    photos = tmp_path / "photos"
    paths = write_photos(photos, 2)
    (tmp_path / "depth").mkdir()
    for i, path in enumerate(paths):
        np.save(tmp_path / "depth" / f"{path.stem}.npy", np.full((400, 640), 8.0 + i, np.float32))
    with connected(cluster.address):  # one connection for every run (the executor uses it as it is)
        _run_every_pipeline(cluster.address, photos, tmp_path)


def _run_every_pipeline(address: str, photos: Path, tmp_path: Path) -> None:
    for pipeline in list_pipelines():
        sections = _pipeline_sections(pipeline.name, tmp_path)
        outs = {}
        for backend, executor in (("ray", {"backend": "ray", "address": address}), ("seq", {"backend": "sequential"})):
            outs[backend] = tmp_path / f"{pipeline.name}_{backend}"
            raw = _manifest(str(photos), str(outs[backend]), None, executor, pipeline=pipeline.name)
            raw.update(sections, depth={**raw["depth"], **sections.get("depth", {})})
            run(manifest_module.validate(raw), progress=False)
        assert tar_bytes(outs["ray"]) == tar_bytes(outs["seq"]), pipeline.name


@pytest.mark.slow
def test_the_networks_as_ray_actors_write_the_inline_bytes_without_the_model_files(cluster, tmp_path, monkeypatch):
    """executor.depth and executor.inpaint: pass on Ray: one actor (a CPU-only cluster) holds both
    sessions; the model files are moved away once the actors have opened them, and the workers,
    which never open them, still make the inline run's bytes."""
    from mfsgen.runner.executors.ray import RayNetworks

    photos = tmp_path / "photos"
    write_photos(photos, 4)
    depth_model = om.make_nan_on_black_model(tmp_path / "depth.onnx")
    fill_model = om.make_conv_inpaint_like(tmp_path / "conv.onnx", width=4)
    spec = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 8}}
    sections = {
        "depth": {"model": str(depth_model), "spec": om.NAN_ON_BLACK_SPEC, "batch_size": 2},
        "synthesis": {"fill": "inpaint_model", "inpaint_model": {"model": str(fill_model), "spec": spec}},
        "images": SMALL,
    }
    inline = make_manifest([{"path": str(photos)}], tmp_path / "inline", executor={"backend": "sequential"}, **sections)
    run(inline, progress=False)

    moved = []
    serve = RayNetworks.serve

    def serve_then_move_the_file(self, name, network):
        stand_in = serve(self, name, network)
        network.path.rename(network.path.with_name(f"moved-{network.path.name}"))
        moved.append(name)
        return stand_in

    monkeypatch.setattr(RayNetworks, "serve", serve_then_move_the_file)
    executor = {"backend": "ray", "address": cluster.address, "n_jobs": 2, "depth": "pass", "inpaint": "pass"}
    served = make_manifest([{"path": str(photos)}], tmp_path / "served", executor=executor, **sections)
    with connected(cluster.address):
        summary = run(served, progress=False)
    assert sorted(moved) == ["depth", "inpaint"] and not depth_model.exists() and not fill_model.exists()
    assert summary["depth"]["mode"] == summary["inpaint"]["mode"] == "pass"
    assert summary["inpaint"]["served_by"] == "RayNetworks" and summary["ok"] == 4
    assert tar_bytes(tmp_path / "served") == tar_bytes(tmp_path / "inline")
