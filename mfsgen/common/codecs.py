"""Member codecs in memory: float32 EXR (OpenEXR >= 3.5), PNG (ISA-L, libdeflate or OpenCV), PFM.

Disparity is stored as float32 (half loses up to 0.06 px at 128-256 px) in a single channel named
``Y`` with ZIP or PXR24 compression, which OpenCV 4.x (``OPENCV_IO_ENABLE_OPENEXR=1``) can also read.
PXR24 files are written by ``mfsgen.common.pxr24`` (ISA-L or libdeflate), the others by OpenEXR.
"""

from __future__ import annotations

import io
import re
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import cv2
import numpy as np
import OpenEXR

from mfsgen.common import isal_deflate
from mfsgen.common.constants import MAX_PIXELS_LIMIT
from mfsgen.common.pxr24 import Deflate, encode_pxr24, libdeflate_compress, pxr24_planes

CHANNEL = "Y"

# OpenEXR compressions a map may be written with; OpenCV 4.x's EXR reader knows both.
EXR_COMPRESSIONS = {"zip": OpenEXR.ZIP_COMPRESSION, "pxr24": OpenEXR.PXR24_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}


# Encoding dominates CPU time after depth. Level 1 with the fixed "up" filter (instead of zlib level
# 3 with adaptive filtering) halves the encode time and speeds up decoding in the loader by a
# quarter, for files ~12 % larger; bench/bench_pipeline.py measures the trade-off.
DEFAULT_PNG_LEVEL = 1
# "isal", the default: "up"-filtered rows compressed by ISA-L's deflate (mfsgen.common.isal_deflate,
# its stream at one address so that its bytes are the same in every process), the bytes
# python-isal's isal_zlib.compress gives in most processes. "libdeflate": the same rows by libdeflate, about half as fast,
# whose bytes are a function of the rows alone (on any CPU, at any address). "opencv": libpng + zlib
# through OpenCV, "up" filter. All three write standard 8-bit PNGs.
PNG_ENCODERS = {"libdeflate": range(13), "isal": isal_deflate.LEVELS, "opencv": range(10)}
DEFAULT_PNG_ENCODER = "isal"


_DEFLATES: dict[str, Deflate] = {"isal": isal_deflate.zlib_compress, "libdeflate": libdeflate_compress}


def exr_deflate(encoder: str) -> Deflate:
    """The zlib deflate (data, level) -> bytes of PXR24 chunks for a ``png_encoder``: ISA-L's for
    ``isal``, libdeflate's otherwise."""
    return _DEFLATES["isal" if encoder == "isal" else "libdeflate"]


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_UP = 2


def encode_exr(values: np.ndarray, compression: str = "zip", attributes: Mapping[str, float | str] | None = None) -> bytes:
    """Encode a single-channel map as EXR bytes.

    values: (H, W) float, any units; stored as float32, channel ``Y``. compression: ``zip``
    (lossless) or ``pxr24`` (rounds each float32 to 16 significant bits, lossless for values that
    have no more, see ``encode_disparity``) or ``none`` (fastest). attributes: extra header
    attributes (name -> number or text; a Python float is stored as a 32-bit float), e.g. the
    depth cache's focal length.
    """
    if values.ndim != 2:
        raise ValueError(f"EXR maps must be 2-D (H, W), got shape {values.shape}")
    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"EXR compression must be one of {sorted(EXR_COMPRESSIONS)}, got {compression!r}")
    pixels = np.ascontiguousarray(values, dtype=np.float32)
    if compression == "pxr24":
        return encode_pxr24(pixels, CHANNEL, attributes)
    header = {"compression": EXR_COMPRESSIONS[compression], "type": OpenEXR.scanlineimage, **(attributes or {})}
    buffer = io.BytesIO()
    OpenEXR.File(header, {CHANNEL: pixels}).write(buffer)
    return buffer.getvalue()


def decode_exr(data: bytes, channel: str | None = None) -> np.ndarray:
    """Decode EXR bytes to an (H, W) float32 array.

    channel: the channel to read; by default ``Y``, or the only channel when there is one.
    Raises ValueError naming the channels present when the requested one is missing.
    """
    return decode_exr_with_header(data, channel)[0]


