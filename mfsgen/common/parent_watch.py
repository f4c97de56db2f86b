"""Processes a run starts end with it: the one parent watch of every helper process.

A worker of a killed CLI (SIGKILL leaves it no time to stop its pool) would otherwise finish its
shards outside the output lock, racing a rerun. The watch is a daemon thread that polls the
process's parent id: a dead parent's children are re-parented, so a changed id means the run is
gone. This module imports nothing of mfsgen's, so a new worker starts watching before it imports
the pipeline (seconds of numba, OpenCV and ONNX Runtime).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time
from collections.abc import Iterator

POLL_SECONDS = 0.2
_watching: list[int] = []


def exit_with_parent(parent_pid: int) -> None:
    """Exit this process (status 1) once ``parent_pid`` is no longer its parent; at once if it
    already is not (the run died while this process was starting). Idempotent."""
    if os.getppid() != parent_pid:
        os._exit(1)  # temporaries it may leave are removed by the next run
    if _watching:
        return
    _watching.append(parent_pid)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(POLL_SECONDS)
        os._exit(1)

    threading.Thread(target=watch, name="mfsgen-exit-with-parent", daemon=True).start()


@contextlib.contextmanager
def ctrl_c_deferred() -> Iterator[None]:
    """A Ctrl-C inside the block comes once it ends (SIGINT raised again, to the handler there was),
    and never reaches the threads started inside, nor the processes they spawn: SIGINT is blocked
    in this thread's signal mask, which they inherit, for good (the handler is replaced from the
    main thread only, as Python allows). For starting and stopping a run's workers: they are in
    the run's process group, which a terminal's Ctrl-C reaches, and only the run answers it.
    Multiprocessing's resource tracker is started first: the thread that starts it (a pool's
    first lock does) is left with SIGINT unblocked, whatever it was (CPython's
    resource_tracker.ensure_running)."""
    from multiprocessing import resource_tracker

    resource_tracker.ensure_running()
    pressed: list[int] = []
    previous = signal.getsignal(signal.SIGINT)
    defer = threading.current_thread() is threading.main_thread() and previous is not None
    if defer:
        signal.signal(signal.SIGINT, lambda number, _: pressed.append(number))
    held = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        if defer:
            signal.signal(signal.SIGINT, previous)
        signal.pthread_sigmask(signal.SIG_SETMASK, held)  # one still pending comes to `previous` now
        if pressed:
            signal.raise_signal(signal.SIGINT)


def start_worker(parent_pid: int, prepare: bytes | None) -> None:
    """A pool worker's initializer: watch the run's process, then run ``prepare`` (a pickled
    ``(function, args)``, unpickled only now, since unpickling imports the pipeline). The pool is
    started in `ctrl_c_deferred`, so a Ctrl-C never reaches the worker."""
    exit_with_parent(parent_pid)
    if prepare is not None:
        import pickle

        function, args = pickle.loads(prepare)
        function(*args)
