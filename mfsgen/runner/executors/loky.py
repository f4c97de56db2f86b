"""A pool of worker processes on this machine (joblib's loky), started for the run.

Each worker watches the run's process from its first moment (``parent_watch.start_worker`` is the pool's
initializer), so a SIGKILLed CLI leaves no worker behind, start-up included. Progress travels per
batch through a Manager queue (``mfsgen.runner.progress``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from contextlib import AbstractContextManager, contextmanager
from typing import Any

from joblib.externals.loky import ProcessPoolExecutor
from joblib.externals.loky.process_executor import BrokenProcessPool

from mfsgen.common.parent_watch import ctrl_c_deferred, start_worker
from mfsgen.runner.executors.base import Executor, Progress, R, ShardTask
from mfsgen.runner.progress import worker_progress

# Thread-pool variables a worker process gets, as joblib's loky backend sets them.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


class LokyExecutor(Executor[R]):
    name = "loky"
    _pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        env = {name: os.environ.get(name, str(self.threads)) for name in THREAD_VARIABLES}
        with ctrl_c_deferred():  # the workers never get a Ctrl-C: one met while Python starts is a traceback
            self._pool = ProcessPoolExecutor(
                max_workers=self.jobs,
                env=env,
                initializer=start_worker,
                initargs=(self.setup.parent_pid, self.setup.pickled()),
            )
            # loky starts its workers, and the thread that restarts them, at the first task
            self._pool.submit(os.getpid)

    def stop(self) -> None:
        with ctrl_c_deferred():
            if self._pool is not None:
                self._pool.shutdown(wait=True, kill_workers=True)
                self._pool = None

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
