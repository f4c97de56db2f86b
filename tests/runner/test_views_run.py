"""Many-view runs (synthesis.views) keep the runner's guarantees: the same bytes whatever the
workers and backend, and a run killed with SIGKILL resumes to the bytes of an uninterrupted one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import psutil

from mfsgen.loaders.reader import open_dataset
from tests.runner.test_integrity import _parallel_run, _reference, _workers_once_a_shard_is_done, index_rows, tars

VIEWS = {"synthesis": {"views": [-1.0, 0.5, 1.0, 2.0]}, "images": {"max_long_side": 320}}


def test_a_killed_many_view_run_resumes_to_the_bytes_of_one_sequential_run(tmp_path):
    manifest, command, process = _parallel_run(tmp_path, "killed", **VIEWS)  # two loky workers
    children, _ = _workers_once_a_shard_is_done(process, tmp_path / "killed")
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    _, alive = psutil.wait_procs(children, timeout=10)
    for child in alive:
        child.kill()
    resumed = subprocess.run(command, capture_output=True, text=True)  # the same command: loky again, from the kept shards
    assert resumed.returncode == 0, resumed.stderr
    reference = _reference(tmp_path, manifest)  # in this process, one worker
    assert tars(tmp_path / "killed") == tars(reference)
    killed = index_rows(tmp_path / "killed")
    # the columns of the killed run's index (a member another test registered in this process adds its own)
    assert killed == [{name: row[name] for name in killed[0]} for row in index_rows(reference)]
    dataset = open_dataset(reference)
    assert len(dataset) == 4 and [v.baseline for v in dataset.views(3)] == [-1.0, 0.0, 0.5, 1.0, 2.0]
    # in its own process, as a user runs it: a member another test registered here is no member of this output
    verified = subprocess.run(
        [sys.executable, "-m", "mfsgen.cli", "verify", str(tmp_path / "killed"), "--no-progress"], capture_output=True, text=True
    )
    assert verified.returncode == 0, verified.stdout + verified.stderr


def test_the_zerostereo_pipeline_makes_views_with_its_confidence(tmp_path):
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner.run import run
    from tests.helpers.photos import write_photos

    write_photos(tmp_path / "photos", 1)
    raw = {
        "name": "z",
        "pipeline": "zerostereo",
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "out")},
        "executor": {"backend": "sequential"},
        "images": {"max_long_side": 160},
    }
    resolved = manifest_module.validate(raw, assignments=["synthesis.fill=inpaint", "synthesis.views=[-1.0, 1.0]"])
    assert run(resolved, progress=False)["ok"] == 1
    dataset = open_dataset(tmp_path / "out")
    sample = dataset[0]
    assert [v.baseline for v in dataset.views(0)] == [-1.0, 0.0, 1.0] and "confidence" in sample
    assert sample["provenance"]["settings"]["views"] == [-1.0, 1.0] and dataset.row(0)["view1_filled_fraction"] > 0
