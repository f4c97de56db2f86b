"""``mfsgen`` and ``python -m mfsgen``: the command line (mfsgen/cli.py), started so that a Ctrl-C
while its modules import (about a second) ends as an interrupted command does, not in a traceback."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from mfsgen.cli import main as command_line
    except KeyboardInterrupt:
        sys.stderr.write("mfsgen: error: interrupted while starting; nothing was written\n")
        raise SystemExit(130) from None
    command_line()


if __name__ == "__main__":
    main()
