"""The executor interface: run shard tasks somewhere, results in completion order.

An executor (as datatrove's ``PipelineExecutor`` subclasses) starts its workers, takes shard tasks
from an iterable (which may block: the depth pass hands out shards as their maps are ready), keeps
at most ``jobs`` of them in flight, yields each result as it completes, and runs a task again
when the worker process running it died, at most ``executor.allowed_failures`` + 1 times in all
(``MAX_SHARD_ATTEMPTS`` by default). Only tasks in flight when a worker died count an attempt: a
pool that breaks takes all of them with it.
Progress: a task's ``call`` gets a callback for the inputs it has done, per batch where the
backend can carry it (``reports_batches``), else None (the runner counts the shard once done).
"""

from __future__ import annotations

import logging
import pickle
import queue
import threading
from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, TypeVar

from mfsgen.common.steps import NetworkHost, ShardTask

log = logging.getLogger("mfsgen")
# Times a shard may be in flight in a pool that broke (its worker dying) before the run gives up, by
# default (``executor.allowed_failures`` + 1).
MAX_SHARD_ATTEMPTS = 3
R = TypeVar("R")
Progress = Callable[[int], None]


class ExecutorError(RuntimeError):
    """The executor cannot go on (the run stops with this message; finished shards are kept)."""


@dataclass(frozen=True)
class WorkerSetup:
    """How a worker process starts: it watches ``parent_pid`` (the run's process) from its first
    moment, then calls ``prepare(*args)`` (threads, memory)."""

    parent_pid: int
    prepare: Callable[..., None] | None = None
    args: tuple[Any, ...] = ()

    def pickled(self) -> bytes | None:
        return None if self.prepare is None else pickle.dumps((self.prepare, self.args))


TaskCall = Callable[[ShardTask, Progress | None], R]


class Executor(ABC, Generic[R]):
    """Runs shard tasks; use as a context manager around :meth:`run`."""

    name: ClassVar[str]
    reports_batches: ClassVar[bool] = True  # workers' per-batch progress reaches this process
    in_process: ClassVar[bool] = False  # tasks run in the run's process (its sessions serve them)
    one_job_here: ClassVar[bool] = True  # with n_jobs 1 the run's process does the work (no pool to start)
    worker_kind: ClassVar[str] = "the workers"  # what `on_every_worker`'s addresses are, for messages
    joins_address: ClassVar[bool] = False  # executor.address names a cluster it joins (else it is refused)

    def __init__(
        self,
        jobs: int,
        threads: int,
        setup: WorkerSetup,
        address: str | None = None,
        allowed_failures: int = MAX_SHARD_ATTEMPTS - 1,
    ) -> None:
        self.jobs, self.threads, self.setup, self.address = jobs, threads, setup, address
        self.allowed_failures = allowed_failures

    @property
    def remote(self) -> bool:
        """Whether workers may be on other machines, where 127.0.0.1 is not the run's process (the
        one place every "can workers reach the run's process" decision is made)."""
        return False

    @property
    def workers(self) -> str:
        """Where the workers are, for messages."""
        return f"the {self.name} executor"

    def __enter__(self) -> Executor[R]:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()

    @abstractmethod
    def start(self) -> None:
        """Start the workers (again, after a worker died)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop the workers; pending tasks are cancelled."""

    @abstractmethod
    def submit(self, call: Callable[..., R], *args: Any) -> Future[R]:
        """Run ``call(*args)`` on a worker."""

    def worker_died(self, error: BaseException) -> bool:
        """Whether ``error`` (a future's, or ``submit``'s) says a worker process is gone (run its tasks again)."""
        return False

    def gave_up(self, error: BaseException, task: ShardTask) -> ExecutorError | None:
        """The run-level error a future's ``error`` means, when the backend has given up on the
        task itself (Dask after its own retries); None: the task's own error, raised as it is."""
        return None

    def configure(self, settings: Any) -> None:
        """Read the backend's own ``executor`` settings (an ``ExecutorSettings``)."""

    def on_every_worker(self, call: Callable[..., Any], *args: Any) -> dict[str, Any]:
        """``call(*args)`` once on every worker (every node of a cluster of machines), by the
        worker's address; a worker where it failed has its exception. Backends whose workers may be
        on other machines implement it (`mfsgen.runner.executors.workers.check_workers`); the
        default has no worker to ask."""
        return {}

    @property
    def network_host(self) -> NetworkHost | None:
        """Where services may place the run's networks instead of this process (Ray actors);
        None: the backend has no such place."""
        return None

    def progress(self, on_progress: Progress) -> AbstractContextManager[Callable[[ShardTask], Progress | None]]:
        """Per task, the callback its call reports batches to (``on_progress`` in this process)."""
        return nullcontext(lambda task: None)

    def run(self, call: TaskCall[R], tasks: Iterable[ShardTask], on_progress: Progress) -> Iterator[R]:
        """Yield ``call(task, progress)`` for every task, in completion order (see the module)."""
        with self.progress(on_progress) as for_task:
            yield from _Scheduler(self, call, for_task).results(tasks)


