"""Where shard tasks run: one small interface (:class:`Executor`), one class per backend.

``executor.backend`` names the class; ``n_jobs: 1`` without Dask runs in this process. Adding a
backend is one module here and one line in :data:`EXECUTORS` (docs/ARCHITECTURE.md).
"""

from __future__ import annotations

import os
from typing import Any, get_args

from mfsgen.runner.executors.base import (
    MAX_SHARD_ATTEMPTS,
    Backend,
    Executor,
    ExecutorError,
    ExecutorSettings,
    ShardTask,
    WorkerSetup,
)
from mfsgen.runner.executors.dask import DaskExecutor
from mfsgen.runner.executors.loky import LokyExecutor
from mfsgen.runner.executors.ray import RayExecutor
from mfsgen.runner.executors.sequential import SequentialExecutor

EXECUTORS: dict[str, type[Executor[Any]]] = {
    executor.name: executor for executor in (SequentialExecutor, LokyExecutor, DaskExecutor, RayExecutor)
}
assert set(EXECUTORS) == set(get_args(Backend)), "executor.backend's choices are the executors"

__all__ = [
    "EXECUTORS",
    "MAX_SHARD_ATTEMPTS",
    "Executor",
    "ExecutorError",
    "ExecutorSettings",
    "ShardTask",
    "WorkerSetup",
    "effective_jobs",
    "make_executor",
]


def effective_jobs(settings: ExecutorSettings) -> int:
    """Workers: ``n_jobs``, or every core for -1."""
    return (os.cpu_count() or 1) if settings.n_jobs < 0 else settings.n_jobs


def make_executor(settings: ExecutorSettings, threads: int, setup: WorkerSetup) -> Executor[Any]:
    """The executor of ``settings``; one local worker runs in this process."""
    jobs = effective_jobs(settings)
    backend = "sequential" if jobs == 1 and settings.backend not in ("dask", "ray") else settings.backend
    return EXECUTORS[backend](jobs, threads, setup, settings.address, settings.allowed_failures)
