"""The executor layer: one interface, bounded retry of the shards a dead worker took, and no
process of a run outliving its CLI."""

from __future__ import annotations

import contextlib
import http.server
import importlib.abc
import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import psutil
import pytest
import yaml

from mfsgen.runner.executors import (
    EXECUTORS,
    MAX_SHARD_ATTEMPTS,
    Executor,
    ExecutorError,
    ExecutorSettings,
    ShardTask,
    WorkerSetup,
    make_executor,
)
from tests.helpers.photos import write_photos
from tests.helpers.signals import needs_proc, threads_blocking_ctrl_c


class Died(Exception):
    """A fake worker death."""


class ThreadExecutor(Executor[int]):
    """Threads standing in for worker processes; a call raising Died is a dead worker, which
    breaks every task in flight, as a loky pool does."""

    name = "threads"

    def start(self) -> None:
        self.pool = ThreadPoolExecutor(self.jobs)
        self.broken = threading.Event()

    def stop(self) -> None:
        self.broken.set()
        self.pool.shutdown(wait=True)

    def submit(self, call: Callable[..., int], *args: Any) -> Future[int]:
        broken = self.broken

        def guarded() -> int:
            result = call(*args)
            if broken.is_set():
                raise Died("the pool broke")
            return result

        def running() -> int:
            try:
                return guarded()
            except Died:
                broken.set()
                raise

        return self.pool.submit(running)

    def worker_died(self, error: BaseException) -> bool:
        return isinstance(error, Died)


class KilledWhileIdle(ThreadExecutor):
    """The pool breaks once its first task is done (its worker killed while idle, before the next
    task): the next submit raises, as loky's does on a broken pool. every_start: every pool is
    broken from its start (workers that die as they start)."""

    killed = False
    every_start = False

    def submit(self, call: Callable[..., int], *args: Any) -> Future[int]:
        if self.broken.is_set() or self.every_start:
            raise Died("the pool is broken")
        future = super().submit(call, *args)
        if not self.killed:
            self.killed = True
            future.add_done_callback(lambda done: self.broken.set())  # before the scheduler hears of it
        return future


def test_a_pool_found_broken_at_submit_is_started_again_and_its_tasks_run():
    """A worker killed between two tasks broke the pool; the next submit raised loky's
    TerminatedWorkerError out of the run (every future had already succeeded)."""
    tasks = [ShardTask(s) for s in range(4)]
    with KilledWhileIdle(1, 1, WorkerSetup(os.getpid())) as executor:
        assert list(executor.run(lambda task, progress: task.shard, tasks, lambda n: None)) == [0, 1, 2, 3]
    # the task it could not submit counts an attempt: a pool that breaks at every start ends the run
    with (
        KilledWhileIdle(1, 1, WorkerSetup(os.getpid())) as dead,
        pytest.raises(ExecutorError, match="shards 0 were in progress, 3"),
    ):
        dead.every_start = True
        list(dead.run(lambda task, progress: task.shard, tasks, lambda n: None))


def test_only_the_shards_in_flight_count_an_attempt_when_a_worker_dies():
    """Three unrelated deaths (shards 1, 3, 5 each die once) finish the run; counting every
    unfinished shard would have failed it."""
    dies_once = {1, 3, 5}
    lock = threading.Lock()
    running, most = set(), [0]

    def call(task: ShardTask, progress) -> int:
        with lock:
            running.add(task.shard)
            most[0] = max(most[0], len(running))
        time.sleep(0.02)
        with lock:
            running.discard(task.shard)
            if task.shard in dies_once:
                dies_once.discard(task.shard)
                raise Died(f"worker of shard {task.shard} killed")
        return task.shard

    with ThreadExecutor(2, 1, WorkerSetup(os.getpid())) as executor:
        done = list(executor.run(call, [ShardTask(s) for s in range(8)], lambda n: None))
    assert sorted(done) == list(range(8)) and most[0] <= 2


def test_a_shard_that_always_kills_its_worker_fails_the_run_naming_it():
    def call(task: ShardTask, progress) -> int:
        if task.shard == 2:
            raise Died("killed")
        time.sleep(0.01)
        return task.shard

    done = []
    with pytest.raises(ExecutorError) as error, ThreadExecutor(1, 1, WorkerSetup(os.getpid())) as executor:
        for shard in executor.run(call, [ShardTask(s) for s in range(4)], lambda n: None):
            done.append(shard)
    assert done == [0, 1] and "shards 2 were in progress, 3 times" in str(error.value)
    assert "rerun the same command to resume" in str(error.value) and MAX_SHARD_ATTEMPTS == 3


