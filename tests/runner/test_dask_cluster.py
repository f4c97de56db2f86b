"""A run on a Dask cluster of separate processes, as on several machines (issue 23).

A scheduler and two workers are started with ``dask scheduler`` / ``dask worker``, each in a
working folder (and temporary folder) of its own, and share nothing but the S3 server (moto, on
127.0.0.1, like every service here): inputs, output and depth cache are all on it. One worker is
killed while it works on a shard; the run still finishes, its folder passes `verify`, and every
tar, parquet and depth map is byte-identical to a local loky run of the same manifest. Then the
scheduler is told to give up on a shard at its first worker's death, and the other worker is
killed: the run stops with an error that says a rerun resumes.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import pytest

from mfsgen.common import storage
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import RunError, run
from tests.helpers.photos import write_photos
from tests.helpers.s3 import assert_same_run, bucket_storage, s3_bucket

pytest.importorskip("distributed")

BUCKET = "mfsgen-cluster"
ROOT = Path(__file__).resolve().parents[2]
IMAGES = 6
DEADLINE = 120  # seconds any one wait may take before the test fails (a service that hangs)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _environment(folder: Path) -> dict[str, str]:
    """A process's environment: this checkout's mfsgen, and a temporary folder of its own (a
    shard bound for S3 is written there first), as on a machine of its own."""
    (folder / "tmp").mkdir(parents=True)
    return {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": str(folder / "tmp")}


def _start(command: list[str], folder: Path, changes: Mapping[str, str] | None = None) -> subprocess.Popen:
    """A process of the cluster in its own working folder (``changes``: to its environment)."""
    env = _environment(folder) | dict(changes or {})
    with open(folder / "log.txt", "w") as log:  # the process writes its own copy of the descriptor
        return subprocess.Popen(command, cwd=folder, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


@contextmanager
def _cluster(
    tmp_path: Path, wraps: Sequence[Sequence[str]] = ((), ()), changes: Sequence[Mapping[str, str]] = ({}, {})
) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """(scheduler address, the two worker processes), each run under its ``wraps`` command (e.g.
    another mount namespace) with its environment ``changes``; everything is stopped on the way out."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    processes = [
        _start([*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], tmp_path / "scheduler")
    ]
    try:
        workers = [
            _start(
                [*wrap, *dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"]
                + ["--local-directory", str(tmp_path / f"worker{i}" / "dask"), "--death-timeout", "30"],
                tmp_path / f"worker{i}",
                change,
            )
            for i, (wrap, change) in enumerate(zip(wraps, changes, strict=True))
        ]
        processes += workers
        yield address, workers
    finally:
        for process in processes:
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in processes:
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()


def _manifest(out: str, options: dict, executor: dict) -> dict:
    return {
        "name": "cluster",
        "seed": 5,
        "inputs": [{"path": f"s3://{BUCKET}/photos/", "storage_options": options}],
        "output": {"dir": out, "samples_per_shard": 1, "storage_options": options},
        "executor": executor,
        "images": {"min_size": [128, 80], "max_long_side": 160},
        "depth": {"model": "builtin", "cache": True},
    }


def _kill_a_busy_worker(address: str, workers: list[subprocess.Popen], out: str, store: storage.Storage) -> None:
    """Once a first shard is complete, SIGKILL a worker that is processing a shard."""
    from distributed import Client

    with Client(address, timeout=DEADLINE) as client:
        deadline = time.monotonic() + DEADLINE
        while not store.glob(storage.join(out, "shards"), "*_stats.json"):
            assert time.monotonic() < deadline, "no shard finished"
            time.sleep(0.1)
        pids = client.run(os.getpid)
        while True:
            busy = [worker for worker, keys in client.processing().items() if keys]
            if busy:
                break
            assert time.monotonic() < deadline, "no worker busy"
            time.sleep(0.05)
        victim = next(w for w in workers if w.pid == pids[busy[0]])
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=DEADLINE)


