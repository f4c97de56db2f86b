"""A single-channel float32 OpenEXR file with PXR24 compression, deflated by ISA-L.

Why by hand: OpenEXR's Python binding offers no choice of deflate level or implementation, and its
PXR24 spends 3-6 ms of a 640x480 sample in zlib (about a quarter of the CPU budget per sample once
depth runs on a GPU). The format is small (OpenEXR's "OpenEXR File Layout": a header of typed
attributes, a table of chunk offsets, chunks of 16 scanlines) and the PXR24 transform is exact
integer arithmetic, so the bytes below are a standard scanline EXR that OpenEXR, OpenCV and every
other reader opens; tests/common/test_pxr24.py decodes them with OpenEXR and compares every value
with OpenEXR's own PXR24 writer. Deflate is ISA-L's level 1: 2.5x faster than OpenEXR's, files
~8 % larger.
"""

from __future__ import annotations

import struct

import numpy as np
from isal import isal_zlib
from numba import njit

_MAGIC = 20000630
_VERSION = 2  # single-part scanline file, short attribute names
_PXR24 = 5  # OpenEXR's Compression enum
_FLOAT = 2  # OpenEXR's PixelType enum
_LINES_PER_CHUNK = 16  # fixed for PXR24
_DEFLATE_LEVEL = 1


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return b"".join((name.encode() + b"\0", kind.encode() + b"\0", struct.pack("<i", len(value)), value))


def _header(channel: str, width: int, height: int, attributes: dict[str, float | str]) -> bytes:
    window = struct.pack("<4i", 0, 0, width - 1, height - 1)
    channels = channel.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) + b"\0"
    fields = [
        _attribute("channels", "chlist", channels),
        _attribute("compression", "compression", bytes([_PXR24])),
        _attribute("dataWindow", "box2i", window),
        _attribute("displayWindow", "box2i", window),
        _attribute("lineOrder", "lineOrder", b"\0"),  # increasing y
        _attribute("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attribute("screenWindowCenter", "v2f", struct.pack("<2f", 0.0, 0.0)),
        _attribute("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ]
    for name, value in attributes.items():
        if isinstance(value, str):
            fields.append(_attribute(name, "string", value.encode()))
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            fields.append(_attribute(name, "float", struct.pack("<f", value)))  # as OpenEXR's binding does
        else:
            raise ValueError(f"EXR attribute {name!r} must be a number or text, got {type(value).__name__}")
    return struct.pack("<ii", _MAGIC, _VERSION) + b"".join(fields) + b"\0"


@njit(cache=True, nogil=True)
def _float24(bits: int) -> int:
    """OpenEXR's ``floatToFloat24`` of one float32's bits: sign, 8 exponent bits and the mantissa
    rounded to 15 bits (half up in magnitude, truncated where rounding would overflow to infinity);
    NaN keeps its top mantissa bits and stays NaN, infinities stay infinite."""
    sign = bits & 0x80000000
    exponent = bits & 0x7F800000
    mantissa = bits & 0x007FFFFF
    if exponent == 0x7F800000:
        top = mantissa >> 8
        code = (exponent >> 8) | top | (1 if top == 0 and mantissa != 0 else 0)
    else:
        code = ((exponent | mantissa) + (mantissa & 0x80)) >> 8
        if code >= 0x7F8000:
            code = (exponent | mantissa) >> 8
    return (sign >> 8) | code


@njit(cache=True, nogil=True)
def _planes(bits: np.ndarray, planes: np.ndarray) -> None:
    """PXR24's transform: per row, differences of consecutive 24-bit codes (mod 2^24, the first
    against 0) split into high, middle and low byte planes. bits: (H, W) uint32, float32 bits.
    planes: (H, 3, W) uint8, written."""
    height, width = bits.shape
    for y in range(height):
        previous = 0
        for x in range(width):
            code = _float24(np.int64(bits[y, x]))
            delta = (code - previous) & 0xFFFFFF
            previous = code
            planes[y, 0, x] = delta >> 16
            planes[y, 1, x] = (delta >> 8) & 0xFF
            planes[y, 2, x] = delta & 0xFF


def encode_pxr24(values: np.ndarray, channel: str = "Y", attributes: dict[str, float | str] | None = None) -> bytes:
    """EXR bytes of one float32 channel, PXR24-compressed.

    values: (H, W) float, any units, stored as float32 and read back rounded to 24-bit floats
    (exact for values with at most 16 significant bits). attributes: extra header attributes
    (name -> text or number; a number is stored as a 32-bit float).
    """
    if values.ndim != 2 or 0 in values.shape:
        raise ValueError(f"EXR maps must be non-empty 2-D (H, W), got shape {values.shape}")
    height, width = values.shape
    raw = np.ascontiguousarray(values, dtype="<f4")
    planes = np.empty((height, 3, width), np.uint8)
    _planes(raw.view(np.uint32), planes)
    header = _header(channel, width, height, attributes or {})
    starts = range(0, height, _LINES_PER_CHUNK)
    offset = len(header) + 8 * len(starts)
    offsets, chunks = [], []
    for y in starts:
        block = planes[y : y + _LINES_PER_CHUNK]
        data = isal_zlib.compress(block, _DEFLATE_LEVEL)
        uncompressed = raw[y : y + _LINES_PER_CHUNK]
        if len(data) >= uncompressed.nbytes:
            data = uncompressed.tobytes()  # readers take a chunk of the raw size as stored as is
        chunk = struct.pack("<ii", y, len(data)) + data
        offsets.append(offset)
        chunks.append(chunk)
        offset += len(chunk)
    return header + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks)
