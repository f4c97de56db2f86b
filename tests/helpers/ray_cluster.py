"""A Ray cluster of separate processes on 127.0.0.1 for tests: a head node and worker nodes
started with ``ray start``, each with a temporary folder of its own, as on machines of their own.
Everything is stopped on the way out (the process groups of the ``ray start --block`` commands)."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[2]
DEADLINE = 120  # seconds any one wait may take before the test fails (a service that hangs)
RAY = Path(sys.executable).with_name("ray")
# Every process of the cluster and every driver authenticates with this token (Ray's token auth).
AUTHENTICATION = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
# This process's drivers too, before anything imports ray (it reads its auth mode once a process).
os.environ.update(AUTHENTICATION)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def environment(folder: Path) -> dict[str, str]:
    """A process's environment: this checkout's mfsgen, a temporary folder of its own."""
    (folder / "tmp").mkdir(parents=True, exist_ok=True)
    return {**os.environ, **AUTHENTICATION, "PYTHONPATH": str(ROOT), "TMPDIR": str(folder / "tmp")}


@dataclass
class RayCluster:
    address: str
    folder: Path
    nodes: list[subprocess.Popen] = field(default_factory=list)

    def start_node(self, name: str, wrap: Sequence[str] = ()) -> subprocess.Popen:
        """A worker node of one CPU (``wrap``: a command it runs under, e.g. another mount namespace)."""
        folder = self.folder / name
        command = [*wrap, str(RAY), "start", "--address", self.address, "--node-ip-address", "127.0.0.1"]
        node = _start([*command, "--num-cpus", "1", "--block", "--disable-usage-stats"], folder)
        self.nodes.append(node)
        return node

    def wait_for_nodes(self, count: int) -> None:
        import ray

        deadline = time.monotonic() + DEADLINE
        with connected(self.address):
            while len([n for n in ray.nodes() if n.get("Alive")]) < count:
                assert time.monotonic() < deadline, "the Ray nodes did not join"
                time.sleep(0.2)

    def stop_node(self, node: subprocess.Popen) -> None:
        _stop(node)
        self.nodes.remove(node)


@contextmanager
def connected(address: str) -> Iterator[None]:
    import ray

    ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level="error")
    try:
        yield
    finally:
        ray.shutdown()


def _start(command: list[str], folder: Path) -> subprocess.Popen:
    env = environment(folder)
    with open(folder / "log.txt", "w") as log:  # the process writes its own copy of the descriptor
        return subprocess.Popen(command, cwd=folder, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(timeout=5)  # a node that does not stop at once is ended
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()


@contextmanager
def ray_cluster(folder: Path, workers: int = 1) -> Iterator[RayCluster]:
    """A head node of one CPU and ``workers`` worker nodes of one CPU each."""
    port = free_port()
    cluster = RayCluster(f"127.0.0.1:{port}", folder)
    head = [str(RAY), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "1"]
    # Ray's sockets live in its temporary folder, and a socket's path has at most 107 bytes
    sessions = tempfile.mkdtemp(prefix="mfsgen-ray-")
    head += ["--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", sessions, "--block"]
    (folder / "head").mkdir(parents=True)
    cluster.nodes.append(_start(head, folder / "head"))
    try:
        for i in range(workers):
            cluster.start_node(f"worker{i}")
        cluster.wait_for_nodes(1 + workers)
        yield cluster
    finally:
        for node in reversed(cluster.nodes):
            _stop(node)
        shutil.rmtree(sessions, ignore_errors=True)


def task_processes() -> list[psutil.Process]:
    """The Ray worker processes running a shard task now (Ray names them after the task)."""
    found = []
    for process in psutil.process_iter(["cmdline"]):
        if any("ray::_run_task" in part for part in process.info["cmdline"] or ()):
            found.append(process)
    return found