def _run_killing_a_worker(
    manifest: Path, out: str, address: str, workers: list[subprocess.Popen], folder: Path, store: storage.Storage
):
    """`mfsgen run manifest --out out` as a user starts it, with a busy worker killed mid-run."""
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--out", out, "--no-progress"]
    env = _environment(folder)
    cli = subprocess.Popen(command, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _kill_a_busy_worker(address, workers, out, store)
        cli.communicate(timeout=DEADLINE)  # a run that hangs fails here
    finally:
        if cli.poll() is None:
            cli.kill()
        stdout, stderr = cli.communicate()
    return cli.returncode, stdout, stderr


def _give_up_at_the_first_death(dask_scheduler) -> None:  # noqa: ANN001 - run on the scheduler
    dask_scheduler.allowed_failures = 0


@pytest.mark.slow
def test_a_cluster_of_processes_on_s3_loses_nothing_when_a_worker_dies(tmp_path):
    """A killed worker's shard is redone elsewhere; a shard Dask gives up on stops the run cleanly."""
    from distributed import Client

    with s3_bucket(BUCKET) as options:
        store = bucket_storage(BUCKET, options)
        for path in write_photos(tmp_path / "photos", IMAGES):
            store.put_bytes(f"s3://{BUCKET}/photos/{path.name}", path.read_bytes())
        with _cluster(tmp_path / "cluster") as (address, workers):
            reference = f"s3://{BUCKET}/loky"  # while the cluster starts
            run(manifest_module.validate(_manifest(reference, options, {"backend": "loky", "n_jobs": 2})), progress=False)
            with Client(address, timeout=DEADLINE) as client:
                client.wait_for_workers(2, timeout=DEADLINE)
            out = f"s3://{BUCKET}/dask"
            manifest = tmp_path / "dask.yaml"
            manifest.write_text(json.dumps(_manifest(out, options, {"backend": "dask", "address": address, "n_jobs": 2})))
            code, stdout, stderr = _run_killing_a_worker(manifest, out, address, workers, tmp_path / "cli", store)
            assert code == 0, stderr
            assert f"{IMAGES} samples, 0 failed" in stdout, stdout
            assert [w.poll() is None for w in workers].count(True) == 1  # one was killed

            # The scheduler gives up on a shard whose worker dies (allowed-failures 0 here, 3 by
            # default): the run stops with an error naming it, it does not wait forever.
            with Client(address, timeout=DEADLINE) as client:
                client.run_on_scheduler(_give_up_at_the_first_death)
            given_up = f"s3://{BUCKET}/given_up"
            code, _, stderr = _run_killing_a_worker(manifest, given_up, address, workers, tmp_path / "cli2", store)
            assert code == 1 and "Traceback" not in stderr, stderr
            assert "every Dask worker that ran it died" in stderr and "rerun the same command to resume" in stderr

        assert_same_run(out, reference, store, IMAGES, tmp_path / "copy")


def _die(task, progress):
    os._exit(1)  # the worker process dies running it


def test_a_shard_dask_gives_up_on_stops_the_run_with_an_error():
    """The Dask executor (the run's and the depth pass's) turns the scheduler giving up
    (KilledWorker) into its run-level error, which the runner reports as `mfsgen: error: ...`."""
    import dask

    from mfsgen.runner.executors import ExecutorError, ExecutorSettings, ShardTask, WorkerSetup, make_executor

    gave_up = pytest.raises(ExecutorError, match="shard 0: every Dask worker that ran it died.*rerun the same command")
    executor = make_executor(ExecutorSettings(backend="dask", n_jobs=1), 1, WorkerSetup(os.getpid()))
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), gave_up, executor:
        list(executor.run(_die, [ShardTask(0)], lambda n: None))


class _Remote:
    """A Dask future: finished, and ``result()`` waits until ``released`` (a result lost with its
    worker, to be computed again) or raises ``error``."""

    def __init__(self, error: BaseException | None, released: threading.Event) -> None:
        self.error, self.released = error, released

    def add_done_callback(self, callback) -> None:  # noqa: ANN001
        callback(self)

    def result(self) -> str:
        if self.error is not None:
            raise self.error
        self.released.wait()
        return "recomputed"