def test_a_task_error_that_is_no_worker_death_stops_the_run_at_once():
    def call(task: ShardTask, progress) -> int:
        raise OSError("No space left on device")

    with pytest.raises(OSError, match="No space"), ThreadExecutor(2, 1, WorkerSetup(os.getpid())) as executor:
        list(executor.run(call, [ShardTask(0), ShardTask(1)], lambda n: None))


def test_tasks_may_arrive_late_and_results_come_as_they_complete():
    """The depth pass hands out shards as their maps are ready: the iterable blocks."""

    def late():
        for shard in range(3):
            time.sleep(0.05)
            yield ShardTask(shard)

    with ThreadExecutor(2, 1, WorkerSetup(os.getpid())) as executor:
        assert sorted(executor.run(lambda task, progress: task.shard, late(), lambda n: None)) == [0, 1, 2]


def _square(task: ShardTask, progress) -> int:
    if progress is not None:
        progress(1)
    return task.shard**2


@pytest.mark.parametrize("backend", ["sequential", "loky"])
def test_every_backend_runs_the_same_interface(backend):
    counted = []
    executor = make_executor(ExecutorSettings(backend=backend, n_jobs=2), 1, WorkerSetup(os.getpid()))
    assert type(executor) is EXECUTORS[backend]
    with executor:
        results = sorted(executor.run(_square, [ShardTask(s) for s in range(4)], counted.append))
    assert results == [0, 1, 4, 9] and sum(counted) == 4


def test_one_local_worker_runs_in_this_process():
    assert make_executor(ExecutorSettings(backend="loky", n_jobs=1), 1, WorkerSetup(os.getpid())).name == "sequential"
    assert make_executor(ExecutorSettings(backend="dask", n_jobs=1), 1, WorkerSetup(os.getpid())).name == "dask"


def _die_once(task: ShardTask, progress) -> int:
    marker = Path(os.environ["MFSGEN_TEST_MARKER"]) / f"{task.shard}"
    if task.shard == 1 and not marker.exists():
        marker.touch()
        os._exit(1)  # a worker killed mid-shard
    return task.shard


def test_a_loky_worker_that_dies_is_replaced_and_its_shard_retried(tmp_path, monkeypatch):
    monkeypatch.setenv("MFSGEN_TEST_MARKER", str(tmp_path))
    with make_executor(ExecutorSettings(backend="loky", n_jobs=2), 1, WorkerSetup(os.getpid())) as executor:
        assert sorted(executor.run(_die_once, [ShardTask(s) for s in range(4)], lambda n: None)) == [0, 1, 2, 3]


def _run_processes(tag: str) -> list[psutil.Process]:
    """Every live process whose environment carries the run's tag (the CLI's descendants)."""
    found = []
    for process in psutil.process_iter():
        try:
            if process.environ().get("MFSGEN_TEST_RUN") == tag and process.status() != psutil.STATUS_ZOMBIE:
                found.append(process)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


