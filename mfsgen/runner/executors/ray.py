"""Shards on a Ray cluster: an existing one (``executor.address``: ``auto``, ``host:port``,
``ray://host:port``) or one started in this process (``local``, the default without
``RAY_ADDRESS``).

Each shard is a Ray task of one CPU. Ray manages its workers: it runs again the task of a worker
(or node) that died, at most ``executor.allowed_failures`` times, then the run stops with an
error naming the shard (finished shards are kept), as with Dask. Workers may be on other
machines: progress comes per shard, each task prepares its process itself, and a local output
folder must be one that every node of the cluster sees (a shared file system), which
:meth:`RayExecutor.check_output` checks before any shard starts. Stopping the executor (the run's
end, Ctrl-C) cancels the run's tasks; a killed CLI takes them with it, as Ray ends the tasks of
a driver that is gone. The user's cluster itself stays up.
"""

from __future__ import annotations

import logging
import os
import secrets
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from mfsgen.runner.executors.base import Executor, ExecutorError, R, ShardTask

log = logging.getLogger("mfsgen")
# Ray's own address words: find a running cluster (RAY_ADDRESS included), or start one here.
AUTO, LOCAL = "auto", "local"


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


def _sees(path: str, token: str) -> bool:
    """On a node: whether the probe file the run's process wrote is there."""
    probe = os.path.join(path, token)
    return os.path.isfile(probe)


class RayExecutor(Executor[R]):
    name = "ray"
    reports_batches = False
    _ray: Any = None
    _task: Any = None
    _joined = False  # this executor connected to the cluster (else the process was already connected)
    _pending: dict[Any, Future[Any]]

    def address_to_join(self) -> str:
        """The address handed to ``ray.init``: the manifest's, else ``RAY_ADDRESS``'s cluster, else local."""
        if self.address is not None:
            return self.address
        return AUTO if os.environ.get("RAY_ADDRESS") else LOCAL

    def start(self) -> None:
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
                ray.init(
                    address=address, num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False
                )
        except (ConnectionError, RuntimeError, ValueError) as error:
            raise ExecutorError(f"executor.address {address!r}: cannot join a Ray cluster: {error}") from error
        self._ray, self._pending = ray, {}
        # Ray runs a task again when its worker dies (not when it raises), allowed_failures times
        self._task = ray.remote(_run_task).options(num_cpus=1, max_retries=self.allowed_failures, retry_exceptions=False)
        log.info("ray cluster: %s, %d CPUs", address, int(ray.cluster_resources().get("CPU", 0)))

    def stop(self) -> None:
        if self._ray is None:
            return
        for ref in list(self._pending):
            self._ray.cancel(ref, force=True)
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

    def check_output(self, out: str, local: bool) -> None:
        """Refuse a local output folder that a node of the cluster does not see: each alive node
        looks for a probe file written here (a shared file system passes, a node elsewhere with
        a folder of the same name does not)."""
        if not local:
            return  # object storage: every node reaches it through the run's Storage
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        token = f".ray-probe-{secrets.token_hex(8)}"
        probe = os.path.join(out, token)
        descriptor = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        os.close(descriptor)
        try:
            nodes = [node for node in self._ray.nodes() if node.get("Alive")]
            looks = [
                self._ray.remote(_sees)
                .options(num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(node["NodeID"], soft=False))
                .remote(out, token)
                for node in nodes
            ]
            seen = self._ray.get(looks)
        finally:
            os.remove(probe)
        blind = [node["NodeManagerAddress"] for node, sees in zip(nodes, seen, strict=True) if not sees]
        if blind:
            raise ExecutorError(
                f"output.dir {out} is a local folder that the Ray nodes at {', '.join(sorted(set(blind)))} do not see: "
                "put the output on a file system every node mounts at the same path, or on object storage (s3://...)"
            )
