"""Signal masks read from Linux's /proc: whether a process's threads would get a Ctrl-C."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

# a test reading them is skipped elsewhere
needs_proc = pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads signal masks from Linux's /proc")


def threads_blocking_ctrl_c() -> tuple[int, int]:
    """(threads of this process, those whose signal mask blocks SIGINT), from /proc."""
    tasks = Path(f"/proc/{os.getpid()}/task")
    masks = [
        int(next(line for line in (task / "status").read_text().splitlines() if line.startswith("SigBlk")).split()[1], 16)
        for task in tasks.iterdir()
    ]
    return len(masks), sum(bool(mask & (1 << (signal.SIGINT - 1))) for mask in masks)