@pytest.mark.parametrize("delay", [0.3, 1.5, 4.0], ids=["start-up", "workers-importing", "running"])
def test_a_sigkilled_cli_leaves_no_process_of_its_run(tmp_path, delay):
    """SIGKILL at start-up, while the workers import the pipeline, or mid-run: 10 s later nothing
    of the run is alive (loky workers, their resource tracker, the progress Manager)."""
    photos = tmp_path / "photos"
    write_photos(photos, 6)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        yaml.safe_dump(
            {
                "name": "kill",
                "inputs": [{"path": str(photos)}],
                "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 1},
                "executor": {"backend": "loky", "n_jobs": 2},
            }
        )
    )
    tag = f"{os.getpid()}-{delay}"
    env = {**os.environ, "MFSGEN_TEST_RUN": tag}
    cli = subprocess.Popen([sys.executable, "-m", "mfsgen.cli", "run", str(manifest)], env=env, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    os.kill(cli.pid, signal.SIGKILL)
    cli.wait()
    deadline = time.monotonic() + 10
    while _run_processes(tag) and time.monotonic() < deadline:
        time.sleep(0.2)
    alive = _run_processes(tag)
    for process in alive:
        process.kill()
    assert not alive, [process.cmdline() for process in alive]


def test_the_ray_address_is_the_manifest_s_else_ray_address_s_cluster_else_a_local_one(monkeypatch):
    from mfsgen.runner.executors.ray import RayExecutor

    def address(given):
        return RayExecutor(2, 1, WorkerSetup(os.getpid()), given).address_to_join()

    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert (address(None), address("auto"), address("10.0.0.1:6379")) == ("local", "auto", "10.0.0.1:6379")
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    assert (address(None), address("local")) == ("auto", "local")


def test_a_ray_address_where_no_head_answers_is_one_error_line_not_a_wait(tmp_path):
    """ray.init retries such an address for about ten minutes; the run refuses it at once."""
    pytest.importorskip("ray")
    write_photos(tmp_path / "photos", 1)
    with socket.socket() as closed:  # bound, never listening: a connection to it is refused
        closed.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{closed.getsockname()[1]}"
        manifest = tmp_path / "m.yaml"
        manifest.write_text(
            yaml.safe_dump(
                {
                    "name": "unreachable",
                    "inputs": [{"path": str(tmp_path / "photos")}],
                    "output": {"dir": str(tmp_path / "out")},
                    "executor": {"backend": "ray", "address": address},
                }
            )
        )
        command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--no-progress"]
        done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr
    assert f"executor.address '{address}': cannot join a Ray cluster: no Ray head answers at" in done.stderr


def test_a_ray_client_address_where_no_server_answers_is_refused_at_once(monkeypatch):
    """A ray:// address (given, or RAY_ADDRESS's for auto, as ray.init reads it) joins through Ray
    Client, which waited 30 s for a server that is not there and printed its own warning: its
    host and port (10001 by default) are probed as a head's are."""
    pytest.importorskip("ray")
    from mfsgen.runner.executors.ray import _reach_head

    with socket.socket() as closed, socket.socket() as server:
        closed.bind(("127.0.0.1", 0))  # bound, never listening: a connection to it is refused
        server.bind(("127.0.0.1", 0))
        server.listen()
        threading.Thread(target=_answer_once, args=(server, _GRPC_SETTINGS), daemon=True).start()
        monkeypatch.setenv("RAY_ADDRESS", f"ray://127.0.0.1:{closed.getsockname()[1]}")
        with pytest.raises(ConnectionError, match=f"no Ray Client server answers at 127.0.0.1:{closed.getsockname()[1]}"):
            _reach_head("auto")
        assert _reach_head(f"ray://127.0.0.1:{server.getsockname()[1]}") is None


# What a gRPC server answers HTTP/2's client preface with: a SETTINGS frame's header.
_GRPC_SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _answer_once(server: socket.socket, answer: bytes) -> None:
    connection, _ = server.accept()
    with connection:
        connection.recv(1 << 16)
        connection.sendall(answer)


@pytest.mark.parametrize("answer", [b"SSH-2.0-OpenSSH_9.6\r\n", b"HTTP/1.1 400 Bad Request\r\n\r\n", b""])
def test_a_ray_address_where_another_service_answers_is_refused_at_once(answer):
    """An address where any service accepted a connection passed, and ray.init retried it for
    minutes (the dashboard's port 8265, the client's 10001 without ray://)."""
    pytest.importorskip("ray")
    from mfsgen.runner.executors.ray import _reach_head

    with socket.socket() as server:
        server.bind(("", 0))  # Ray resolves 127.0.0.1 to this machine's address
        server.listen()
        threading.Thread(target=_answer_once, args=(server, answer), daemon=True).start()
        head = f"127.0.0.1:{server.getsockname()[1]}"
        with pytest.raises(ConnectionError, match=f"the service at .*{head}.* is no Ray head \\(it answers no gRPC\\)"):
            _reach_head(head)


@needs_proc
@pytest.mark.parametrize("backend", ["loky", "dask"])
def test_local_workers_never_receive_a_ctrl_c(backend):
    """A terminal's Ctrl-C reaches the whole process group: only the run's process answers it
    (one line, exit 130). A worker it met while Python started there printed its traceback (a
    local Dask cluster's died, and the cluster's close waited for it for ever). Every thread of
    every worker has SIGINT blocked, from its start."""
    if backend == "dask":
        pytest.importorskip("dask")
    with EXECUTORS[backend](2, 1, WorkerSetup(os.getpid())) as executor:
        threads = dict(executor.submit(_pid_and_threads).result() for _ in range(8))
    assert threads and all(total == blocked for total, blocked in threads.values()), threads
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])  # the run's own thread answers it


