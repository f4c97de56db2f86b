"""Shards on a Ray cluster: an existing one (``executor.address``: ``auto``, ``host:port``,
``ray://host:port``) or one started in this process (``local``, the default without
``RAY_ADDRESS``).

Each shard is a Ray task of one CPU. Ray manages its workers: it runs again the task of a worker
(or node) that died, at most ``executor.allowed_failures`` times, then the run stops with an
error naming the shard (finished shards are kept), as with Dask. Workers may be on other
machines: progress comes per shard, each task prepares its process itself, and every node must
run the run's software and see its local folders (a shared file system), which
`mfsgen.runner.executors.workers` checks on each node before any shard starts. Stopping the executor (the run's
end, Ctrl-C) cancels the run's tasks; a killed CLI takes them with it, as Ray ends the tasks of
a driver that is gone. The user's cluster itself stays up.
"""

from __future__ import annotations

import itertools
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from mfsgen.common.parent_watch import ctrl_c_deferred
from mfsgen.runner.executors.base import Executor, ExecutorError, R, ShardTask

log = logging.getLogger("mfsgen")
# Ray's own address words: find a running cluster (RAY_ADDRESS included), or start one here.
AUTO, LOCAL = "auto", "local"
CLIENT, CLIENT_PORT = "ray://", 10001  # how a Ray Client server's address starts; its default port
# Seconds the cluster has to place the network actors and open their sessions (a model loading
# onto a GPU takes a while; an actor that cannot be placed waits for ever otherwise).
ACTOR_START_SECONDS = 600
# Seconds a cluster's head has to accept a connection: ray.init retries an address where none
# answers for about ten minutes (20 tries of its GCS client, each waiting 30 s), a hang to a user.
HEAD_CONNECT_SECONDS = 10
# Seconds a cluster without a CPU has to get one (an autoscaler adding a node) before the run
# stops: each shard task needs one, and Ray would keep them pending for ever.
CPU_WAIT_SECONDS = 300


@dataclass(frozen=True)
class _Outcome:
    """A task's result or its own exception, returned as a value: Ray would wrap the exception
    in a RayTaskError whose message carries the worker's traceback."""

    value: Any = None
    error: BaseException | None = None


def _run_task(call: Callable[..., Any], *args: Any) -> _Outcome:
    try:
        return _Outcome(value=call(*args))
    except Exception as error:  # noqa: BLE001 - handed back to the run's process as itself
        return _Outcome(error=error)


class NetworkActor:
    """A Ray actor holding the sessions of the run's networks on one device (made a remote class
    by :class:`RayNetworks`): a session opens when its network is added, so the model file may
    go once the actors have it. Ray runs an actor's calls one at a time: one device, one call."""

    def __init__(self) -> None:
        self.networks: dict[str, Any] = {}

    def add(self, name: str, network: Any) -> list[str]:
        network.session  # noqa: B018 - opened now, on this actor's device
        self.networks[name] = network
        return list(network.providers)

    def run(self, name: str, feeds: Any, outputs: Any) -> list[Any]:
        return self.networks[name].run(feeds, outputs)


@dataclass(frozen=True)
class ServedNetwork:
    """A worker's stand-in for a network whose session lives in the run's Ray actors: ``run``
    sends one inference call (its arrays through Ray's object store) to one of them and returns
    the outputs. Every actor runs the same graph on the same provider, so which one answers
    never changes a byte; each worker process spreads its calls over them."""

    actors: tuple[Any, ...]
    name: str
    providers: tuple[str, ...]

    def run(self, feeds: Any, outputs: Any) -> list[Any]:
        import ray

        actor = self.actors[(os.getpid() + next(_calls)) % len(self.actors)]
        return ray.get(actor.run.remote(self.name, feeds, outputs))


_calls = itertools.count()


class RayNetworks:
    """The run's networks in Ray actors: one actor per ``executor.actor_gpus`` GPUs of the cluster
    (one per GPU by default), each holding every network of the run, or one actor on a CPU when
    the cluster has no GPU; ended with the executor."""

    def __init__(self, executor: RayExecutor) -> None:
        self.executor = executor
        self.actors: tuple[Any, ...] = ()

    def _start(self, ray: Any) -> tuple[Any, ...]:
        gpus = float(ray.cluster_resources().get("GPU", 0))
        per_actor = self.executor.actor_gpus if gpus else 0.0
        # an actor is placed on one node: one that none has room for waited ACTOR_START_SECONDS, silent
        most = max((float(node["Resources"].get("GPU", 0)) for node in ray.nodes() if node.get("Alive")), default=0.0)
        if per_actor > most:
            raise ExecutorError(
                f"executor.actor_gpus {per_actor:g}: no node of {self.executor.workers} has {per_actor:g} GPUs "
                f"(the most on one: {most:g}), and each network actor runs on one node: lower executor.actor_gpus"
            )
        count = max(1, int(gpus // per_actor)) if per_actor else 1
        # num_cpus 0: a shard task waits while its call runs, so the actor works on that task's CPU
        remote = ray.remote(NetworkActor).options(num_cpus=0, num_gpus=per_actor)
        log.info("%d Ray actor(s) for the networks, %g GPU each", count, per_actor)
        return tuple(remote.remote() for _ in range(count))

    def serve(self, name: str, network: Any) -> ServedNetwork:
        """Every actor opens ``network``'s session; the workers' stand-in for it."""
        ray = self.executor.connect()
        if not self.actors:
            self.actors = self._start(ray)
        try:
            providers = ray.get([actor.add.remote(name, network) for actor in self.actors], timeout=ACTOR_START_SECONDS)[0]
        except ray.exceptions.GetTimeoutError as error:
            raise ExecutorError(
                f"{name}: the Ray cluster could not place its {len(self.actors)} network actor(s) of "
                f"{self.executor.actor_gpus:g} GPU each in {ACTOR_START_SECONDS} s: lower executor.actor_gpus"
            ) from error
        except ray.exceptions.RayError as error:
            raise ExecutorError(f"{name}: a Ray actor could not open the network: {error}") from error
        return ServedNetwork(self.actors, name, tuple(providers))

    def stop(self) -> None:
        import ray

        if ray.is_initialized():
            for actor in self.actors:
                ray.kill(actor)
        self.actors = ()


def _as_ray_reads(address: str) -> str:
    """``address`` as ``ray.init`` reads it: ``auto`` is RAY_ADDRESS's when that is set (a Ray
    Client address included)."""
    return (os.environ.get("RAY_ADDRESS") or AUTO) if address == AUTO else address


def _ray_client(address: str) -> bool:
    """Whether ``ray.init(address)`` joins through Ray Client (``ray://``), which starts no Ray
    core worker in this process."""
    return _as_ray_reads(address).startswith(CLIENT)


def _without_token_note(record: logging.LogRecord) -> bool:
    """False for Ray's note that the cluster it starts (or finds on this machine) checks a token,
    and how to opt out: a line on every run's terminal that its user has nothing to do about (Ray
    2.60 logs it; 2.61 does not, and warns only when the check is turned off, which is kept)."""
    return not record.getMessage().startswith("Token authentication is enabled for this Ray cluster")


def _init(ray: Any, address: str, cpus: int | None) -> None:
    """``ray.init`` for the run: no dashboard, Ray's warnings and errors only, its workers' output
    left in the cluster's log files (a run's terminal has mfsgen's lines), without the token note."""
    notes = logging.getLogger("ray._private.authentication.authentication_token_setup")
    notes.addFilter(_without_token_note)
    # ray.init installs its core worker's SIGTERM handler (a C++ stack dump, exit 15): the process's
    # own comes back, so that a preempted run stops as every other backend's does
    main_thread = threading.current_thread() is threading.main_thread()
    on_sigterm = signal.getsignal(signal.SIGTERM) if main_thread else None
    try:
        ray.init(address=address, num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    finally:
        notes.removeFilter(_without_token_note)
        if on_sigterm is not None:
            signal.signal(signal.SIGTERM, on_sigterm)


def _reach_head(address: str) -> None:
    """Raise ConnectionError unless the head that ``ray.init(address)`` would join (``auto``
    resolved as Ray does), or its Ray Client server (``ray://host[:port]``), accepts a TCP
    connection within HEAD_CONNECT_SECONDS and answers as a gRPC server does; ``local`` has
    nothing to reach."""
    address = _as_ray_reads(address)
    what = "Ray head"
    if address.startswith(CLIENT):  # Ray Client waited 30 s for a server that is not there, and warned
        url = urlsplit(address)
        head: str | None = f"{url.hostname}:{url.port or CLIENT_PORT}"
        what = "Ray Client server"
    else:
        try:  # private: where Ray resolves "auto" and the head's host as ray.init does
            from ray._private.services import canonicalize_bootstrap_address
        except ImportError:  # moved in another Ray release: ray.init's own retries remain
            return
        head = canonicalize_bootstrap_address(address)  # host:port, None for a cluster started here
    if head is None:
        return
    host, _, port = head.rpartition(":")
    where = head if head in address else f"{head} ({address}, as Ray resolves it)"
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=HEAD_CONNECT_SECONDS) as connection:
            speaks_grpc = os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true") or _answers_http2(connection)
    except OSError as error:
        raise ConnectionError(f"no {what} answers at {where} ({error})") from error
    if not speaks_grpc:
        raise ConnectionError(
            f"the service at {where} is no {what} (it answers no gRPC): another port of the head's, such as the "
            "dashboard's (8265), or another service's"
        )


# A gRPC server (Ray's GCS, its Ray Client server) answers HTTP/2's client preface with a SETTINGS
# frame; a service that accepts the connection and is none of them made ray.init retry for minutes.
_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
_SETTINGS_FRAME = 0x04


def _answers_http2(connection: socket.socket) -> bool:
    """Whether the server at ``connection`` answers HTTP/2's client preface with a SETTINGS frame
    (its first frame header: 9 bytes, the type the fourth) within the connection's timeout."""
    connection.sendall(_HTTP2_PREFACE)
    header = b""
    try:
        while len(header) < 9 and (chunk := connection.recv(9 - len(header))):
            header += chunk
    except TimeoutError:
        return False
    return len(header) == 9 and header[3] == _SETTINGS_FRAME


class RayExecutor(Executor[R]):
    name = "ray"
    joins_address = True
    worker_kind = "the Ray nodes"
    reports_batches = False
    one_job_here = False  # a cluster is used even for one worker
    _ray: Any = None
    _task: Any = None
    _joined = False  # this executor connected to the cluster (else the process was already connected)
    _pending: dict[Any, Future[Any]]

    def address_to_join(self) -> str:
        """The address handed to ``ray.init``: the manifest's, else ``RAY_ADDRESS``'s cluster, else local."""
        if self.address is not None:
            return self.address
        return AUTO if os.environ.get("RAY_ADDRESS") else LOCAL

    actor_gpus = 1.0
    _networks: RayNetworks | None = None

    def configure(self, settings: Any) -> None:
        self.actor_gpus = settings.actor_gpus

    @property
    def workers(self) -> str:
        return f"the Ray cluster at {self.address_to_join()}"

    @property
    def remote(self) -> bool:
        """A cluster's workers may be on other machines; one started here has them on this one."""
        return self.address_to_join() != LOCAL

    @property
    def network_host(self) -> RayNetworks:
        """Where the run's services place their networks: Ray actors (ended with the executor)."""
        if self._networks is None:
            self._networks = RayNetworks(self)
        return self._networks

    def connect(self) -> Any:
        """The ``ray`` module, connected to the run's cluster (once; services may need it before
        the shard tasks start)."""
        if self._ray is not None:
            return self._ray
        try:
            import ray
        except ImportError as error:
            raise ExecutorError("executor.backend 'ray' needs the ray extra: pip install 'mfsgen[ray]'") from error
        address = self.address_to_join()
        # a driver that is connected already (a notebook, a Ray job's entrypoint) runs on its cluster
        self._joined = not ray.is_initialized()
        # a cluster started here gets the run's workers as its CPUs; an existing one has its own
        cpus = self.jobs if address == LOCAL else None
        try:
            if self._joined:
                _reach_head(address)
            # A Ctrl-C inside ray.init left its core worker half made, which stop() never shut down:
            # the process crashed at its exit (Ray's exit handler racing its threads: SIGSEGV after
            # the run's last line), and a cluster started here left its agents running. It comes
            # once the connection is kept for stop(). Ray Client starts no core worker, and its
            # connection may wait 30 s for a server that is not there: a Ctrl-C stops that at once.
            with nullcontext() if _ray_client(address) else ctrl_c_deferred():
                if self._joined:
                    _init(ray, address, cpus)
                self._ray, self._pending = ray, {}
        except (ConnectionError, RuntimeError, ValueError) as error:
            raise ExecutorError(f"executor.address {address!r}: cannot join a Ray cluster: {error}") from error
        log.info("ray cluster: %s, %d CPUs", address, int(ray.cluster_resources().get("CPU", 0)))
        return ray

    def _wait_for_a_cpu(self, ray: Any) -> None:
        """Return once the cluster has a CPU for the shard tasks; ExecutorError after CPU_WAIT_SECONDS."""
        deadline = time.monotonic() + CPU_WAIT_SECONDS
        if ray.cluster_resources().get("CPU", 0) >= 1:
            return
        log.warning("%s has no CPU for the shard tasks; waiting up to %d s for a node with one", self.workers, CPU_WAIT_SECONDS)
        while ray.cluster_resources().get("CPU", 0) < 1:
            if time.monotonic() > deadline:
                raise ExecutorError(
                    f"{self.workers} has no CPU for the shard tasks (each needs one) after {CPU_WAIT_SECONDS} s: "
                    "start a node with CPUs (ray start --address HEAD:PORT --num-cpus N)"
                )
            time.sleep(1)

    def start(self) -> None:
        ray = self.connect()
        self._wait_for_a_cpu(ray)
        # Ray runs a task again when its worker dies (not when it raises), allowed_failures times
        self._task = ray.remote(_run_task).options(num_cpus=1, max_retries=self.allowed_failures, retry_exceptions=False)

    def stop(self) -> None:
        if self._ray is None:
            return
        # a Ctrl-C half-way left the core worker to the crash at exit above: it comes once stopped
        with ctrl_c_deferred():
            for ref in list(self._pending):
                self._ray.cancel(ref, force=True)
            if self._networks is not None:
                self._networks.stop()
            if self._joined:
                self._ray.shutdown()  # leaves a cluster this run joined running; ends one it started
            self._ray = self._task = None

    def submit(self, call: Callable[..., R], *args: Any) -> Future[R]:
        assert self._task is not None, "submit() outside the executor's block"
        ref = self._task.remote(call, *args)
        future: Future[R] = Future()
        self._pending[ref] = future
        ref.future().add_done_callback(lambda done: self._settle(ref, done))
        return future

    def _settle(self, ref: Any, done: Future[_Outcome]) -> None:
        future = self._pending.pop(ref, None)
        if future is None or future.done():
            return
        error = done.exception()
        if error is not None:
            future.set_exception(error)
        elif done.result().error is not None:
            future.set_exception(done.result().error)
        else:
            future.set_result(done.result().value)

    def gave_up(self, error: BaseException, task: ShardTask) -> ExecutorError | None:
        from ray import exceptions

        if not isinstance(error, exceptions.RayError) or isinstance(error, exceptions.RayTaskError):
            return None
        cause = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        return ExecutorError(
            f"shard {task.shard}: every Ray worker that ran it died ({type(error).__name__}: {cause}); "
            "every finished shard is kept: rerun the same command to resume"
        )

    def on_every_worker(self, call: Callable[..., Any], *args: Any) -> dict[str, Any]:
        """``call(*args)`` on every alive node of the cluster, by the node's address and ID (nodes
        of one machine share its address)."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        ray = self.connect()
        nodes = [node for node in ray.nodes() if node.get("Alive")]
        remote = ray.remote(call)
        refs = [
            remote.options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False)).remote(
                *args
            )
            for node in nodes
        ]
        found: dict[str, Any] = {}
        for node, ref in zip(nodes, refs, strict=True):
            where = f"{node['NodeManagerAddress']} (node {node['NodeID'][:8]})"
            try:
                found[where] = ray.get(ref)
            except ray.exceptions.RayError as error:  # a node that cannot load or run ``call``
                found[where] = error
        return found