class _Scheduler(Generic[R]):
    """Feeds tasks to an executor, ``jobs`` at a time, and retries those a dead worker took."""

    def __init__(self, executor: Executor[R], call: TaskCall[R], for_task: Callable[[ShardTask], Progress | None]) -> None:
        self.executor, self.call, self.for_task = executor, call, for_task
        self.events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self.in_flight: dict[int, tuple[int, ShardTask]] = {}  # shard -> (pool generation, task)
        self.generation = 0
        self.attempts: Counter[int] = Counter()

    def _feed(self, tasks: Iterable[ShardTask]) -> None:
        try:
            for task in tasks:
                self.events.put(("task", task))
            self.events.put(("end", None))
        except BaseException as error:  # noqa: BLE001 - the consumer re-raises it
            self.events.put(("error", error))

    def _submit(self, task: ShardTask) -> list[ShardTask]:
        """Submit ``task``; returns the tasks to run again, it among them, when the pool is found
        broken here (a worker died while idle: no future of a task will say so), else []."""
        generation = self.generation
        self.in_flight[task.shard] = (generation, task)
        try:
            future = self.executor.submit(self.call, task, self.for_task(task))
        except Exception as error:
            if not self.executor.worker_died(error):
                raise
            return self._restart(error)  # an attempt for it too: a pool that breaks at every start ends the run
        future.add_done_callback(lambda done: self.events.put(("done", (generation, task, done))))
        return []

    def results(self, tasks: Iterable[ShardTask]) -> Iterator[R]:
        threading.Thread(target=self._feed, args=(tasks,), name="mfsgen-tasks", daemon=True).start()
        waiting: deque[ShardTask] = deque()
        ended = False
        while not ended or waiting or self.in_flight:
            while waiting and len(self.in_flight) < self.executor.jobs:
                waiting.extendleft(reversed(self._submit(waiting.popleft())))
            kind, value = self.events.get()
            if kind == "task":
                waiting.append(value)
            elif kind == "end":
                ended = True
            elif kind == "error":
                raise value
            else:
                generation, task, future = value
                if generation != self.generation:
                    continue  # from a pool that broke: its task is already waiting again
                try:
                    result = future.result()
                except Exception as error:
                    if not self.executor.worker_died(error):
                        fatal = self.executor.gave_up(error, task)
                        if fatal is not None:
                            raise fatal from error
                        raise
                    waiting.extendleft(reversed(self._restart(error)))
                    continue
                self.in_flight.pop(task.shard)
                yield result

    def _restart(self, error: Exception) -> list[ShardTask]:
        """The pool broke: count an attempt for the tasks in flight, start a new pool, and return
        those tasks to run again; ExecutorError once one has had its attempts."""
        tasks = [task for _, task in sorted(self.in_flight.values(), key=lambda entry: entry[1].shard)]
        cause = str(error).splitlines()[0] if str(error) else type(error).__name__
        self.attempts.update(task.shard for task in tasks)
        attempts = self.executor.allowed_failures + 1
        exhausted = [task.shard for task in tasks if self.attempts[task.shard] >= attempts]
        if exhausted:
            raise ExecutorError(
                f"a worker process died while shards {', '.join(map(str, exhausted))} were in progress, "
                f"{attempts} times ({cause}); every finished shard is kept: rerun the same "
                "command to resume (with a smaller --n-jobs if memory ran out)"
            ) from error
        log.warning(
            "a worker process died (%s); running shards %s again (attempt %d of %d)",
            cause,
            ", ".join(str(task.shard) for task in tasks),
            max(self.attempts[task.shard] for task in tasks) + 1,
            attempts,
        )
        self.in_flight.clear()
        self.generation += 1
        self.executor.stop()
        self.executor.start()
        return tasks