def _pid_and_threads() -> tuple[int, tuple[int, int]]:
    return os.getpid(), threads_blocking_ctrl_c()


class _ClosingCluster:
    """A cluster whose close meets a Ctrl-C half-way."""

    closed = False

    def close(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(100_000))  # bytecode, where Python raises a KeyboardInterrupt it has
        self.closed = True


def test_a_ctrl_c_while_a_local_dask_cluster_starts_or_closes_comes_once_it_is_kept_or_closed(monkeypatch):
    """Interrupted half-way, a local cluster's close left it closing for ever (the run hung after
    its last line); interrupted while it starts, the cluster was lost to the run's stop()."""
    dask = pytest.importorskip("dask.distributed")
    from mfsgen.runner.executors.dask import DaskExecutor

    executor = DaskExecutor(1, 1, WorkerSetup(os.getpid()))
    executor._cluster = cluster = _ClosingCluster()
    with pytest.raises(KeyboardInterrupt):
        executor.stop()
    assert cluster.closed and executor._cluster is None

    def starting(**_: Any) -> _ClosingCluster:
        os.kill(os.getpid(), signal.SIGINT)
        sum(range(100_000))
        return started

    started = _ClosingCluster()
    monkeypatch.setattr(dask, "LocalCluster", starting)
    with pytest.raises(KeyboardInterrupt):
        executor.connect()
    assert executor._cluster is started


def test_a_local_dask_cluster_gives_a_dying_shard_the_attempts_of_every_backend(monkeypatch):
    """Its scheduler read distributed's own allowed-failures (3: 4 attempts, where loky and Ray make 3)."""
    distributed = pytest.importorskip("dask.distributed")
    import dask

    from mfsgen.runner.executors.dask import DaskExecutor

    seen = []

    def local_cluster(**_: Any) -> None:
        seen.append(dask.config.get("distributed.scheduler.allowed-failures"))
        raise RuntimeError("no cluster started")

    monkeypatch.setattr(distributed, "LocalCluster", local_cluster)
    with pytest.raises(RuntimeError, match="no cluster started"):
        DaskExecutor(1, 1, WorkerSetup(os.getpid()), None, 5).connect()
    assert seen == [5]


def test_a_ctrl_c_while_ray_connects_or_disconnects_comes_once_the_connection_is_kept_or_closed(monkeypatch):
    """Interrupted inside ray.init, the connection was lost to the run's stop(), which never shut
    it down: the process crashed at its exit (SIGSEGV in Ray's exit handler, after the run's
    line) and a cluster started here left its agents running. Its shutdown is not cut short either."""
    ray = pytest.importorskip("ray")
    from mfsgen.runner.executors.ray import RayExecutor

    calls = []

    def interrupted(name: str) -> Callable[..., None]:
        def call(**_: Any) -> None:
            os.kill(os.getpid(), signal.SIGINT)
            sum(range(100_000))  # bytecode, where Python raises a KeyboardInterrupt it has
            calls.append(name)

        return call

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", interrupted("init"))
    monkeypatch.setattr(ray, "shutdown", interrupted("shutdown"))
    executor = RayExecutor(1, 1, WorkerSetup(os.getpid()), "local")
    with pytest.raises(KeyboardInterrupt):
        executor.connect()
    with pytest.raises(KeyboardInterrupt):
        executor.stop()
    assert calls == ["init", "shutdown"] and executor._ray is None


def test_ray_s_note_on_token_authentication_stays_off_the_run_s_terminal(monkeypatch):
    """ray.init printed that its cluster checks a token, and how to opt out, on every run's terminal
    (Ray 2.60 logs it; 2.61 does not, so its logger and text are given here, not Ray's private call)."""
    ray = pytest.importorskip("ray")
    import logging

    from mfsgen.runner.executors.ray import RayExecutor

    notes = logging.getLogger("ray._private.authentication.authentication_token_setup")
    note = "Token authentication is enabled for this Ray cluster. Set RAY_AUTH_MODE=disabled to turn it off."

    printed: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: printed.append(record.getMessage())  # type: ignore[method-assign]
    monkeypatch.setattr(logging.getLogger("ray"), "handlers", [handler])
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **_: notes.warning(note))
    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 1.0})
    RayExecutor(1, 1, WorkerSetup(os.getpid()), "local").connect()
    assert printed == []
    notes.warning(note)  # outside the run's ray.init it is Ray's to say
    assert printed == [note]


