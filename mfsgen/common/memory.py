"""Keep freed memory in the process for the next sample.

glibc's malloc gives large freed blocks back to the system, so a worker that allocates and frees
the same megabyte-sized arrays for every sample faults in fresh zeroed pages each time: about 400
page faults, 0.5 ms, per 640x480 sample (3 % of its CPU cost outside depth). Raising two of its
thresholds keeps those blocks for reuse; the process's peak memory stays the same.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

# mallopt's parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks below this size come from the heap, not a mapping of their own (glibc: 128 KiB, raised
# as blocks are freed); a 1280x1280 float32 map is 6.25 MiB ...
MMAP_THRESHOLD = 32 << 20
# ... and up to this much free memory at the top of the heap stays in the process.
TRIM_THRESHOLD = 64 << 20


@functools.cache
def keep_freed_memory() -> bool:
    """Set the thresholds, once per process. Returns True where it took effect (glibc), False
    where the C library has no ``mallopt`` (macOS, Windows) or refused it."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    return bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
