"""Shards on a Dask cluster: a scheduler given by ``executor.address``, else a local one.

Dask manages its workers: it reschedules the task of a worker that died and raises
``KilledWorker`` once a task has killed ``distributed.scheduler.allowed-failures`` workers, which
ends the run (finished shards are kept). Workers may be on other machines, so progress comes per
shard, and each task prepares its process itself (``WorkerSetup.prepare`` is idempotent).
"""

from __future__ import annotations

import logging
import threading
import warnings
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from mfsgen.common.parent_watch import ctrl_c_deferred
from mfsgen.runner.executors.base import Executor, ExecutorError, R, ShardTask

log = logging.getLogger("mfsgen")


def _join(client: Callable[[str], Any], address: str) -> Any:
    """``client(address)``, a Dask client of the scheduler there; ExecutorError, in one line, when
    none answers within twice distributed's connect timeout. Its own timeout covers the connection
    only: a service that accepts it and never answers (the dashboard's port, 8787, for 8786) was
    waited on for ever, and one that speaks first (an SSH banner) was read as a frame length (a
    traceback of a 2.82 EiB allocation). Joined in a thread of its own, left behind on a timeout
    (the run stops)."""
    import dask

    timeout = 2 * dask.utils.parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"))
    joined: Future[Any] = Future()

    def join() -> None:
        try:
            joined.set_result(client(address))
        except BaseException as error:  # whatever it is, the run reports it in one line
            joined.set_exception(error)

    threading.Thread(target=join, name="mfsgen-dask-join", daemon=True).start()
    try:
        return joined.result(timeout=timeout)
    except TimeoutError:
        problem = f"no Dask scheduler answered within {timeout:g} s (the dashboard's port, or another service's?)"
    except OSError as error:  # distributed's timeouts and refusals
        problem = " ".join(str(error).split())
    except Exception as error:  # a service that is none: its first bytes read as a message (a length of EiB)
        problem = f"the service there speaks no Dask protocol ({type(error).__name__}: {' '.join(str(error).split())})"
    raise ExecutorError(f"executor.address {address!r}: cannot join a Dask scheduler: {problem}")


class DaskExecutor(Executor[R]):
    name = "dask"
    joins_address = True
    worker_kind = "the Dask workers"
    reports_batches = False
    one_job_here = False  # a cluster (given by address) is used even for one worker
    _client: Any = None
    _cluster: Any = None

    @property
    def remote(self) -> bool:
        return self.address is not None  # a cluster given by address; a local one runs on this machine

    @property
    def workers(self) -> str:
        return f"the Dask cluster at {self.address}" if self.address else "a local Dask cluster"

    def connect(self) -> Any:
        """The run's Dask client (once: the worker check needs it before the shard tasks start)."""
        if self._client is not None:
            return self._client
        try:
            import dask
            from dask.distributed import Client, LocalCluster
        except ImportError as error:
            raise ExecutorError(
                "executor.backend 'dask' needs the dask extra: pip install -e '.[dask]' in the mfsgen checkout"
            ) from error
        if self.address is None:
            # A worker a Ctrl-C met while Python started there died, and the cluster's close then
            # waited for it for ever. Started in `ctrl_c_deferred`, the cluster's threads and every
            # worker process they spawn (a restart too) keep SIGINT blocked for good, and only the
            # run answers it, once the cluster is kept for stop().
            # the scheduler it starts gives a dying shard the attempts every backend gives (it reads its config once)
            failures = dask.config.set({"distributed.scheduler.allowed-failures": self.allowed_failures})
            with ctrl_c_deferred(), warnings.catch_warnings(), failures:
                # another run's cluster holds the dashboard's port: this one takes another, which
                # `mfsgen run -v` logs below, without distributed's four lines of warning
                warnings.filterwarnings("ignore", message=r"Port \d+ is already in use", category=UserWarning)
                self._cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1, processes=True)
            self._client = Client(self._cluster)
        else:
            self._client = _join(Client, self.address)
        log.info("dask dashboard: %s", self._client.dashboard_link)
        return self._client

    def start(self) -> None:
        self.connect()

    def on_every_worker(self, call: Callable[..., Any], *args: Any) -> dict[str, Any]:
        """``call(*args)`` on every worker the scheduler has now, by worker address."""
        return dict(self.connect().run(call, *args, on_error="return"))

    def stop(self) -> None:
        # a Ctrl-C inside a local cluster's close left it closing for ever (the run never ended):
        # it comes once the cluster is closed
        with ctrl_c_deferred():
            if self._client is not None:
                if self._cluster is not None:  # a local cluster's workers print in the run's terminal
                    self._client.run(_quiet_distributed, on_error="ignore")
                self._client.close()
            if self._cluster is not None:
                self._cluster.close()
            self._client = self._cluster = None

    def gave_up(self, error: BaseException, task: ShardTask) -> ExecutorError | None:
        from dask.distributed import KilledWorker

        if not isinstance(error, KilledWorker):
            return None
        return ExecutorError(
            f"shard {task.shard}: every Dask worker that ran it died ({str(error).split('. ')[0]}); "
            "every finished shard is kept: rerun the same command to resume"
        )

    def submit(self, call: Callable[..., R], *args: Any) -> Future[R]:
        # a shard is not a pure function of its arguments to Dask: it writes files, so never dedupe
        remote = self._client.submit(call, *args, pure=False)
        here: Future[R] = Future()
        remote.add_done_callback(lambda done: threading.Thread(target=_fetch, args=(done, here), daemon=True).start())
        return here


def _quiet_distributed() -> None:
    """Silence distributed's log in this worker: stopped in the middle of a shard (a Ctrl-C, a
    failed run), a worker logs its cancelled task and its lost scheduler, with tracebacks, after
    the run's own last line said what happened."""
    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name.startswith("distributed"):
            logging.getLogger(name).setLevel(logging.CRITICAL)


def _fetch(remote: Any, here: Future[R]) -> None:
    """Bring a finished task's result (or error) into ``here``, in a thread of its own.

    A result still on a worker that dies is lost: Dask computes it again, on a worker that may
    never come (the last one died), and ``result()`` waits until then. Waited for here, not in the
    run's loop or on Dask's one callback thread, the task that killed that worker still reaches
    the run as its error (``gave_up``) and ends it.
    """
    try:
        here.set_result(remote.result())
    except BaseException as error:  # noqa: BLE001 - handed to the run, which raises it
        here.set_exception(error)