def test_a_dask_address_where_no_scheduler_answers_names_the_setting():
    dask = pytest.importorskip("dask")
    from mfsgen.runner.executors.dask import DaskExecutor

    with socket.socket() as closed, dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        closed.bind(("127.0.0.1", 0))  # bound, never listening: a connection to it is refused
        address = f"tcp://127.0.0.1:{closed.getsockname()[1]}"
        with pytest.raises(ExecutorError, match=f"executor.address '{address}': cannot join a Dask scheduler"):
            DaskExecutor(1, 1, WorkerSetup(os.getpid()), address).start()


class _QuietHandler(http.server.BaseHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


def _banner_server(server: socket.socket) -> None:
    """An SSH-like service: it speaks first, then holds the connection."""
    connection, _ = server.accept()
    connection.sendall(b"SSH-2.0-OpenSSH_9.6\r\n")
    connection.recv(1 << 16)
    connection.close()


@pytest.mark.parametrize("service", ["ssh", "http"])
def test_a_dask_address_where_another_service_answers_is_one_line_in_bounded_time(service):
    """An SSH banner was read as a frame length (a traceback of a 2.82 EiB allocation); an HTTP
    port (the dashboard's 8787 for 8786) was waited on for ever."""
    dask = pytest.importorskip("dask")
    from mfsgen.runner.executors.dask import DaskExecutor

    with contextlib.ExitStack() as stack:
        stack.enter_context(dask.config.set({"distributed.comm.timeouts.connect": "1s"}))
        if service == "http":
            server = stack.enter_context(http.server.ThreadingHTTPServer(("127.0.0.1", 0), _QuietHandler))
            threading.Thread(target=server.serve_forever, daemon=True).start()
            stack.callback(server.shutdown)
            port = server.server_address[1]
        else:
            listening = stack.enter_context(socket.socket())
            listening.bind(("127.0.0.1", 0))
            listening.listen()
            threading.Thread(target=_banner_server, args=(listening,), daemon=True).start()
            port = listening.getsockname()[1]
        address = f"tcp://127.0.0.1:{port}"
        with pytest.raises(ExecutorError, match=f"executor.address '{address}': cannot join a Dask scheduler: ") as refused:
            DaskExecutor(1, 1, WorkerSetup(os.getpid()), address).start()
    assert "\n" not in str(refused.value)  # whichever way distributed fails on it: within twice its connect timeout
    assert service == "http" or "the service there speaks no Dask protocol" in str(refused.value)


class LateWorkers(Executor):
    """Workers on other machines, none there when the run checks them (they join later): threads
    of this process standing in for them."""

    name = "late"

    @property
    def remote(self) -> bool:
        return True

    def start(self) -> None:
        self.pool = ThreadPoolExecutor(self.jobs)

    def stop(self) -> None:
        if hasattr(self, "pool"):
            self.pool.shutdown(wait=True)

    def submit(self, call: Callable[..., Any], *args: Any) -> Future[Any]:
        return self.pool.submit(call, *args)


def test_a_worker_with_other_software_that_joins_after_the_check_stops_the_run_before_writing(tmp_path, monkeypatch):
    """Its first shard task compares its software with the run's (an autoscaled cluster's node
    that was not there when the run checked its workers): one error line, no shard written."""
    from mfsgen.common.software import software
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner import shard
    from mfsgen.runner.run import RunError, run

    write_photos(tmp_path / "photos", 2)
    run_software = software()

    def here() -> dict[str, str]:  # a worker's thread stands in for another machine
        other = threading.current_thread() is not threading.main_thread()
        return {**run_software, "numpy": "1.26.0"} if other else run_software

    monkeypatch.setattr(shard, "software", here)
    raw = {
        "name": "late",
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 1},
        "executor": {"backend": f"{__name__}:LateWorkers", "n_jobs": 2},
        "images": {"min_size": [128, 80], "max_long_side": 160},
        "depth": {"model": "builtin"},
    }
    resolved = manifest_module.validate(raw, allow_import=[__name__])
    expected = f"has other software than the run \\(numpy 1.26.0 here, {software()['numpy']} in the run\\): its shards may differ"
    with pytest.raises(RunError, match=expected):
        run(resolved, progress=False)
    assert not list((tmp_path / "out" / "shards").glob("*.tar"))


