"""Python code run in a fresh process whose isal encoder cannot map its stream."""

from __future__ import annotations

import subprocess
import sys

from mfsgen.common import isal_deflate

# Takes one page at the encoder's fixed address first, as another library of the process might.
_TAKE_THE_ADDRESS = f"""
import ctypes
libc = ctypes.CDLL(None)
libc.mmap.restype = ctypes.c_void_p
libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
assert libc.mmap({isal_deflate.STREAM_ADDRESS}, 4096, 3, 0x22 | 0x100000, -1, 0) == {isal_deflate.STREAM_ADDRESS}
"""


def printed_with_the_stream_address_taken(code: str) -> str:
    """What ``code`` prints, run in a fresh Python whose ISA-L stream address is already mapped."""
    command = [sys.executable, "-c", _TAKE_THE_ADDRESS + code]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout
