"""OpenCV's log, silenced while mfsgen decodes a file of the user's.

For a file it cannot read, OpenCV prints ``[ERROR]`` and ``[ WARN]`` lines on stderr (its log,
not an exception) and returns nothing; mfsgen then says what is wrong in its own words (a failure
row, an error naming the file), so those lines only repeat it, unasked, between other output.
"""

from __future__ import annotations

import threading

import cv2


class _QuietOpenCV:
    """A context manager: OpenCV's log level is silent inside the block. Counted, because decodes
    run on several threads at once: the first in silences the log, the last out restores the
    level it found."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inside = 0
        self._level = 0

    def __enter__(self) -> None:
        with self._lock:
            if self._inside == 0:
                self._level = cv2.utils.logging.getLogLevel()
                cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
            self._inside += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._inside -= 1
            if self._inside == 0:
                cv2.utils.logging.setLogLevel(self._level)


quiet_opencv = _QuietOpenCV()