class _WithoutTheUsersModule(importlib.abc.MetaPathFinder):
    """A worker's Python where the user's step module is not installed."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name == "tests.extensions" or name.startswith("tests.extensions."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)


def _lose_the_users_module() -> None:
    sys.meta_path.insert(0, _WithoutTheUsersModule())


class LateWorkersWithoutTheModule(LateWorkers):
    """Workers that join after the check, in processes of their own that lack the step's module."""

    name = "late-without"
    one_job_here = False

    def start(self) -> None:
        context = multiprocessing.get_context("spawn")
        self.pool = ProcessPoolExecutor(self.jobs, mp_context=context, initializer=_lose_the_users_module)


@pytest.fixture
def users_module():
    """tests/extensions/my_extensions.py imported for one test only: the member it registers
    (edges.png) must not reach the rest of the suite's runs."""
    from mfsgen.shards import members

    saved = list(members._REGISTERED)
    yield
    sys.modules.pop("tests.extensions.my_extensions", None)
    members._REGISTERED[:] = saved


def test_a_worker_that_joins_after_the_check_without_a_steps_module_stops_the_run_naming_it(tmp_path, users_module):
    """Its shard task carries the run's steps as bytes that it loads itself: a worker that cannot is
    one error line naming it and the module (not the backend's traceback while it unpacks the task)."""
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner.run import RunError, run

    write_photos(tmp_path / "photos", 2)
    raw = {
        "name": "late",
        "pipeline": str(_users_pipeline(tmp_path)),
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 1},
        "executor": {"backend": f"{__name__}:LateWorkersWithoutTheModule", "n_jobs": 1},
        "images": {"min_size": [128, 80], "max_long_side": 160},
    }
    resolved = manifest_module.validate(raw, allow_import=[__name__, "tests.extensions"])
    where = socket.gethostname()
    expected = f"the worker on {where} cannot load the run's steps \\(ModuleNotFoundError: No module named 'tests.extensions'\\)"
    with pytest.raises(RunError, match=expected):
        run(resolved, progress=False)
    assert not list((tmp_path / "out" / "shards").glob("*.tar"))


def _users_pipeline(tmp_path: Path) -> Path:
    """A synthesis method of the user's own module (tests/extensions/my_extensions.py)."""
    pipeline = tmp_path / "pipeline.yaml"
    steps = ["images", {"synthesis": {"method": "tests.extensions.my_extensions:SHIFT", "shift": [3.0, 5.0]}}, "encode"]
    pipeline.write_text(yaml.safe_dump({"description": "a user's own", "steps": steps}))
    return pipeline


def test_a_ray_cluster_without_a_cpu_stops_the_run_naming_it_instead_of_waiting_for_ever(monkeypatch):
    """Each shard task needs a CPU: Ray keeps them pending for ever on a cluster with none (a head
    started with --num-cpus 0 and no worker node); the run waits CPU_WAIT_SECONDS for an autoscaler."""
    pytest.importorskip("ray")
    from types import SimpleNamespace

    from mfsgen.runner.executors import ray as ray_executor

    monkeypatch.setattr(ray_executor, "CPU_WAIT_SECONDS", 0)
    cluster = SimpleNamespace(cluster_resources=lambda: {"memory": 1e9})
    executor = ray_executor.RayExecutor(1, 1, WorkerSetup(os.getpid()), "127.0.0.1:6379")
    with pytest.raises(ExecutorError, match="the Ray cluster at 127.0.0.1:6379 has no CPU for the shard tasks .*ray start"):
        executor._wait_for_a_cpu(cluster)
    executor._wait_for_a_cpu(SimpleNamespace(cluster_resources=lambda: {"CPU": 1.0}))  # returns at once


