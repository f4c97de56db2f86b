"""A single-channel float32 OpenEXR file with PXR24 compression, deflated by libdeflate or ISA-L.

Why by hand: OpenEXR's Python binding offers no choice of deflate level or implementation, and its
PXR24 spends 3-6 ms of a 640x480 sample in zlib (about a quarter of the CPU budget per sample once
depth runs on a GPU). The format is small (OpenEXR's "OpenEXR File Layout": a header of typed
attributes, a table of chunk offsets, chunks of 16 scanlines) and the PXR24 transform is exact
integer arithmetic, so the bytes below are a standard scanline EXR that OpenEXR, OpenCV and every
other reader opens; tests/common/test_pxr24.py decodes them with OpenEXR and compares every value
with OpenEXR's own PXR24 writer. Deflate is libdeflate's level 1, whose output is a function of
its input, or ISA-L's (``mfsgen.common.isal_deflate``) with ``png_encoder: isal``.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import deflate as libdeflate
import numpy as np
from numba import njit

Deflate = Callable[[np.ndarray, int], bytes]  # a zlib stream of an array's bytes at a level

_MAGIC = 20000630
_VERSION = 2  # single-part scanline file, short attribute names
_PXR24 = 5  # OpenEXR's Compression enum
_FLOAT = 2  # OpenEXR's PixelType enum
_LINES_PER_CHUNK = 16  # fixed for PXR24
_DEFLATE_LEVEL = 1


def libdeflate_compress(data: np.ndarray, level: int) -> bytes:
    """libdeflate's zlib stream of an array's bytes (a ``Deflate``)."""
    return bytes(libdeflate.zlib_compress(data, level))


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    return b"".join((name.encode() + b"\0", kind.encode() + b"\0", struct.pack("<i", len(value)), value))


def _header(channel: str, width: int, height: int, attributes: Mapping[str, float | str]) -> bytes:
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
def _float24(bits: int | np.int64) -> int | np.int64:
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
def _planes(
    values: np.ndarray, scale: float | np.float32, step: float | np.float32, stored: np.ndarray, planes: np.ndarray
) -> np.int64:
    """PXR24's transform of ``values`` (H, W) float32, rounded first to multiples of ``step`` when
    ``scale`` (1 / step) is not 0: per row, differences of consecutive 24-bit codes (mod 2^24, the
    first against 0) split into high, middle and low byte planes. Writes ``stored`` (H, W) float32,
    the values the file holds, and ``planes`` (H, 3, W) uint8; returns the largest magnitude of a
    finite stored value, as float32 bits."""
    height, width = values.shape
    bits = stored.view(np.uint32)
    largest = np.int64(0)
    for y in range(height):
        row, out = values[y], stored[y]
        if scale != 0:
            for x in range(width):  # a loop of its own, so that it vectorizes
                out[x] = np.rint(row[x] * scale) * step  # ties to even, as codecs.quantise_disparity
        else:
            out[:] = row
        previous: int | np.int64 = 0
        for x in range(width):
            value_bits = np.int64(bits[y, x])
            if (value_bits & 0x7F800000) != 0x7F800000:  # finite
                largest = max(largest, value_bits & 0x7FFFFFFF)
            code = _float24(value_bits)
            delta = (code - previous) & 0xFFFFFF
            previous = code
            planes[y, 0, x] = delta >> 16
            planes[y, 1, x] = (delta >> 8) & 0xFF
            planes[y, 2, x] = delta & 0xFF
    return largest


@dataclass(frozen=True)
class Pxr24Planes:
    """A map ready to write as PXR24. values: (H, W) float32, what the file stores (rounded to the
    step when one was given); planes: (H, 3, W) uint8, PXR24's byte planes; largest: the largest
    magnitude of a finite value (0.0 when there is none)."""

    values: np.ndarray
    planes: np.ndarray
    largest: float

    def encode(
        self,
        channel: str = "Y",
        attributes: Mapping[str, float | str] | None = None,
        deflate: Deflate | None = None,
    ) -> bytes:
        """EXR bytes of the one channel; attributes: extra header attributes (name -> text or
        number; a number is stored as a 32-bit float); deflate: each chunk's zlib compression
        (libdeflate's by default)."""
        deflate = deflate or libdeflate_compress
        height, width = self.values.shape
        header = _header(channel, width, height, attributes or {})
        starts = range(0, height, _LINES_PER_CHUNK)
        offset = len(header) + 8 * len(starts)
        offsets: list[int] = []
        parts: list[bytes] = []
        for y in starts:
            data = deflate(self.planes[y : y + _LINES_PER_CHUNK], _DEFLATE_LEVEL)
            uncompressed = self.values[y : y + _LINES_PER_CHUNK]
            if len(data) >= uncompressed.nbytes:
                data = uncompressed.tobytes()  # readers take a chunk of the raw size as stored as is
            offsets.append(offset)
            parts += (struct.pack("<ii", y, len(data)), data)  # chunk: first line, size, data
            offset += 8 + len(data)
        return b"".join((header, struct.pack(f"<{len(offsets)}Q", *offsets), *parts))


def pxr24_planes(values: np.ndarray, step: float | None = None) -> Pxr24Planes:
    """PXR24's transform of a map, in one pass.

    values: (H, W) float, any units, stored as float32 and read back rounded to 24-bit floats
    (exact for values with at most 16 significant bits). step: a power of two; the values are first
    rounded to its nearest multiple (ties to even; NaN and ±inf stay), exactly
    ``codecs.quantise_disparity`` (a test checks it), in the same pass.
    """
    if values.ndim != 2 or 0 in values.shape:
        raise ValueError(f"EXR maps must be non-empty 2-D (H, W), got shape {values.shape}")
    height, width = values.shape
    stored = np.empty((height, width), "<f4")
    planes = np.empty((height, 3, width), np.uint8)
    scale = 0.0 if step is None else 1.0 / step
    largest = _planes(np.ascontiguousarray(values, dtype="<f4"), np.float32(scale), np.float32(step or 0), stored, planes)
    return Pxr24Planes(stored, planes, float(np.uint32(largest).view(np.float32)))


def encode_pxr24(values: np.ndarray, channel: str = "Y", attributes: Mapping[str, float | str] | None = None) -> bytes:
    """EXR bytes of one float32 channel, PXR24-compressed.

    values: (H, W) float, any units, stored as float32 and read back rounded to 24-bit floats
    (exact for values with at most 16 significant bits). attributes: extra header attributes
    (name -> text or number; a number is stored as a 32-bit float).
    """
    return pxr24_planes(values).encode(channel, attributes)