def test_a_result_lost_with_its_worker_does_not_hold_back_the_error_that_ends_the_run():
    """Shard 0 finished on the worker that shard 1 killed, its result not yet fetched (Dask waits
    for a worker to compute it again, and none is left); shard 1's KilledWorker still ends the run."""
    from distributed import KilledWorker

    from mfsgen.runner.executors import ExecutorError, ExecutorSettings, ShardTask, WorkerSetup, make_executor

    released = threading.Event()
    executor = make_executor(ExecutorSettings(backend="dask", n_jobs=2), 2, WorkerSetup(os.getpid()))
    killed = KilledWorker("shard-1", SimpleNamespace(address="tcp://127.0.0.1:1"), 0)
    remotes = iter([_Remote(None, released), _Remote(killed, released)])
    executor._client = SimpleNamespace(submit=lambda call, *args, pure: next(remotes))
    outcome: list[BaseException] = []

    def run_two_shards() -> None:
        try:
            list(executor.run(_die, [ShardTask(0), ShardTask(1)], lambda n: None))
        except ExecutorError as error:
            outcome.append(error)

    runner = threading.Thread(target=run_two_shards, daemon=True)
    runner.start()
    runner.join(timeout=DEADLINE)
    released.set()
    assert not runner.is_alive(), "the run waited for the lost result"
    assert outcome and "shard 1: every Dask worker that ran it died" in str(outcome[0])


def _other_mfsgen(folder: Path) -> Path:
    """A copy of this checkout's mfsgen with one file changed, as another commit of the same
    version: the folder to put on a worker's PYTHONPATH."""
    shutil.copytree(ROOT / "mfsgen", folder / "mfsgen", ignore=shutil.ignore_patterns("__pycache__"))
    with open(folder / "mfsgen" / "synthesis" / "mfs.py", "a") as changed:
        changed.write("\n# another commit\n")
    return folder


@pytest.mark.slow
def test_a_worker_that_differs_from_the_run_is_refused_by_name_before_any_shard(tmp_path, monkeypatch):
    """One worker runs another mfsgen, in a mount namespace that hides the local folder of the
    inputs and the output, without the module of the user's step that the run's process has: the
    run stops before any shard with one error naming that worker and each difference; the other
    worker, which has all of it, is not named."""
    from tests.runner.test_architecture_example import example_blocks

    disk = tmp_path / "disk"
    photos, out = disk / "photos", disk / "out"
    write_photos(photos, 2)
    hide = f'mount -t tmpfs none {disk} && exec "$@"'
    try:
        subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", hide, "sh", "true"], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("this machine cannot make mount namespaces (unshare)")
    module, pipeline = example_blocks()
    (tmp_path / "head").mkdir()
    (tmp_path / "head" / "my_filters.py").write_text(module)
    (tmp_path / "head" / "bright.yaml").write_text(pipeline)
    monkeypatch.syspath_prepend(str(tmp_path / "head"))  # only this process imports the step's module
    blind = ["unshare", "--mount", "--propagation", "private", "sh", "-c", hide, "sh"]
    same = {"PYTHONPATH": f"{tmp_path / 'head'}:{ROOT}"}
    other = {"PYTHONPATH": f"{_other_mfsgen(tmp_path / 'other')}:{ROOT}"}
    with _cluster(tmp_path / "cluster", wraps=((), blind), changes=(same, other)) as (address, _):
        from distributed import Client

        with Client(address, timeout=DEADLINE) as client:
            client.wait_for_workers(2, timeout=DEADLINE)
            folders = client.run(os.getcwd)  # worker0's, worker1's
            good, bad = sorted(folders, key=folders.__getitem__)
        raw = {
            "name": "skew",
            "pipeline": str(tmp_path / "head" / "bright.yaml"),
            "inputs": [{"path": str(photos)}],
            "output": {"dir": str(out), "samples_per_shard": 1},
            "executor": {"backend": "dask", "address": address, "n_jobs": 2},
            "images": {"min_size": [128, 80], "max_long_side": 160},
            "depth": {"model": "builtin"},
        }
        with pytest.raises(RunError) as refused:
            run(manifest_module.validate(raw, allow_import=["my_filters"]), progress=False)
    message = str(refused.value)
    assert "\n" not in message and good not in message and message.startswith(f"the Dask workers at {bad}: "), message
    assert "other software (mfsgen 0.1.0 (files " in message and "its shards may differ from the run's in bytes" in message
    assert "cannot load the run's steps (ModuleNotFoundError: No module named 'my_filters')" in message
    assert f"output.dir {out} is a local folder it does not see" in message
    assert f"does not see the input images {photos / 'photo_00.jpg'}" in message
    assert not list((out / "shards").glob("*.tar")) and not list(out.glob(".worker-probe-*"))
