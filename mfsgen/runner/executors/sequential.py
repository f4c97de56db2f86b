"""Shards one after another in this process: no workers, nothing to retry."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future
from typing import Any

from mfsgen.runner.executors.base import Executor, Progress, R, ShardTask, TaskCall


class SequentialExecutor(Executor[R]):
    name = "sequential"
    in_process = True

    def start(self) -> None:
        if self.setup.prepare is not None:
            self.setup.prepare(*self.setup.args)

    def stop(self) -> None:
        pass

    def submit(self, call: Callable[..., R], *args: Any) -> Future[R]:
        future: Future[R] = Future()
        try:
            future.set_result(call(*args))
        except Exception as error:  # delivered through the future, as a pool would
            future.set_exception(error)
        return future

    def run(self, call: TaskCall[R], tasks: Iterable[ShardTask], on_progress: Progress) -> Iterator[R]:
        for task in tasks:  # in order, each as soon as the iterable gives it
            yield call(task, on_progress)
