"""Run progress: per-batch counts from worker processes (the displays are
`mfsgen.common.progress`'s).

Workers run shards in other processes; `worker_progress` gives them a picklable callback that puts
each batch's count on a `multiprocessing.Manager` queue, and a thread of the parent forwards the
counts to the bar, so the bar moves per batch instead of once per shard. (A Manager queue lives
in a local server process, so this is for local pools such as loky, not for a Dask cluster.)
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.managers
import os
import threading
from collections.abc import Callable, Iterator
from typing import Any

from mfsgen.common.parent_watch import ctrl_c_deferred, exit_with_parent


class QueueProgress:
    """A picklable ``on_progress(n)`` for one shard's worker: puts (shard, attempt, n) on a queue."""

    def __init__(self, queue: Any, shard: int, attempt: int) -> None:
        self.queue = queue
        self.shard = shard
        self.attempt = attempt

    def __call__(self, n: int) -> None:
        self.queue.put((self.shard, self.attempt, n))


class WorkerProgress:
    """Counts from worker processes, forwarded to a bar by `worker_progress`'s thread.

    A shard that is run again (its worker died) takes back what its earlier attempt reported,
    and counts still arriving from that attempt are dropped, so the bar never counts an image
    twice.
    """

    def __init__(self, on_progress: Callable[[int], Any], queue: Any) -> None:
        self.on_progress = on_progress
        self.queue = queue
        self._lock = threading.Lock()
        self._attempts: dict[int, int] = {}
        self._counts: dict[int, int] = {}

    def for_shard(self, shard: int) -> QueueProgress:
        """The callback for a new attempt at `shard`; undoes the counts of its earlier attempt."""
        with self._lock:
            attempt = self._attempts[shard] = self._attempts.get(shard, -1) + 1
            earlier = self._counts.pop(shard, 0)
            if earlier:
                self.on_progress(-earlier)
        return QueueProgress(self.queue, shard, attempt)

    def count(self, shard: int, attempt: int, n: int) -> None:
        with self._lock:
            if self._attempts.get(shard) != attempt:
                return  # from an attempt that has been replaced
            self._counts[shard] = self._counts.get(shard, 0) + n
            self.on_progress(n)


@contextlib.contextmanager
def worker_progress(on_progress: Callable[[int], Any]) -> Iterator[WorkerProgress]:
    """Progress for workers (``progress.for_shard(shard)`` is each shard's picklable callback);
    until the block ends, a thread forwards their counts to ``on_progress(n)``."""
    manager = multiprocessing.managers.SyncManager()
    with ctrl_c_deferred():  # a Ctrl-C while its server starts would be the server's traceback
        manager.start(initializer=exit_with_parent, initargs=(os.getpid(),))  # the server ends with the run
    with manager:
        queue = manager.Queue()
        progress = WorkerProgress(on_progress, queue)

        def forward() -> None:
            while (message := queue.get()) is not None:
                progress.count(*message)

        thread = threading.Thread(target=forward, name="mfsgen-progress", daemon=True)
        thread.start()
        try:
            yield progress
        finally:
            queue.put(None)  # after every worker's counts: the pool has returned by now
            thread.join()
