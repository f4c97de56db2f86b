"""A pool of worker processes on this machine (joblib's loky) that a Ctrl-C never reaches.

A terminal's Ctrl-C goes to the whole process group, and only the command's process answers it
(one line, exit 130): a worker it met while Python started there, before any initializer could
ignore it, printed its traceback. So the workers, and the pool's threads that start more of them,
are started inside `parent_watch.ctrl_c_deferred` (SIGINT blocked from their first instruction),
and so is the pool's stop. ``mfsgen run``'s loky executor and ``mfsgen export --jobs`` use it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from joblib.externals.loky import ProcessPoolExecutor

from mfsgen.common.parent_watch import ctrl_c_deferred

# Thread-pool variables a worker process gets, as joblib's loky backend sets them.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")


def start_pool(jobs: int, threads: int, initializer: Callable[..., None], initargs: tuple[Any, ...]) -> ProcessPoolExecutor:
    """`jobs` worker processes, started now, each with `threads` threads for its numerical
    libraries (unless the environment sets them) and ``initializer(*initargs)`` run first. A Ctrl-C
    meanwhile comes once they have started, and stops them (`stop_pool`) before it is raised."""
    env = {name: os.environ.get(name, str(threads)) for name in THREAD_VARIABLES}
    pool: ProcessPoolExecutor | None = None
    try:
        with ctrl_c_deferred():
            pool = ProcessPoolExecutor(max_workers=jobs, env=env, initializer=initializer, initargs=initargs)
            # loky starts its workers, and the thread that restarts them, at the first task
            pool.submit(os.getpid)
    except BaseException:
        if pool is not None:  # a Ctrl-C that came once it started: no worker outlives it
            stop_pool(pool)
        raise
    return pool


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop `pool`'s workers (those running a task are killed: its future is cancelled); a Ctrl-C
    meanwhile comes once they have stopped."""
    with ctrl_c_deferred():
        pool.shutdown(wait=True, kill_workers=True)
