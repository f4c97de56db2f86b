"""A pool of worker processes on this machine (joblib's loky), started for the run.

Each worker watches the run's process from its first moment (``parent_watch.start_worker`` is the pool's
initializer), so a SIGKILLed CLI leaves no worker behind, start-up included; no Ctrl-C reaches it
(``mfsgen.common.worker_pool``). Progress travels per batch through a Manager queue
(``mfsgen.runner.progress``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from joblib.externals.loky import ProcessPoolExecutor
from joblib.externals.loky.process_executor import BrokenProcessPool

from mfsgen.common.parent_watch import start_worker
from mfsgen.common.worker_pool import start_pool, stop_pool
from mfsgen.runner.executors.base import Executor, Progress, R, ShardTask
from mfsgen.runner.progress import worker_progress


class LokyExecutor(Executor[R]):
    name = "loky"
    _pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        # the workers never get a Ctrl-C: one met while Python starts is a traceback
        self._pool = start_pool(self.jobs, self.threads, start_worker, (self.setup.parent_pid, self.setup.pickled()))

    def stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            stop_pool(pool)

    def submit(self, call: Callable[..., R], *args: Any) -> Future[R]:
        assert self._pool is not None, "submit() outside the executor's block"
        return self._pool.submit(call, *args)

    def worker_died(self, error: BaseException) -> bool:
        return isinstance(error, BrokenProcessPool)

    @contextmanager
    def _progress(self, on_progress: Progress) -> Iterator[Callable[[ShardTask], Progress | None]]:
        with worker_progress(on_progress) as progress:
            yield lambda task: progress.for_shard(task.shard)

    def progress(self, on_progress: Progress) -> AbstractContextManager[Callable[[ShardTask], Progress | None]]:
        return self._progress(on_progress)