def test_ray_asks_every_node_even_those_of_one_machine(monkeypatch):
    """Nodes of one machine share its address: each node's answer is kept under its address and
    ID, so one node's problem is not overwritten by another's answer (a flaky check before)."""
    pytest.importorskip("ray")
    from types import SimpleNamespace

    from mfsgen.runner.executors import ray as ray_executor

    nodes = [{"Alive": True, "NodeManagerAddress": "10.0.0.7", "NodeID": f"{i:02x}" * 28} for i in (1, 2, 3)]
    nodes.append({"Alive": False, "NodeManagerAddress": "10.0.0.7", "NodeID": "dead" * 14})
    answers = iter(["blind", "fine", "fine"])

    class Call:
        def options(self, **options):  # noqa: ANN003, ANN202
            return SimpleNamespace(remote=lambda *args: next(answers))

    fake = SimpleNamespace(nodes=lambda: nodes, remote=lambda call: Call(), get=lambda ref: ref)
    fake.exceptions = SimpleNamespace(RayError=RuntimeError)
    executor = ray_executor.RayExecutor(1, 1, WorkerSetup(os.getpid()), "127.0.0.1:6379")
    monkeypatch.setattr(executor, "connect", lambda: fake)
    assert executor.on_every_worker(print) == {
        "10.0.0.7 (node 01010101)": "blind",
        "10.0.0.7 (node 02020202)": "fine",
        "10.0.0.7 (node 03030303)": "fine",
    }


def test_network_actors_of_more_gpus_than_any_ray_node_has_are_refused_at_once(monkeypatch):
    """Two nodes of one GPU each: an actor of actor_gpus 2 fits on neither, and Ray kept it pending
    for ACTOR_START_SECONDS (600 s) without a word before the run stopped."""
    pytest.importorskip("ray")
    from types import SimpleNamespace

    from mfsgen.runner.executors import ray as ray_executor

    nodes = [{"Alive": True, "NodeID": f"{i:02x}" * 28, "Resources": {"CPU": 4.0, "GPU": 1.0}} for i in (1, 2)]
    fake = SimpleNamespace(cluster_resources=lambda: {"CPU": 8.0, "GPU": 2.0}, nodes=lambda: nodes)
    executor = ray_executor.RayExecutor(1, 1, WorkerSetup(os.getpid()), "127.0.0.1:6379")
    executor.actor_gpus = 2.0
    monkeypatch.setattr(executor, "connect", lambda: fake)
    refused = r"executor.actor_gpus 2: no node of the Ray cluster at 127.0.0.1:6379 has 2 GPUs \(the most on one: 1\)"
    with pytest.raises(ExecutorError, match=refused):
        executor.network_host.serve("depth", object())


def test_a_local_dask_cluster_takes_another_dashboard_port_without_a_warning(recwarn):
    """Another run's cluster holds the dashboard's port (8787): distributed warned in four lines."""
    pytest.importorskip("dask")
    from mfsgen.runner.executors.dask import DaskExecutor

    with socket.socket() as holder:
        with contextlib.suppress(OSError):  # held by something else already: as good
            holder.bind(("", 8787))
            holder.listen()
        executor = DaskExecutor(1, 1, WorkerSetup(os.getpid()))
        try:
            link = executor.connect().dashboard_link
        finally:
            executor.stop()
    assert ":8787/" not in link
    assert not [w for w in recwarn if "already in use" in str(w.message)], [str(w.message) for w in recwarn]


def test_ray_init_leaves_the_process_s_sigterm_handler_in_place():
    """ray.init installs its core worker's SIGTERM handler (a C++ stack dump, exit 15), where a
    preempted run of every other backend stops as a Ctrl-C stops it (exit 143)."""
    from mfsgen.runner.executors.ray import _init

    class FakeRay:
        def init(self, **_: Any) -> None:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as Ray's core worker does

    def ours(number: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, ours)
    try:
        _init(FakeRay(), "local", 1)
        assert signal.getsignal(signal.SIGTERM) is ours
    finally:
        signal.signal(signal.SIGTERM, previous)


def test_a_run_starts_no_more_local_workers_than_it_has_shards_to_do(tmp_path, monkeypatch):
    """--n-jobs 100000 for a few shards started that many worker processes (and hung)."""
    from mfsgen.runner import manifest as manifest_module
    from mfsgen.runner.executors import loky
    from mfsgen.runner.run import run
    from tests.helpers.manifests import folder_run

    write_photos(tmp_path / "photos", 3)
    started: list[int] = []
    real = loky.start_pool
    monkeypatch.setattr(loky, "start_pool", lambda jobs, *args: started.append(jobs) or real(jobs, *args))
    raw = folder_run(
        tmp_path / "photos",
        tmp_path / "out",
        2,
        images={"min_size": [64, 48], "max_long_side": 96},
        executor={"backend": "loky", "n_jobs": 16},
    )
    assert run(manifest_module.validate(raw), progress=False)["ok"] == 3
    assert started == [2]  # two shards to do
