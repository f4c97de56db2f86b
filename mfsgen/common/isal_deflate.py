"""ISA-L's zlib deflate (``png_encoder: isal``): python-isal's bytes, at twice libdeflate's speed.

Why by hand (ctypes on the ISA-L that python-isal bundles, instead of ``isal_zlib.compress``):
ISA-L's level-1 deflate comes out different for some addresses of its stream structure
(``struct isal_zstream``), which ``isal_zlib.compress`` keeps on the C stack, where address
randomisation puts it somewhere else in every process (intel/isa-l#140 asks for deterministic
compression). The cause is in the level-1 body (igzip/igzip_icf_body_h1_gr_bt.asm,
``.write_first_byte``, run once per stream): the hash of the stream's third byte is computed from
``rcx``, which at that point holds the stream's address (copied from the argument register at
entry), shifted right by 16, instead of from the input. That byte is looked up and entered in
hash slot ``crc32c(address >> 16) & hash_mask`` instead of its own, so the bytes are a function of
that slot, which the address sets in 64 KiB steps. They differ from the usual ones where the slot
is one the input's first bytes use, e.g. the third byte's own slot in a row that starts with a run
of one byte ("up"-filtered rows under a flat top-left pixel): the third byte then matches the
second at distance 1 instead of being a literal before a match at distance 2. Measured outside
mfsgen on 48 photos' up-filtered 640x480 rows over 3,000 blocks: 6 (photo, block) pairs gave other
bytes, each the same at two other blocks of that slot; 5 of the 6 photos start with such a run
and were odd where the slot is their third byte's own.
`tests/common/test_isal_deflate.py` checks the rule on a made-up row. The input's and the
output's address, what the stream held and the bytes around the input (256 values before and
after each of the 48 photos) do not matter.

So the stream is mapped at ``STREAM_ADDRESS`` in every process, which fixes the slot, and this is
the default encoder. Checked in 4,000 fresh processes, each compressing the rows of 48 photos
(3,000 of them 90 PXR24 chunks of 30 photos' disparities too) and comparing with one process's
bytes: none of the 462,000 compressions gave other bytes. Before the cause was known, 2 of 1,919
processes had done so, one photo each (python-isal, the stream on the stack: 3 of 1,600); that did
not come again. The bytes are those of ISA-L's x86-64 code (its aarch64 code is another): a
cluster's workers must be the run's machine type (mfsgen.common.software).

The field offsets below are ``struct isal_zstream``'s (include/igzip_lib.h) in the ISA-L that
python-isal 1.9 bundles; ``_check_layout`` verifies them against ``isal_deflate_init`` before the
first use.
"""

from __future__ import annotations

import ctypes
import os
import struct
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from isal import isal_zlib

# A 64 KiB-aligned address far from where Linux and macOS place heaps, stacks and libraries.
STREAM_ADDRESS = 0x2F00_0000_0000
_STREAM_BYTES = 1 << 18  # sizeof(struct isal_zstream) is about 84 KiB (its history buffer and hash head)
# isal_zlib.compress's level buffers (python-isal's MEM_LEVEL_DEFAULT: ISAL_DEF_LVLn_DEFAULT)
_LEVEL_BUFFER_BYTES = {0: 0, 1: 282_624, 2: 331_776, 3: 348_160}
LEVELS = range(4)
_MAPPING_BYTES = _STREAM_BYTES + max(_LEVEL_BUFFER_BYTES.values())
_FIRST_OUTPUT = 16 * 1024  # isal_zlib.compress's first output buffer, doubled while full: the same blocks
# struct isal_zstream (64-bit): next_in, avail_in, total_in at 0; next_out, avail_out, total_out at
# 16; the Huffman tables' pointer at 32; level, level_buf_size, level_buf, end_of_stream, flush,
# gzip_flag, hist_bits at 40; the internal state from 64. Constants of igzip_lib.h.
_FIRST_FIELDS = struct.Struct("<QII")
_NEXT_OUT, _AVAIL_OUT, _TOTAL_OUT = 16, 24, 28
_OUTPUT_FIELDS = struct.Struct("<QI")
_UINT32 = struct.Struct("<I")
_LEVEL = 40
_LEVEL_FIELDS = struct.Struct("<IIQHHHH")
_FULL_FLUSH, _IGZIP_ZLIB = 2, 3  # zlib's wrapper; hist_bits 15: zlib's 32 KiB window
_COMP_OK = 0
_PROT_READ_WRITE = 0x1 | 0x2
_MAP_PRIVATE_ANONYMOUS = 0x02 | (0x20 if sys.platform.startswith("linux") else 0x1000)
_MAP_FIXED_NOREPLACE = 0x100000 if sys.platform.startswith("linux") else 0  # elsewhere the address is a hint


@dataclass(frozen=True)
class _Stream:
    """The mapped stream and level buffer, and the library's deflate."""

    address: int
    fields: ctypes.Array[ctypes.c_char]  # the stream's first 64 bytes
    deflate_init: Callable[[int], None]
    deflate: Callable[[int], int]


