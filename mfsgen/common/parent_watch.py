"""Processes a run starts end with it: the one parent watch of every helper process.

A worker of a killed CLI (SIGKILL leaves it no time to stop its pool) would otherwise finish its
shards outside the output lock, racing a rerun. The watch is a daemon thread that polls the
process's parent id: a dead parent's children are re-parented, so a changed id means the run is
gone. This module imports nothing of mfsgen's, so a new worker starts watching before it imports
the pipeline (seconds of numba, OpenCV and ONNX Runtime).
"""

from __future__ import annotations

import os
import signal
import threading
import time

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


def ignore_ctrl_c() -> None:
    """Ignore SIGINT in this worker process. A Ctrl-C at the terminal goes to the run's whole
    process group, and only the run's process answers it (it stops the pool and says how to
    resume; the writes are atomic): a worker would only print its KeyboardInterrupt's traceback."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def start_worker(parent_pid: int, prepare: bytes | None) -> None:
    """A pool worker's initializer: ignore a Ctrl-C (`ignore_ctrl_c`) and watch the run's
    process, then run ``prepare`` (a pickled ``(function, args)``, unpickled only now, since
    unpickling imports the pipeline)."""
    ignore_ctrl_c()
    exit_with_parent(parent_pid)
    if prepare is not None:
        import pickle

        function, args = pickle.loads(prepare)
        function(*args)
