"""Run progress: per-batch counts from worker processes, and periodic log lines for --no-progress
or when stderr is not a terminal (a log file, a batch job: a bar there is a stream of carriage
returns).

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
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol, Self, TextIO

from mfsgen.common.parent_watch import exit_with_parent

# Seconds between the lines of `PeriodicLog` (a module constant so that tests can shorten it).
LOG_INTERVAL = 30.0


class Bar(Protocol):
    """What the runner needs of a progress display (`tqdm` has it, and `PeriodicLog`)."""

    def update(self, n: int = 1) -> Any: ...

    def set_postfix(self, **values: Any) -> Any: ...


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


def _duration(seconds: float) -> str:
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    minutes, seconds = divmod(rest, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{seconds:02d}s"


class PeriodicLog:
    """A stand-in for the bar when there is none (``--no-progress``, logs): every `interval`
    seconds, when images were done since the last line, one line to `stream`:
    ``mfsgen: 1200/5000 images (24 %), 3 failed, 21.4 images/s, ETA 2m58s``.

    total: images of the run; initial: those already done (complete shards of an earlier run),
    left out of the rate. interval: default `LOG_INTERVAL`. clock: seconds, monotonic. unit: what
    is counted (``images``, ``samples``).
    """

    def __init__(
        self,
        total: int,
        initial: int = 0,
        *,
        interval: float | None = None,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
        unit: str = "images",
    ) -> None:
        self.unit = unit
        self.total = total
        self.initial = self.n = initial
        self.interval = LOG_INTERVAL if interval is None else interval
        self.stream = stream
        self.clock = clock
        self.started = self.last = clock()
        self.written = initial
        self.failed: int | None = None
        self._lock = threading.Lock()  # updates come from the forwarding thread too

    def update(self, n: int = 1) -> None:
        with self._lock:
            self.n += n
            now = self.clock()
            if now - self.last >= self.interval and self.n > self.written:
                self.last, self.written = now, self.n
                print(self.line(now), file=self.stream or sys.stderr, flush=True)

    def set_postfix(self, failed: int | None = None, **_: Any) -> None:
        self.failed = failed

    def line(self, now: float) -> str:
        """The progress line at time `now` (of `clock`)."""
        done = self.n - self.initial
        elapsed = max(now - self.started, 1e-9)
        rate = done / elapsed
        parts = [f"mfsgen: {self.n}/{self.total} {self.unit} ({100 * self.n / max(self.total, 1):.0f} %)"]
        if self.failed:
            parts.append(f"{self.failed} failed")
        parts.append(f"{rate:.1f} {self.unit}/s")
        if rate > 0:
            parts.append(f"ETA {_duration((self.total - self.n) / rate)}")
        return ", ".join(parts)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_: object) -> None:
        return None


def progress_bar(total: int, initial: int = 0, *, enabled: bool = True, unit: str = "images") -> Any:
    """The display of a long loop: a tqdm bar on stderr when ``enabled`` and stderr is a terminal
    (or a Jupyter kernel's, which draws bars too), else a `PeriodicLog` (a line every
    `LOG_INTERVAL` seconds). Both are context managers with ``update(n)`` and
    ``set_postfix(failed=...)``."""
    if enabled and (sys.stderr.isatty() or "ipykernel" in sys.modules):
        from tqdm import tqdm  # only where a bar is drawn

        return tqdm(total=total, initial=initial, unit=unit, file=sys.stderr)
    return PeriodicLog(total, initial=initial, unit=unit)