_lock = threading.Lock()  # one stream per process
_stream: _Stream | None = None
_output = np.empty(0, np.uint8)  # reused: a fresh buffer per call costs its page faults (~0.3 ms at 640x480)


def _new_lock_in_child() -> None:
    global _lock
    _lock = threading.Lock()  # a thread of the parent may have held it at the fork


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_new_lock_in_child)


def _map_stream(address: int = STREAM_ADDRESS) -> int:
    """``address``, with ``_MAPPING_BYTES`` of fresh memory mapped there; RuntimeError when
    this process has it in use (or is not POSIX)."""
    if os.name != "posix":
        raise RuntimeError("the isal encoder maps its stream with mmap (POSIX only); set encode.png_encoder: libdeflate")
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    flags = _MAP_PRIVATE_ANONYMOUS | _MAP_FIXED_NOREPLACE
    mapped = libc.mmap(address, _MAPPING_BYTES, _PROT_READ_WRITE, flags, -1, 0)
    if mapped != address:
        if mapped not in (None, ctypes.c_void_p(-1).value):
            libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
            libc.munmap(mapped, _MAPPING_BYTES)
        raise RuntimeError(
            f"the isal encoder needs {_MAPPING_BYTES} bytes of memory at {address:#x}, which this process "
            f"has in use ({os.strerror(ctypes.get_errno())}); set encode.png_encoder: libdeflate"
        )
    return address


def _check_layout(deflate_init: Callable[[int], None], address: int) -> None:
    """isal_deflate_init zeroes exactly the fields whose offsets this module writes (and sets the
    Huffman table pointer between them); any other layout is refused before a byte is written."""
    ctypes.memset(address, 0xAB, 64)
    deflate_init(address)
    fields = ctypes.string_at(address, 64)
    zeroed = (12, _TOTAL_OUT, *range(_LEVEL, 64, 4))  # total_in, total_out, and level to hist_bits
    if any(fields[offset : offset + 4] != bytes(4) for offset in zeroed) or fields[32:40] in (bytes(8), b"\xab" * 8):
        raise RuntimeError("the isal package's ISA-L has another isal_zstream layout; set encode.png_encoder: libdeflate")


def _open_stream() -> _Stream:
    global _stream
    if _stream is None:
        library = ctypes.CDLL(isal_zlib.__file__)
        for function in (library.isal_deflate_init, library.isal_deflate):
            function.argtypes = [ctypes.c_void_p]  # not a C int: the address is 64-bit
        library.isal_deflate_init.restype = None
        address = _map_stream()
        _check_layout(library.isal_deflate_init, address)
        fields = (ctypes.c_char * 64).from_address(address)
        _stream = _Stream(address, fields, library.isal_deflate_init, library.isal_deflate)
    return _stream


def zlib_compress(data: np.ndarray | bytes, level: int = 1) -> bytes:
    """A zlib stream of ``data`` (a C-contiguous buffer), ISA-L's deflate at ``level`` 0-3: the
    bytes ``isal_zlib.compress(data, level)`` gives in most processes (see the module's docstring)."""
    if level not in LEVELS:
        raise ValueError(f"ISA-L's deflate levels are {LEVELS.start}-{LEVELS.stop - 1}, got {level}")
    source = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    with _lock:
        return _deflate(_open_stream(), source, level)


def _address(array: np.ndarray) -> int:
    return int(array.__array_interface__["data"][0])  # a tenth of ndarray.ctypes.data's cost


def _deflate(stream: _Stream, source: np.ndarray, level: int) -> bytes:
    global _output
    stream.deflate_init(stream.address)  # its other fields' contents do not change the bytes (measured)
    fields = stream.fields
    level_buffer = stream.address + _STREAM_BYTES if level else 0
    _FIRST_FIELDS.pack_into(fields, 0, _address(source), source.nbytes, 0)
    _LEVEL_FIELDS.pack_into(fields, _LEVEL, level, _LEVEL_BUFFER_BYTES[level], level_buffer, 1, _FULL_FLUSH, _IGZIP_ZLIB, 15)
    offered, written = _FIRST_OUTPUT, 0
    while True:
        if offered > _output.size:  # grown as isal_zlib.compress grows its buffer; level 0 can outgrow the input
            _output = np.concatenate((_output[:written], np.empty(offered - written, np.uint8)))
        _OUTPUT_FIELDS.pack_into(fields, _NEXT_OUT, _address(_output) + written, offered - written)
        error = stream.deflate(stream.address)
        if error != _COMP_OK:
            raise RuntimeError(f"ISA-L's isal_deflate failed with error {error}")
        (written,) = _UINT32.unpack_from(fields, _TOTAL_OUT)
        (available,) = _UINT32.unpack_from(fields, _AVAIL_OUT)
        if available:
            return _output[:written].tobytes()
        offered *= 2