def decode_exr_sized(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    """`decode_exr` of a map that must be (H, W) ``shape``; ValueError otherwise, before decoding
    when its header states another size (a 1.1 MB map of zeros may state 16384 x 16384)."""
    stated = [size for size in stated_sizes(data)[1] if size != shape]
    if stated:
        raise ValueError(f"a map of {stated[0]} (H, W), not {shape}")
    values = decode_exr(data)
    if values.shape != shape:
        raise ValueError(f"a map of {values.shape} (H, W), not {shape}")
    return values


_EXR_MAGIC = b"\x76\x2f\x31\x01"


def _exr_parts(data: bytes) -> list[Any]:
    """The parts of EXR bytes, headers only (nothing decoded); OpenEXR's bare errors for bad bytes."""
    return list(OpenEXR.File(io.BytesIO(data), header_only=True).parts)


def _window_size(window: Any) -> tuple[int, int]:
    """(H, W) of an EXR data window (its two int32 corners: no overflow in Python's ints)."""
    low, high = window
    return int(high[1]) - int(low[1]) + 1, int(high[0]) - int(low[0]) + 1


def decode_exr_with_header(data: bytes, channel: str | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """Like :func:`decode_exr`, and also the file's header attributes (name -> value).

    The header is read first: a data window above `MAX_PIXELS_LIMIT` pixels is refused before
    OpenEXR allocates it (a few hundred bytes can declare 90000 x 90000, 30 GiB), and so are more
    values than that over all channels and parts (OpenEXR decodes every one: a 1.1 MB file of 257
    channels of 1024 x 1024 zeros took 1.1 GB, and nothing bounded the channels' number)."""
    try:
        values = 0
        for part in _exr_parts(data):
            height, width = _window_size(part.header["dataWindow"])
            if width > 0 and height > 0 and width * height > MAX_PIXELS_LIMIT:
                raise ValueError(f"its header declares {width}x{height} pixels, above the {MAX_PIXELS_LIMIT} a map may have")
            values += max(width, 0) * max(height, 0) * len(part.header.get("channels") or ())
        if values > MAX_PIXELS_LIMIT:
            raise ValueError(
                f"its header declares {values} values over its channels, above the {MAX_PIXELS_LIMIT} a map may have"
            )
        exr = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        channels, header = exr.channels(), exr.header()
    except Exception as error:  # OpenEXR raises bare RuntimeErrors/TypeErrors for bad bytes
        raise ValueError(f"not a readable EXR file: {error}") from error
    if channel is None:
        channel = CHANNEL if CHANNEL in channels or len(channels) != 1 else next(iter(channels))
    if channel not in channels:
        raise ValueError(f"EXR has no channel {channel!r}; channels present: {sorted(channels)}")
    return np.ascontiguousarray(channels[channel].pixels, dtype=np.float32), dict(header)


# Disparity precision of the stored map: "exact" keeps every float32 bit (ZIP); "1/N", N a power
# of two, rounds to the nearest multiple of 1/N px. Rounded values have few significant bits, so
# PXR24 (which keeps 16) stores them exactly in a quarter of the raw size; ZIP of the same values
# takes about half, because ZIP's byte planes still carry the exponent and the upper mantissa.
EXACT = "exact"
DEFAULT_DISPARITY_PRECISION = "1/256"  # KITTI ground truth's precision; error <= 1/512 px, a quarter of raw float32
MAX_PRECISION_DENOMINATOR = 1 << 16
# PXR24 keeps the sign, the 8 exponent bits and the top 15 of 23 mantissa bits: 16 significant bits.
_PXR24_SIGNIFICANT_BITS = 16


def disparity_step(precision: str) -> float | None:
    """Grid step, pixels, of a ``disparity_precision`` setting: None for ``exact``, 1/N for ``1/N``.

    N must be a power of two from 1 to 65536, so that every multiple of the step is a float32
    exactly and the rounding error is at most half a step. Raises ValueError otherwise.
    """
    if precision == EXACT:
        return None
    try:
        step = Fraction(str(precision))
    except (ValueError, ZeroDivisionError):
        step = None
    if (
        step is None
        or step.numerator != 1
        or step.denominator & (step.denominator - 1)
        or step.denominator > MAX_PRECISION_DENOMINATOR
    ):
        raise ValueError(
            f"disparity_precision: must be 'exact' or '1/N' with N a power of two from 1 to "
            f"{MAX_PRECISION_DENOMINATOR} (e.g. '1/256'), got {precision!r}"
        )
    return 1.0 / step.denominator


def quantise_disparity(disparity: np.ndarray, step: float) -> np.ndarray:
    """Round a map to the nearest multiple of ``step`` (ties to even); NaN and ±inf stay as they are.

    disparity: (H, W) float, pixels. step: a power of two, pixels (``disparity_step``).
    Returns (H, W) float32 with |result - disparity| <= step / 2 wherever disparity is finite (the
    scaling by a power of two is exact, so the rounding is the only error), except where
    |disparity| / step overflows float32 (above 3.4e38 * step: it becomes ±inf).
    """
    rounded = np.multiply(disparity, np.float32(1.0 / step), dtype=np.float32)
    np.rint(rounded, out=rounded)
    rounded *= np.float32(step)
    return rounded  # type: ignore[no-any-return]  # numpy's stubs type multiply(..., dtype=) as Any


def encode_disparity(
    disparity: np.ndarray, precision: str = DEFAULT_DISPARITY_PRECISION, encoder: str = DEFAULT_PNG_ENCODER
) -> bytes:
    """Encode a disparity map as a float32 EXR (channel ``Y``) at a ``disparity_precision``.

    disparity: (H, W) float, pixels. ``exact``: the float32 map, ZIP. ``1/N``: the map rounded to
    multiples of 1/N (``quantise_disparity``; maximum error 1/(2N) px), then PXR24, which is
    lossless on those values while every |value| <= 65536/N px (256 px at 1/256), or ZIP when a
    value is larger. Either way any OpenEXR reader returns float32 values within 1/(2N) px.
    encoder: the sample's ``png_encoder``, whose deflate PXR24 uses (``exr_deflate``).
    """
    step = disparity_step(precision)
    if step is None:
        return encode_exr(disparity)
    # Rounding and PXR24's transform in one pass over the map (its values are quantise_disparity's).
    transformed = pxr24_planes(np.asarray(disparity), step)
    if transformed.largest <= step * 2**_PXR24_SIGNIFICANT_BITS:  # NaN and ±inf PXR24 keeps as they are
        return transformed.encode(CHANNEL, deflate=exr_deflate(encoder))
    return encode_exr(transformed.values)  # ZIP: some value has more significant bits than PXR24 keeps


def _check_png_encoder(encoder: str, level: int) -> None:
    if encoder not in PNG_ENCODERS:
        raise ValueError(f"PNG encoder must be one of {sorted(PNG_ENCODERS)}, got {encoder!r}")
    levels = PNG_ENCODERS[encoder]
    if int(level) not in levels:
        raise ValueError(f"PNG level for encoder {encoder!r} must be {levels.start}-{levels.stop - 1}, got {level}")


def _png_chunk(kind: bytes, data: bytes) -> tuple[bytes, ...]:
    """A PNG chunk's parts (length, type, data, CRC), for one join of the whole file."""
    crc = zlib.crc32(data, zlib.crc32(kind))
    return struct.pack(">I", len(data)), kind, data, struct.pack(">I", crc)


def _deflated_png(rows: np.ndarray, width: int, colour_type: int, level: int, compress: Deflate) -> bytes:
    """An 8-bit PNG (one IDAT) of scanlines rows (H, W * channels) uint8, every row "up"-filtered."""
    height = rows.shape[0]
    filtered = np.empty((height, rows.shape[1] + 1), np.uint8)
    filtered[:, 0] = _FILTER_UP
    filtered[0, 1:] = rows[0]  # each byte minus the byte above it, mod 256; the first row as is
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])
    header = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    idat = compress(filtered, level)
    return b"".join((_PNG_SIGNATURE, *_png_chunk(b"IHDR", header), *_png_chunk(b"IDAT", idat), *_png_chunk(b"IEND", b"")))


