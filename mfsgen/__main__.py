"""``mfsgen`` and ``python -m mfsgen``: the command line (mfsgen/cli.py), started so that a Ctrl-C
while its modules import (about a second) ends as an interrupted command does, not in a traceback,
and a SIGTERM (a scheduler's preemption) stops a command as a Ctrl-C does (exit 143)."""

from __future__ import annotations

import sys
from typing import NoReturn


def _interrupted() -> NoReturn:
    sys.stderr.write("mfsgen: error: interrupted while starting; nothing was written\n")
    raise SystemExit(130) from None


def main() -> None:
    try:
        from mfsgen.common.failures import caused_by_ctrl_c, stop_on_sigterm  # the standard library's re, dataclasses, signal
    except KeyboardInterrupt:
        _interrupted()
    stop_on_sigterm()
    try:
        from mfsgen.cli import main as command_line
    except BaseException as error:
        if caused_by_ctrl_c(error):
            _interrupted()
        raise
    command_line()


if __name__ == "__main__":
    main()
