"""Progress displays of long loops: a tqdm bar on a terminal, else `PeriodicLog`'s periodic
lines (--no-progress, a log file, a batch job: a bar there is a stream of carriage returns)."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol, Self, TextIO

# Seconds between the lines of `PeriodicLog` (a module constant so that tests can shorten it).
LOG_INTERVAL = 30.0


class Bar(Protocol):
    """What the runner needs of a progress display (`tqdm` has it, and `PeriodicLog`)."""

    def update(self, n: int = 1) -> Any: ...

    def set_postfix(self, **values: Any) -> Any: ...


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