def encode_png(image: np.ndarray, level: int = DEFAULT_PNG_LEVEL, encoder: str = DEFAULT_PNG_ENCODER) -> bytes:
    """Encode an image as PNG bytes.

    image: (H, W, 3) uint8 RGB, or (H, W) uint8 gray. level: compression level, ISA-L's 0-3 for
    ``isal``, libdeflate's 0-12 for ``libdeflate``, zlib's 0-9 for ``opencv``. encoder: a key of
    ``PNG_ENCODERS``; each writes 8-bit PNGs with every row "up"-filtered.
    """
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"PNG encoder takes (H, W[, 3]) uint8, got {image.dtype} {image.shape}")
    _check_png_encoder(encoder, level)
    if encoder in _DEFLATES:
        height, width = image.shape[:2]
        rows = np.ascontiguousarray(image).reshape(height, -1)
        return _deflated_png(rows, width, 2 if image.ndim == 3 else 0, int(level), _DEFLATES[encoder])
    pixels = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    ok, buffer = cv2.imencode(".png", pixels, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a PNG of shape {image.shape}")
    return buffer.tobytes()


def encode_mask(covered: np.ndarray, level: int = DEFAULT_PNG_LEVEL, encoder: str = DEFAULT_PNG_ENCODER) -> bytes:
    """Encode a coverage mask as an 8-bit grayscale PNG: 255 covered, 0 not covered.

    covered: (H, W) bool. 8-bit, not 1-bit: a 1-bit PNG would be a few KiB smaller, but Pillow (and
    so Hugging Face ``datasets``) reads it as mode "1", True/False instead of 255/0. Up-filtered runs
    of 255 compress to a few KiB either way (~0.2 ms at 640x480 with ISA-L).
    """
    covered = np.asarray(covered)
    if covered.dtype != np.bool_ or covered.ndim != 2:
        raise ValueError(f"coverage mask must be (H, W) bool, got {covered.dtype} {covered.shape}")
    return encode_png(covered.astype(np.uint8) * 255, level, encoder)


def stated_sizes(data: bytes) -> tuple[str, tuple[tuple[int, int], ...]]:
    """(what it is, the (H, W) of each image it states) of a PNG (``a PNG``, its IHDR) or an EXR
    (``an EXR``, each part's data window), read without decoding; ("", ()) for other bytes or an
    EXR header that cannot be read (decoding says what is wrong). What a reader checks before
    decoding: a 1 MB PNG member can state 20000 x 20000 (1.2 GB decoded), a 1.1 MB EXR of zeros
    16384 x 16384 (1 GiB of float32)."""
    if data.startswith(_PNG_SIGNATURE) and data[12:16] == b"IHDR" and len(data) >= 24:
        return "a PNG", ((int.from_bytes(data[20:24]), int.from_bytes(data[16:20])),)
    if data.startswith(_EXR_MAGIC):
        try:
            return "an EXR", tuple(_window_size(part.header["dataWindow"]) for part in _exr_parts(data))
        except Exception:  # OpenEXR raises bare RuntimeErrors/TypeErrors for bad bytes
            return "", ()
    return "", ()


def _imdecode(data: bytes, flags: int) -> np.ndarray | None:
    """cv2.imdecode, its refusals (a size above its limit: cv2.error) as ValueError."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error as error:
        raise ValueError(f"not a decodable image ({len(data)} bytes): {str(error).strip().splitlines()[-1]}") from None


def decode_rgb(data: bytes) -> np.ndarray:
    """PNG/JPEG bytes → (H, W, 3) uint8 RGB."""
    image = _imdecode(data, cv2.IMREAD_COLOR_RGB)
    if image is None:
        raise ValueError(f"not a decodable image ({len(data)} bytes)")
    return image


def decode_mask(data: bytes) -> np.ndarray:
    """Coverage-mask PNG bytes (255 covered, 0 filled) → (H, W) bool."""
    mask = _imdecode(data, cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise ValueError(f"not a decodable mask PNG ({len(data)} bytes)")
    return mask > 127


# conf.png: confidence in [0, 1] as a 16-bit grey PNG, value * CONFIDENCE_SCALE rounded
# (a step of 1/65535, far below what a loss weight needs, lossless to decode).
CONFIDENCE_SCALE = 65535


def encode_confidence(confidence: np.ndarray, level: int = DEFAULT_PNG_LEVEL) -> bytes:
    """Encode a confidence map as a 16-bit grey PNG: round(confidence * 65535).

    confidence: (H, W) float in [0, 1] (NaN is an error). level: zlib's 0-9. Written by OpenCV
    (libpng, up filter): the ISA-L and libdeflate writers here are 8-bit only.
    """
    values = np.asarray(confidence, dtype=np.float32)
    if values.ndim != 2 or not np.isfinite(values).all() or values.min(initial=0) < 0 or values.max(initial=0) > 1:
        raise ValueError(f"a confidence map is (H, W) finite values in [0, 1], got {values.dtype} {values.shape}")
    pixels = np.round(values * CONFIDENCE_SCALE).astype(np.uint16)
    params = [cv2.IMWRITE_PNG_COMPRESSION, int(level), cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    ok, buffer = cv2.imencode(".png", pixels, params)
    if not ok:
        raise ValueError(f"OpenCV could not encode a 16-bit PNG of shape {values.shape}")
    return buffer.tobytes()


def decode_confidence(data: bytes) -> np.ndarray:
    """conf.png bytes (16-bit grey) -> (H, W) float32 in [0, 1]."""
    pixels = _imdecode(data, cv2.IMREAD_UNCHANGED)
    if pixels is None or pixels.dtype != np.uint16 or pixels.ndim != 2:
        raise ValueError(f"not a 16-bit grey confidence PNG ({len(data)} bytes)")
    return pixels.astype(np.float32) / np.float32(CONFIDENCE_SCALE)


# The scale line's ending: line-based readers (fgets, readline) take spaces before it and a CRLF
# with it; a lone whitespace byte is the netpbm header's minimum.
_PFM_HEADER = re.compile(rb"\A(P[Ff])\s+(\d+)\s+(\d+)\s+([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)(?:[ \t]*\r?\n|\s)")


@dataclass(frozen=True)
class PfmHeader:
    """What a single-channel PFM's header says: (height, width), its byte order and where the
    pixels start."""

    shape: tuple[int, int]
    little_endian: bool
    start: int  # bytes of the header

    @property
    def size(self) -> int:
        """The bytes of the whole file the header describes."""
        return self.start + 4 * self.shape[0] * self.shape[1]


def pfm_header(data: bytes) -> PfmHeader:
    """The header at the start of PFM ``data`` (the pixels need not follow). ValueError for
    another header, 3-channel ``PF``, a zero size or scale."""
    match = _PFM_HEADER.match(data)
    if match is None:
        raise ValueError("not a PFM file: expected 'Pf', width, height and scale in the header")
    kind, width, height, scale = match.group(1), int(match.group(2)), int(match.group(3)), float(match.group(4))
    if kind == b"PF":
        raise ValueError("PFM has 3 channels ('PF'); a depth map must be single-channel ('Pf')")
    if scale == 0 or width == 0 or height == 0:
        raise ValueError(f"PFM header is invalid: {width}x{height}, scale {scale}")
    return PfmHeader((height, width), scale < 0, match.end())


def decode_pfm(data: bytes) -> np.ndarray:
    """PFM bytes -> (H, W) float32, top row first.

    PFM: ``Pf`` (1 channel), width, height, scale (negative: little-endian), then raw float32
    rows from the bottom up. The header lines may end in LF or CRLF (files written on Windows; the
    Middlebury SDK's and RAFT-Stereo's line-based readers accept both). Raises ValueError for other
    headers, 3-channel ``PF`` and truncation.
    """
    header = pfm_header(data)
    body = data[header.start : header.size]
    if len(body) < header.size - header.start:
        raise ValueError(f"PFM is truncated: {len(body)} of {header.size - header.start} pixel bytes")
    pixels = np.frombuffer(body, "<f4" if header.little_endian else ">f4").reshape(header.shape)
    return np.ascontiguousarray(pixels[::-1], dtype=np.float32)


def encode_pfm(values: np.ndarray) -> bytes:
    """(H, W) float map -> single-channel PFM bytes (``decode_pfm``'s inverse).

    Written as Scene Flow's files are: ``Pf``, width, height, scale -1 (little-endian), then
    float32 rows from the bottom up. NaN and ±inf are kept (Middlebury marks unknown pixels inf).
    """
    if values.ndim != 2 or values.size == 0:
        raise ValueError(f"PFM maps must be non-empty 2-D (H, W), got shape {values.shape}")
    height, width = values.shape
    rows = np.ascontiguousarray(values[::-1], dtype="<f4")
    return f"Pf\n{width} {height}\n-1\n".encode() + rows.tobytes()
