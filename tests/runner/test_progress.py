"""Progress reporting: per-batch counts from worker processes, periodic lines without a bar."""

from __future__ import annotations

import io
import time

import joblib

from mfsgen.common.progress import PeriodicLog
from mfsgen.runner.progress import worker_progress


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_periodic_log_writes_a_line_per_interval_with_rate_and_eta() -> None:
    clock, stream = Clock(), io.StringIO()
    log = PeriodicLog(1000, initial=200, interval=30.0, stream=stream, clock=clock)
    clock.now += 10
    log.update(100)
    assert stream.getvalue() == ""  # not yet 30 s
    clock.now += 30
    log.set_postfix(failed=3)
    log.update(100)  # 200 images in 40 s: 5/s, 600 left: 2 minutes
    assert stream.getvalue() == "mfsgen: 400/1000 images (40 %), 3 failed, 5.0 images/s, ETA 2m00s\n"
    log.update(10)
    assert stream.getvalue().count("\n") == 1  # the next line waits another 30 s
    clock.now += 3600
    log.update(0)
    assert stream.getvalue().count("\n") == 2 and "410/1000" in stream.getvalue().splitlines()[-1]
    clock.now += 60
    log.update(0)  # nothing new since the last line: no repeat
    assert stream.getvalue().count("\n") == 2


def count_slowly(items: int, on_progress) -> int:
    for _ in range(items):
        time.sleep(0.02)
        on_progress(1)
    return items


class Recorder:
    def __init__(self) -> None:
        self.updates: list[int] = []

    def update(self, n: int = 1) -> None:
        self.updates.append(n)

    def set_postfix(self, **_) -> None:
        pass


def test_worker_processes_report_every_batch() -> None:
    bar = Recorder()
    with worker_progress(bar.update) as progress:
        calls = (joblib.delayed(count_slowly)(5, progress.for_shard(shard)) for shard in range(3))
        results = list(joblib.Parallel(n_jobs=2, backend="loky")(calls))
    assert results == [5, 5, 5]
    assert bar.updates == [1] * 15  # one update per batch, all delivered before the block ends


def test_a_retried_shard_takes_back_its_earlier_counts() -> None:
    bar = Recorder()
    with worker_progress(bar.update) as progress:
        first = progress.for_shard(7)
        first(2)
        first(2)
        time.sleep(0.2)  # delivered by the forwarding thread
        second = progress.for_shard(7)  # the worker died: shard 7 runs again
        first(2)  # a late count of the dead attempt
        second(3)
        other = progress.for_shard(8)
        other(1)
    assert bar.updates == [2, 2, -4, 3, 1] and sum(bar.updates) == 4
