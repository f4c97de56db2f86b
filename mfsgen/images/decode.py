"""Read image files and decode their bytes to 8-bit RGB; read the camera's focal length from EXIF.

The pixel count is read from the format's own header (PNG IHDR, JPEG SOF, GIF, BMP, WebP, TIFF,
PNM, ICO; Pillow's header parse for other formats, and its own checks while it decodes) and an
image above ``max_pixels``, or one whose size cannot be read, is refused before any pixel is
decoded. OpenCV's own limit
(``OPENCV_IO_MAX_IMAGE_PIXELS``, read when OpenCV loads) is set to `MAX_PIXELS_LIMIT` by
``import mfsgen`` unless the environment sets it (mfsgen/__init__.py).

Problems become :class:`SampleError` with a stable code (``read.missing``, ``read.error``, ``read.too_large``,
``decode.empty``, ``decode.not_an_image``, ``decode.truncated``, ``decode.too_many_pixels``,
``decode.unsupported``, ``decode.error``) and the detail the index shows after ``"<stage>: "``.
"""

from __future__ import annotations

import contextlib
import io
import math
import re
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TypeGuard

import cv2
import numpy as np
from PIL import ExifTags, Image, ImageOps, UnidentifiedImageError

from mfsgen.common.constants import MAX_PIXELS_LIMIT
from mfsgen.common.failures import SampleError
from mfsgen.common.opencv_log import quiet_opencv
from mfsgen.common.storage import FileTooLargeError, Storage

# 64 Mpx (e.g. 8000 x 8000): a decoded RGB image of 192 MB plus its resize buffers per worker.
# OpenCV's own limit (2^30 px) lets one 2.6 MB PNG take 5.6 GB; no training image needs this many.
DEFAULT_MAX_PIXELS = 64_000_000

_MAGIC = {
    b"\xff\xd8\xff": "JPEG",
    b"\x89PNG\r\n\x1a\n": "PNG",
    b"BM": "BMP",
    b"II*\x00": "TIFF",
    b"MM\x00*": "TIFF",
    b"II+\x00": "TIFF",  # BigTIFF
    b"MM\x00+": "TIFF",
    b"GIF8": "GIF",
    b"\x00\x00\x01\x00": "ICO",
    b"\xff\x0a": "JPEG XL",  # a bare codestream
    b"\x00\x00\x00\x0cJXL \r\n\x87\n": "JPEG XL",  # the ISO box container
}


# ISO base media files (HEIF: an iPhone's .heic; AVIF) name their kind by brands in the ftyp box
# that opens them: the major brand, then the compatible ones.
_AVIF_BRANDS = frozenset({b"avif", b"avis"})
_HEIF_BRANDS = frozenset({b"heic", b"heix", b"heim", b"heis", b"hevc", b"hevx", b"hevm", b"hevs", b"mif1", b"msf1"})


def _iso_image(data: bytes) -> str | None:
    """``AVIF`` or ``HEIF`` for a file whose ftyp box names one of their brands, else None."""
    if data[4:8] != b"ftyp":
        return None
    box = data[8 : min(_u(data, 0, 4, "big"), 256)]  # major brand, minor version, compatible brands
    brands = {box[:4]} | {box[i : i + 4] for i in range(8, len(box) - 3, 4)}
    return "AVIF" if brands & _AVIF_BRANDS else "HEIF" if brands & _HEIF_BRANDS else None


def _format_of(data: bytes) -> str | None:
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WebP"
    if data[4:8] == b"ftyp":
        return _iso_image(data)
    if _PNM.match(data):
        return "PNM"
    return next((name for magic, name in _MAGIC.items() if data.startswith(magic)), None)


# Netpbm: magic P1..P6, then width and height as decimal text, with whitespace and # comments between.
_PNM_GAP = rb"(?:\s|#[^\r\n]*[\r\n])+"
_PNM = re.compile(rb"P[1-6]" + _PNM_GAP + rb"([0-9]{1,10})" + _PNM_GAP + rb"([0-9]{1,10})")
# then, but for the bitmaps P1 and P4, the largest sample value (the white of each channel): up to 65535
_PNM_MAXVAL = re.compile(_PNM.pattern + _PNM_GAP + rb"([0-9]{1,10})")
_PNM_PLAIN = (b"1", b"2", b"3")  # the magic's digit of the plain (decimal text) forms


def _pnm_scaled(image: np.ndarray, data: bytes) -> np.ndarray:
    """A PNM's samples as fractions of its maxval, on 0..255: OpenCV returns the stored values, so
    a PGM of maxval 4095 (a 12-bit camera's) came out nearly black and one of maxval 100 dark
    (Netpbm: a sample is value / maxval; values above it are clipped). ``image`` itself for any
    other file and for maxval 255 and 65535, which OpenCV's 8- and 16-bit results already span."""
    match = _PNM_MAXVAL.match(data) if data[1:2] in b"2356" else None
    maxval = int(match[3]) if match else 0
    if maxval in (0, 255, 65535):
        return image
    samples = np.minimum(image, maxval).astype(np.uint32)
    if maxval < 255 and data[1:2] in _PNM_PLAIN:
        # OpenCV scales a plain PNM of maxval < 255 itself, truncating v * 255 / maxval (a binary
        # one it does not): its steps exceed 1, so the ceiling of the inverse is v again, which is
        # then rounded as a binary file's (the same image decodes alike in either form).
        samples = (image.astype(np.uint32) * maxval + 254) // 255
    return _by_maxval(samples, maxval)


def _by_maxval(samples: np.ndarray, maxval: int) -> np.ndarray:
    """uint8 round(v * 255 / maxval) of samples at most ``maxval``."""
    return ((samples.astype(np.uint32) * 510 + maxval) // (2 * maxval)).astype(np.uint8)


def _u(data: bytes, start: int, length: int, order: str = "little") -> int:
    return int.from_bytes(data[start : start + length], order)  # type: ignore[arg-type]


# ImageWidth, ImageLength, BitsPerSample, SamplesPerPixel, SampleFormat (1 unsigned, 2 signed
# integers, 3 IEEE float, 5 and 6 complex), TileWidth, TileLength, PlanarConfiguration (1: the
# samples of a pixel together, 2: one plane per channel), ExtraSamples (the first: 1 associated,
# premultiplied, alpha; 2 straight alpha)
_WIDTH, _LENGTH, _BITS, _SAMPLES, _SAMPLE_FORMAT, _TILE_WIDTH, _TILE_LENGTH = 256, 257, 258, 277, 339, 322, 323
_PLANAR, _EXTRA_SAMPLES = 284, 338
_TIFF_TAGS = frozenset({_WIDTH, _LENGTH, _BITS, _SAMPLES, _SAMPLE_FORMAT, _TILE_WIDTH, _TILE_LENGTH, _PLANAR, _EXTRA_SAMPLES})
_PREMULTIPLIED_PLANES = (2, 4, 8, 1)  # PlanarConfiguration, SamplesPerPixel, BitsPerSample, ExtraSamples
# The integer types libtiff reads these tags from, by size: BYTE, SHORT, LONG, IFD, LONG8, IFD8,
# and the signed SBYTE, SSHORT, SLONG, SLONG8 (not only SHORT and LONG: a width stored as an
# SLONG is a width to the decoder)
_TIFF_INTEGERS = {1: 1, 3: 2, 4: 4, 13: 4, 16: 8, 18: 8, 6: 1, 8: 2, 9: 4, 17: 8}
_TIFF_SIGNED = frozenset({6, 8, 9, 17})
_SAMPLE_FORMATS = {1: "unsigned integer", 2: "signed integer", 3: "float", 5: "complex integer", 6: "complex float"}
_UNSUPPORTED = "a pixel format mfsgen does not convert to RGB (it reads 1- to 16-bit unsigned integer and 3-channel float images)"


def _channels(count: int) -> str:
    return f"{count} channel{'s' if count > 1 else ''}"


def _tiff_tags(data: bytes) -> dict[int, int]:
    """The first value of each of the tags above in a TIFF's (classic or BigTIFF) first IFD (the
    page decoded), as libtiff reads them: of any integer type, and the first entry of a tag given
    twice (libtiff ignores later duplicates, so a second, small ImageWidth must not hide the
    first); {} when the IFD is cut short."""
    order = "little" if data[:2] == b"II" else "big"
    big = _u(data, 2, 2, order) == 43  # BigTIFF: 8-byte offsets and counts, 20-byte entries
    ifd, counted, size, inline = (_u(data, 8, 8, order), 8, 20, 8) if big else (_u(data, 4, 4, order), 2, 12, 4)
    count = _u(data, ifd, counted, order)
    if ifd == 0 or ifd + counted + size * count > len(data):
        return {}
    tags: dict[int, int] = {}
    for entry in range(ifd + counted, ifd + counted + size * count, size):
        tag, kind = _u(data, entry, 2, order), _u(data, entry + 2, 2, order)
        if tag not in _TIFF_TAGS or tag in tags or kind not in _TIFF_INTEGERS:
            continue
        # the count, then the value, each 4 bytes (8 in a BigTIFF); values that do not fit
        # there lie at the offset it holds
        length, values, value_at = _TIFF_INTEGERS[kind], _u(data, entry + 4, inline, order), entry + 4 + inline
        where = value_at if values * length <= inline else _u(data, value_at, inline, order)
        tags[tag] = int.from_bytes(data[where : where + length], order, signed=kind in _TIFF_SIGNED)  # type: ignore[arg-type]
    return tags


def _tiff_size(data: bytes) -> tuple[int, int] | None:
    """ImageWidth and ImageLength of a TIFF's first IFD (the page decoded)."""
    tags = _tiff_tags(data)
    return (tags[_WIDTH], tags[_LENGTH]) if {_WIDTH, _LENGTH} <= tags.keys() else None


def _tiff_unsupported(data: bytes) -> SampleError | None:
    """``decode.unsupported`` for a TIFF that OpenCV cannot read at all and whose header names
    pixels other than 1- to 16-bit unsigned integers of 1 to 4 channels (16-bit float, complex,
    5 channels...); None for any other file (then it is corrupt)."""
    if _format_of(data) != "TIFF":
        return None
    tags = _tiff_tags(data)
    channels, bits, kind = tags.get(_SAMPLES, 1), tags.get(_BITS, 1), tags.get(_SAMPLE_FORMAT, 1)
    if not tags or (kind == 1 and bits <= 16 and channels <= 4):
        return None
    what = _SAMPLE_FORMATS.get(kind, f"sample format {kind}")
    return SampleError(
        "decode.unsupported",
        f"TIFF with {_channels(channels)} of {bits}-bit {what} pixels: {_UNSUPPORTED}",
    )


def _check_tiff(data: bytes, max_pixels: int) -> None:
    """``decode.too_many_pixels`` for a tiled TIFF whose tiles (TileWidth x TileLength) hold more
    than ``max_pixels``: its decoders allocate a whole tile whatever the image's size (a 780 KB,
    512x512 TIFF of one 16384x16368 tile took 1 GB to decode). ``decode.unsupported`` for channels
    stored as separate planes (PlanarConfiguration 2) other than 8-bit RGB, RGBA or CMYK: OpenCV
    and Pillow decode 16-bit and float planes, and gray with alpha, to wrong pixels (a 16-bit RGB
    photo came out as coloured noise)."""
    tags = _tiff_tags(data)
    width, height = tags.get(_TILE_WIDTH, 0), tags.get(_TILE_LENGTH, 0)
    if width * height > max_pixels:
        raise SampleError(
            "decode.too_many_pixels",
            f"its tiles are {width}x{height}, {width * height / 1e6:.1f} Mpx each (decoded whole), {_above(max_pixels)}",
        )
    channels, bits = tags.get(_SAMPLES, 1), tags.get(_BITS, 1)
    if tags.get(_PLANAR, 1) == 2 and channels > 1 and not (bits == 8 and channels in (3, 4)):
        raise SampleError(
            "decode.unsupported",
            f"TIFF with {_channels(channels)} of {bits}-bit samples stored as separate planes (PlanarConfiguration 2): "
            "mfsgen reads separate planes only of 8-bit RGB, RGBA or CMYK; save it with the samples of each pixel "
            "together (PlanarConfiguration 1, the default of most writers)",
        )


def _webp_size(data: bytes) -> tuple[int, int] | None:
    chunk = data[12:16]
    if chunk == b"VP8X":  # extended: the canvas, 24-bit width - 1 and height - 1
        return _u(data, 24, 3) + 1, _u(data, 27, 3) + 1
    if chunk == b"VP8L" and data[20:21] == b"\x2f":  # lossless: 14-bit width - 1 and height - 1
        bits = _u(data, 21, 4)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8 " and data[23:26] == b"\x9d\x01\x2a":  # lossy key frame
        return _u(data, 26, 2) & 0x3FFF, _u(data, 28, 2) & 0x3FFF
    return None


def _native_size(data: bytes, kind: str | None) -> tuple[int, int] | None:
    """(width, height) from the format's own header, parsed here rather than by Pillow: Pillow reads
    the chunks before the pixels too and gives up on some (a 2 MB zTXt before IDAT), while the size
    is at a fixed place of the first header. None when the format is not one of these or its
    header is cut short or malformed."""
    if kind == "PNG":
        return (_u(data, 16, 4, "big"), _u(data, 20, 4, "big")) if data[12:16] == b"IHDR" and len(data) >= 24 else None
    if kind == "JPEG":
        return jpeg_size(data)
    if kind == "GIF":  # the logical screen
        return (_u(data, 6, 2), _u(data, 8, 2)) if len(data) >= 10 else None
    if kind == "BMP":
        if _u(data, 14, 4) == 12:  # BITMAPCOREHEADER: 16-bit sides
            return _u(data, 18, 2), _u(data, 20, 2)
        # a negative height means rows stored top-down
        height = int.from_bytes(data[22:26], "little", signed=True)
        return (_u(data, 18, 4), abs(height)) if len(data) >= 26 else None
    if kind == "WebP":
        return _webp_size(data) if len(data) >= 30 else None
    if kind == "TIFF":
        return _tiff_size(data)
    if kind == "PNM":
        match = _PNM.match(data)
        return (int(match[1]), int(match[2])) if match else None
    if kind == "ICO":
        return _ico_size(data)
    return None


def _ico_size(data: bytes) -> tuple[int, int] | None:
    """The largest image an ICO holds, from each one's own header (a PNG's IHDR, a bitmap's DIB
    header, whose height counts the mask too): Pillow opens an icon by decoding it, whatever its
    directory entry says (16 x 16 held a 9000 x 9000 PNG, 370 MB to decode), and does so in
    ``Image.open``, before any check of mfsgen's; None when no entry can be read."""
    sizes = []
    for entry in range(6, 6 + 16 * _u(data, 4, 2), 16):
        start = _u(data, entry + 12, 4)
        image = data[start : start + 24]
        if len(image) < 24:  # past the end (Pillow cannot read it either): it must not hide the others
            continue
        png = image.startswith(_PNG_SIGNATURE)
        sizes.append((_u(image, 16, 4, "big"), _u(image, 20, 4, "big")) if png else (_u(image, 4, 4), _u(image, 8, 4) // 2))
    return max(sizes, key=lambda size: size[0] * size[1], default=None)


def pixel_size(data: bytes, header: Image.Image | None) -> tuple[int, int] | None:
    """(width, height) of encoded image ``data`` as its header states, before any pixel is decoded:
    from the format's own header, and Pillow's parse (``header``, None when it failed); the larger
    when both give one. None when neither can be read."""
    sizes = [size for size in (_native_size(data, _format_of(data)), header.size if header is not None else None) if size]
    return max(sizes, key=lambda size: size[0] * size[1]) if sizes else None


# JPEG start-of-frame markers (baseline, progressive, lossless...; not DHT 0xC4, JPG 0xC8, DAC 0xCC).
_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length (TEM, RST0..RST7), which libjpeg passes over anywhere: a parser that
# read a length after one landed on whatever the next bytes said, a small start of frame planted
# in a comment, while libjpeg decoded the real one of 12000 x 12000.
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})
# Colour images are decoded straight to RGB (libjpeg-turbo writes RGB itself: no BGR pass after).
_RGB = cv2.IMREAD_COLOR_RGB
_REDUCED = tuple(
    (factor, (flag & ~cv2.IMREAD_COLOR) | _RGB)
    for factor, flag in ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
)


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, as stored (before EXIF orientation);
    None when ``data`` is not a JPEG or has no readable frame header."""
    frame = _jpeg_frame(data)
    return None if frame is None else frame[1:]


_NOT_FILL = re.compile(rb"[^\xff]")
_SOS, _END = 0xDA, -1
# Fill bytes (0xFF) before one marker: any number is valid, but Pillow's header parser reads them
# one at a time (5 MB took 4 s), and no encoder writes more than a few.
_MAX_FILL = 4096


def _jpeg_markers(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(position, marker, fill bytes before it) of each marker of a JPEG's header, from the first
    after SOI to the start of scan (SOS) or the end of what is readable; `_END` for the end of
    data reached in fill bytes."""
    position = 2
    while position + 9 <= len(data) and data[position] == 0xFF:
        following = _NOT_FILL.search(data, position + 1)  # a run of fill bytes skipped at once
        if following is None:
            yield len(data), _END, len(data) - position - 1
            return
        fill, position = following.start() - position - 1, following.start() - 1
        if position + 9 > len(data):
            return
        marker = data[position + 1]
        yield position, marker, fill
        if marker == _SOS:
            return
        # no length follows a standalone marker: reading one would skip past the frame header
        position += 2 if marker in _STANDALONE_MARKERS else 2 + int.from_bytes(data[position + 2 : position + 4])


def _jpeg_frame(data: bytes) -> tuple[int, int, int] | None:
    """(sample precision in bits, width, height) from a JPEG's start-of-frame header; None as
    `jpeg_size`."""
    if not data.startswith(b"\xff\xd8"):
        return None
    for position, marker, _ in _jpeg_markers(data):
        if marker in _SOF_MARKERS:
            height, width = int.from_bytes(data[position + 5 : position + 7]), int.from_bytes(data[position + 7 : position + 9])
            return (data[position + 4], width, height) if width and height else None
    return None


def reduction_for(data: bytes, at_least: tuple[int, int]) -> int:
    """Largest JPEG DCT scaling denominator (8, 4, 2, else 1) whose decode still has both sides >=
    ``at_least`` (W, H), as stored (before EXIF orientation). 1 for anything not JPEG."""
    size = jpeg_size(data)
    if size is None:
        return 1
    for denominator, _ in _REDUCED:
        if -(-size[0] // denominator) >= at_least[0] and -(-size[1] // denominator) >= at_least[1]:
            return denominator
    return 1


def max_file_bytes(max_pixels: int) -> int:
    """The most bytes an image file of ``max_pixels`` pixels may hold: 16 a pixel (float RGBA,
    uncompressed, the largest pixel mfsgen reads) and 64 MiB for its metadata (EXIF previews,
    colour profiles, XMP)."""
    return 16 * max_pixels + (64 << 20)


def read_image_bytes(path: str | Path, store: Storage, max_pixels: int = DEFAULT_MAX_PIXELS) -> bytes:
    """The bytes of an image file (a local path or a URL, read with ``store``'s options); raises
    SampleError ``read.missing``, ``read.error``, or ``read.too_large`` for a file larger than any
    image of ``max_pixels`` pixels (`max_file_bytes`), read no further than that."""
    limit = max_file_bytes(max_pixels)
    try:
        return store.read_bytes(path, limit)
    except FileTooLargeError as error:
        raise SampleError(
            "read.too_large",
            f"the file holds more than {limit / 1e6:.0f} MB, more than an image of images.max_pixels {max_pixels} "
            "pixels can (16 bytes a pixel, and 64 MiB of metadata)",
        ) from error
    except FileNotFoundError as error:
        raise SampleError("read.missing", "file not found") from error
    except OSError as error:
        raise SampleError("read.error", str(error.strerror or error)) from error


_BOMB_PIXELS = re.compile(r"\((\d+) pixels\)")


def _header(data: bytes, max_pixels: int) -> Image.Image | None:
    """Pillow's lazily opened image (header parsed, pixels not decoded); None if Pillow cannot."""
    try:
        with warnings.catch_warnings():
            # Our own limit applies below; Pillow's warning above 89 Mpx is noise, and so are its
            # warnings on a damaged header ("Truncated File Read"): the SampleError says it.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            warnings.simplefilter("ignore", UserWarning)
            return Image.open(io.BytesIO(data))
    except Image.DecompressionBombError as error:
        # Pillow refuses above 2 x its 89 Mpx limit, a format whose size mfsgen does not parse
        # itself (those it parses are checked first); said in max_pixels' terms, not Pillow's.
        found = _BOMB_PIXELS.search(str(error))
        stated = f"{int(found[1]) / 1e6:.1f} Mpx as its header states" if found else "its header states more pixels"
        if found and int(found[1]) > max_pixels:
            raise SampleError("decode.too_many_pixels", f"{stated}, {_above(max_pixels)}") from error
        limit = 2 * (Image.MAX_IMAGE_PIXELS or 0) / 1e6
        raise SampleError("decode.too_many_pixels", f"{stated}: above the {limit:.0f} Mpx its decoder (Pillow) opens") from error
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError):
        return None  # e.g. float TIFF: OpenCV may still read it


# 35 mm equivalent focal lengths are defined on the diagonal of a 36 x 24 mm frame (43.27 mm).
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
_EXIF_IFD = 0x8769
_FOCAL_LENGTH_35MM = 0xA405  # FocalLengthIn35mmFilm, mm (0: unknown)
_FOCAL_LENGTH = 0x920A  # FocalLength, mm
_FOCAL_PLANE_X_RESOLUTION = 0xA20E  # sensor pixels along the image width per resolution unit
_FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
# Millimetres per FocalPlaneResolutionUnit: EXIF's 2 (inch, its default) and 3 (cm), and the 4 (mm)
# and 5 (micrometre) some cameras write; 1 ("no unit") cannot be converted.
_RESOLUTION_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
# Focal lengths, in image diagonals, that a camera can have: 35 mm equivalents of 5 mm (a 154 degree
# diagonal view) to 2000 mm. Outside is software-written or corrupt EXIF, read as "no focal".
EXIF_FOCAL_DIAGONALS = (5.0 / FULL_FRAME_DIAGONAL_MM, 2000.0 / FULL_FRAME_DIAGONAL_MM)


def _positive(value: object) -> float | None:
    """An EXIF number (an IFDRational, int or float) as a positive finite float, else None."""
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return number if math.isfinite(number) and number > 0 else None


def exif_focal(header: Image.Image) -> float | None:
    """The camera's focal length from the EXIF of a lazily opened image, in image diagonals
    (f_px / hypot(W, H)), or None when absent or implausible.

    A focal length in diagonals is the same at any isotropic resize and under EXIF rotation, so it
    converts to pixels of the prepared image as ``diagonals * hypot(W, H)`` of that image.
    FocalLengthIn35mmFilm comes first: f35 / 43.27 (the full-frame diagonal, the convention by
    which cameras compute it; it survives resizing by software). Else FocalLength (mm) times
    FocalPlaneXResolution (sensor pixels per mm), which is in pixels of the camera's own image, so
    only right for a file at the size the camera wrote. Reads the header's EXIF block only: a PNG
    whose EXIF chunk comes after the pixels (where Pillow would decode them to reach it) and
    formats Pillow cannot open give None.
    """
    if "exif" not in header.info and not hasattr(header, "tag_v2"):  # tag_v2: a TIFF's own IFD
        return None
    try:
        with warnings.catch_warnings():
            # Pillow warns once per tag whose data runs past the block ("Tag data larger than
            # file"): an EXIF of 4,000 such tags printed 8,000 lines; it skips them, as mfsgen does
            warnings.simplefilter("ignore", UserWarning)
            tags = header.getexif().get_ifd(_EXIF_IFD)
    except (OSError, ValueError, SyntaxError, KeyError, TypeError):  # malformed EXIF: as if none
        return None
    focal_35mm = _positive(tags.get(_FOCAL_LENGTH_35MM))
    if focal_35mm is not None:
        diagonals = focal_35mm / FULL_FRAME_DIAGONAL_MM
    else:
        focal_mm = _positive(tags.get(_FOCAL_LENGTH))
        per_unit = _positive(tags.get(_FOCAL_PLANE_X_RESOLUTION))
        unit = tags.get(_FOCAL_PLANE_RESOLUTION_UNIT, 2)
        unit_mm = _RESOLUTION_UNIT_MM.get(unit) if isinstance(unit, int) else None
        if focal_mm is None or per_unit is None or unit_mm is None:
            return None
        diagonals = focal_mm * per_unit / unit_mm / math.hypot(*header.size)
    low, high = EXIF_FOCAL_DIAGONALS
    return diagonals if low <= diagonals <= high else None


def _above(max_pixels: int) -> str:
    """How a refusal for size says which setting refused it, and how far it goes."""
    return f"above images.max_pixels {max_pixels} (the setting goes up to {MAX_PIXELS_LIMIT})"


def _check_pixels(width: int, height: int, max_pixels: int) -> None:
    if width * height > max_pixels:
        raise SampleError(
            "decode.too_many_pixels",
            f"{width}x{height} is {width * height / 1e6:.1f} Mpx, {_above(max_pixels)}",
        )


def _check_jpeg(data: bytes) -> None:
    """``decode.truncated`` for a JPEG of thousands of fill bytes before a marker (`_MAX_FILL`),
    ``decode.unsupported`` for a JPEG of other than 8-bit samples (12-bit, or 16-bit lossless):
    neither OpenCV nor Pillow decodes one, and it is a valid file, not a truncated one."""
    fill = max((fill for _, _, fill in _jpeg_markers(data)), default=0)
    if fill > _MAX_FILL:
        raise SampleError("decode.truncated", f"corrupt JPEG file: {fill} fill bytes before one marker (encoders write a few)")
    frame = _jpeg_frame(data)
    if frame is not None and frame[0] != 8:
        raise SampleError(
            "decode.unsupported",
            f"JPEG with {frame[0]}-bit samples (its frame header's precision): mfsgen's decoders (OpenCV, Pillow) "
            "read only 8-bit JPEGs; convert it to a 16-bit PNG or TIFF",
        )


# Formats that OpenCV decodes wrong or not at all, read by Pillow where a plugin of its reads them
# (mfsgen's name: Pillow's). OpenCV ignores an AVIF's orientation (its irot and imir boxes: a
# photo turned by 90 degrees came out sideways) and returns 10- and 12-bit samples unscaled, as
# if of 16 bits (nearly black).
_PILLOW_FORMATS = {"AVIF": "AVIF", "HEIF": "HEIF", "JPEG XL": "JXL"}


def _has_transparency(header: Image.Image | None) -> TypeGuard[Image.Image]:
    # An alpha channel (RGBA, LA, PA...) or a transparent colour key (PNG tRNS, GIF transparency).
    return header is not None and ("A" in header.mode or "a" in header.mode or "transparency" in header.info)


def _pillow_decodes(header: Image.Image | None, data: bytes, kind: str | None) -> TypeGuard[Image.Image]:
    """Whether Pillow decodes the image rather than OpenCV: transparency of any kind, a format of
    `_PILLOW_FORMATS`, a 16-bit BMP, whose 5- and 6-bit channels OpenCV widens by a shift
    alone (white came out as 248, every colour up to 7 levels dark; Pillow scales them to 255),
    and a CMYK or YCCK JPEG, which OpenCV converts a level too bright (black as 1, 1, 1; Pillow
    rounds (1 - C)(1 - K) to nearest)."""
    bmp16 = kind == "BMP" and _u(data, 14, 4) >= 40 and _u(data, 28, 2) == 16  # a BITMAPINFOHEADER's (or later) bit count
    cmyk_jpeg = kind == "JPEG" and header is not None and header.mode == "CMYK"
    return _has_transparency(header) or (header is not None and (kind in _PILLOW_FORMATS or bmp16 or cmyk_jpeg))


def decode_image(data: bytes, max_pixels: int = DEFAULT_MAX_PIXELS, at_least: tuple[int, int] | None = None) -> np.ndarray:
    """Decode image bytes to (H, W, 3) uint8 RGB (:func:`decode_with_focal` without the focal)."""
    return decode_with_focal(data, max_pixels, at_least)[0]


def decode_with_focal(
    data: bytes, max_pixels: int = DEFAULT_MAX_PIXELS, at_least: tuple[int, int] | None = None
) -> tuple[np.ndarray, float | None]:
    """Decode image bytes to (H, W, 3) uint8 RGB, with the EXIF focal length in image diagonals
    (:func:`exif_focal`, from the header already parsed for the size check; None: none).

    EXIF orientation is applied (an AVIF's irot and imir too); grayscale becomes RGB; transparency
    of any kind (alpha channel, palette or colour key) is composited over white, as viewers show
    it; 16-bit and float images are scaled to 8 bits, PNM samples by their maxval, a 16-bit PNG's by its sBIT; an animation
    gives its first frame; colour profiles are not applied (docs/checks.md, "What each input
    decodes to", has every format's rules). Images above `max_pixels` pixels are
    refused from their header, before decoding (`pixel_size`); so are images whose size cannot be
    read from their header (as corrupt or unknown). Raises SampleError.
    at_least: (W, H), as stored (before EXIF orientation). When given, a JPEG is decoded with
    libjpeg's DCT scaling at 1/2, 1/4 or 1/8 of its size, the smallest that still has both sides >=
    these (``reduction_for``): several times faster for a large photo that is only needed small (a
    fill background). EXIF orientation is applied afterwards, so the result's sides may be swapped
    against ``at_least`` (its long side >= max(at_least), its short side >= min(at_least)). The
    result is not bit-identical to a full decode followed by a resize, so only callers that promise
    no such identity use it. Other formats are decoded in full.
    """
    if not data:
        raise SampleError("decode.empty", "empty file")
    kind = _format_of(data)
    native = _native_size(data, kind)
    if native is not None:  # max_pixels before Pillow's own limit: a 16k x 16k PNG gets this rule's message
        _check_pixels(*native, max_pixels)
    if kind == "TIFF":
        _check_tiff(data, max_pixels)
    if kind == "JPEG":
        _check_jpeg(data)
    header = _header(data, max_pixels)
    size = pixel_size(data, header)
    if size is None or 0 in size:
        raise _corrupt(data, "its size cannot be read from its header")
    _check_pixels(*size, max_pixels)
    try:
        if _pillow_decodes(header, data, kind):
            image = _decode_with_pillow(header, data, max_pixels)
        else:
            image = _decode_opaque(data, at_least, header, max_pixels)
    except cv2.error as error:
        # OpenCV's assertion texts span lines; the first names the failed check.
        raise SampleError("decode.error", str(error).strip().splitlines()[-1]) from error
    _check_pixels(image.shape[1], image.shape[0], max_pixels)
    return np.ascontiguousarray(image), None if header is None else exif_focal(header)


def _corrupt(data: bytes, why: str = "") -> SampleError:
    kind = _format_of(data)
    if kind is None:
        return SampleError("decode.not_an_image", f"not an image (unknown format, starts with {data[:8].hex()})")
    Image.init()  # registers Pillow's format plugins, the AVIF one where Pillow was built with libavif
    if kind in _PILLOW_FORMATS and _PILLOW_FORMATS[kind] not in Image.OPEN:
        return SampleError(
            "decode.unsupported",
            f"{kind} image: mfsgen's decoders (OpenCV, Pillow) read no {kind} in this installation; convert it to JPEG or PNG",
        )
    return SampleError("decode.truncated", f"corrupt or truncated {kind} file" + (f": {why}" if why else ""))


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG chunks that describe pixels without changing them: colour space and gamma (OpenCV applies
# neither), text, time, physical size, the background and the histogram. libpng parses each and
# prints a line on stderr for every malformed one ("libpng warning: iCCP: known incorrect sRGB
# profile"), once per file, between the progress bar's lines. Not here, so passed on: IHDR, PLTE,
# tRNS, IDAT, IEND, eXIf (orientation), APNG's acTL, fcTL and fdAT, and any chunk unknown.
_PNG_METADATA = frozenset(
    b"iCCP sRGB gAMA cHRM cICP mDCV cLLI sBIT bKGD hIST sPLT pHYs oFFs pCAL sCAL tIME tEXt zTXt iTXt".split()
)


def png_without_metadata(data: bytes) -> bytes:
    """PNG ``data`` without its `_PNG_METADATA` chunks, which OpenCV decodes to the same pixels
    (tests/images/test_decode_quiet.py checks every colour type and bit depth). ``data`` itself,
    not a copy, when it is not a PNG, has none of them, or has a chunk that runs past its end (then
    OpenCV reads the file as it is, to fail on it as before)."""
    if not data.startswith(_PNG_SIGNATURE):
        return data
    view, kept, start, position = memoryview(data), [], 0, 8
    while position + 12 <= len(data):
        kind, end = view[position + 4 : position + 8], position + 12 + int.from_bytes(view[position : position + 4])
        if end > len(data):
            return data
        if kind in _PNG_METADATA:
            kept.append(view[start:position])
            start = end
        position = end
        if kind == b"IEND":  # what follows is not PNG (libpng reads no further)
            break
    return b"".join([*kept, view[start:]]) if kept else data


def _opencv_buffer(data: bytes) -> np.ndarray:
    """The bytes OpenCV decodes ``data`` from, as a uint8 array (a view, not a copy, where no
    chunk is dropped)."""
    if data[1:2] in _PNM_PLAIN and not data[-1:].isspace() and _format_of(data) == "PNM":
        # Netpbm lets a plain PNM end right after its last sample; OpenCV then calls it truncated
        data += b"\n"
    return np.frombuffer(png_without_metadata(data), dtype=np.uint8)


# Pillow modes of 8-bit samples: a TIFF of one that OpenCV cannot read is read by Pillow
_EIGHT_BIT_MODES = frozenset({"1", "L", "P", "RGB", "CMYK", "YCbCr"})


def _decode_opaque(data: bytes, at_least: tuple[int, int] | None, header: Image.Image | None, max_pixels: int) -> np.ndarray:
    buffer = _opencv_buffer(data)
    reduction = 1 if at_least is None else reduction_for(data, at_least)
    with quiet_opencv:
        if at_least is not None and reduction > 1:
            image = cv2.imdecode(buffer, dict(_REDUCED)[reduction])
            # EXIF orientation may have swapped the sides; sorted, they still cover at_least's.
            if image is not None and min(image.shape[:2]) >= min(at_least) and max(image.shape[:2]) >= max(at_least):
                return image
        # OpenCV: colour reads apply EXIF orientation and give 3 channels (gray too); ANYDEPTH keeps
        # 16-bit precision to round.
        image = cv2.imdecode(buffer, _RGB | cv2.IMREAD_ANYDEPTH)
        if image is None:
            # a valid file whose pixels OpenCV reads only as stored (a single-channel float or a
            # 32-bit integer TIFF), else a corrupt one. OpenCV reads every PNG pixel format in
            # colour, so a PNG is not read again (it would print libpng's error a second time).
            stored = None if _format_of(data) == "PNG" else cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
            if stored is None and _format_of(data) == "TIFF" and header is not None and header.mode in _EIGHT_BIT_MODES:
                # OpenCV's tile reader refuses valid uncompressed tiles of some sizes (16, 48, 80 px:
                # "Invalid tile byte count"), which Pillow reads
                return _decode_with_pillow(header, data, max_pixels)
            raise _tiff_unsupported(data) or (_corrupt(data) if stored is None else _unsupported(data, stored))
    return _to_uint8(_png_scaled(image, data) if _format_of(data) == "PNG" else _pnm_scaled(image, data), data)


def _unsupported(data: bytes, pixels: np.ndarray) -> SampleError:
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    return SampleError(
        "decode.unsupported",
        f"{_format_of(data) or 'image'} with {_channels(channels)} of {pixels.dtype} pixels: {_UNSUPPORTED}",
    )


def _png_chunk(data: bytes, kind: bytes) -> bytes | None:
    """The data of a PNG's first ``kind`` chunk before its image data, else None."""
    position = 8
    while position + 12 <= len(data):
        length, found = int.from_bytes(data[position : position + 4]), data[position + 4 : position + 8]
        if found == kind:
            return data[position + 8 : position + 8 + length]
        if found == b"IDAT":
            return None
        position += 12 + length
    return None


# sBIT's length for each PNG colour type of 16-bit samples: a byte per channel, the colour ones
# first, the alpha last
_SBIT_LENGTHS = {0: 1, 2: 3, 4: 2, 6: 4}


def _png_bits(data: bytes) -> tuple[int, int]:
    """Significant bits of a 16-bit PNG's colour channels (the largest of theirs) and of its alpha,
    as its sBIT chunk states them; 16 for each where the file is no such PNG or its sBIT is absent
    or malformed (libpng ignores one then)."""
    colour = data[25] if _format_of(data) == "PNG" and data[24] == 16 else -1  # IHDR's bit depth, colour type
    sbit = _png_chunk(data, b"sBIT") if colour in _SBIT_LENGTHS else None
    if sbit is None or len(sbit) != _SBIT_LENGTHS[colour] or not all(1 <= bits <= 16 for bits in sbit):
        return 16, 16
    alpha = colour in (4, 6)
    return max(sbit[: len(sbit) - alpha]), sbit[-1] if alpha else 16


def _png_white(samples: np.ndarray, bits: int) -> int:
    """The value of white of 16-bit PNG samples whose sBIT states ``bits``: 2^bits - 1 where they
    all fit in those bits (a 12-bit camera's frame stored as it is, as cv2.imwrite writes one), else
    65535: the PNG spec has writers scale samples up to 16 bits, sBIT then saying how many of the
    high bits are the original's, and such a file is read as one without sBIT. A dark image scaled
    up fits in the bits too, but its samples are all values a scaling makes (`_scaled_up`), which
    a frame stored as it is, noisy, is not."""
    white = 2**bits - 1
    unscaled = bits < 16 and int(samples.max()) <= white and not _scaled_up(samples, bits)
    return white if unscaled else 65535


def _scaled_up(samples: np.ndarray, bits: int) -> bool:
    """Whether every 16-bit sample is one that the PNG spec's scalings of ``bits``-bit values make:
    a left shift (the low 16 - bits bits 0; bit replication of a value below 2^(2 bits - 16) is
    the same), or its linear one, floor(s × 65535 / (2^bits - 1) + 0.5)."""
    if not np.any(samples & ((1 << (16 - bits)) - 1)):
        return True
    white = 2**bits - 1
    original = np.floor(samples * (white / 65535) + 0.5)
    return bool(np.array_equal(np.floor(original * (65535 / white) + 0.5), samples))


def _png_scaled(image: np.ndarray, data: bytes) -> np.ndarray:
    """A 16-bit PNG's colour samples on 0..255 by their sBIT white (`_png_white`), as a PNM's by
    its maxval; ``image`` itself where that white is 65535 (then rounded as round(v / 257))."""
    white = _png_white(image, _png_bits(data)[0])
    return image if white == 65535 else _by_maxval(image, white)


def _png_key(data: bytes) -> tuple[int, ...] | None:
    """The tRNS colour key of a 16-bit gray or RGB PNG, or of a 1-, 2- or 4-bit gray one, as (R,
    G, B) in the units OpenCV decodes it to (16-bit values; a low-bit gray sample scaled to 8 bits
    as libpng expands it: 2-bit 1 is 85), else None. Read from the file: Pillow keeps a 2- or 4-bit
    key at the file's depth while it scales the samples to 8 bits, so its convert("RGBA") matched
    no pixel."""
    depth, colour = data[24], data[25]  # IHDR bit depth, colour type
    if _format_of(data) != "PNG" or not ((depth == 16 and colour in (0, 2)) or (depth in (1, 2, 4) and colour == 0)):
        return None
    key = _png_chunk(data, b"tRNS")
    if key is None or len(key) != (2 if colour == 0 else 6):
        return None
    values = tuple(int.from_bytes(key[i : i + 2]) for i in range(0, len(key), 2))
    scale = 255 // (2**depth - 1) if depth < 8 else 1
    return tuple(value * scale for value in values) * (3 if colour == 0 else 1)


def _decode_keyed(data: bytes, key: tuple[int, ...]) -> np.ndarray:
    """(H, W, 3) uint8 of a PNG with colour key ``key`` (`_png_key`): decoded by OpenCV (EXIF
    orientation applied, 16 bits kept) and scaled to 8 bits as an opaque one is, the pixels equal
    to the key white. Not Pillow's convert("RGBA"): it clips 16-bit gray to 255 and compares RGB
    with the key cut to 8 bits, so the pixels near the key's colour turn white too."""
    with quiet_opencv:
        image = cv2.imdecode(_opencv_buffer(data), _RGB | cv2.IMREAD_ANYDEPTH)
    if image is None:
        raise _corrupt(data)
    keyed = np.all(image == np.array(key, dtype=image.dtype), axis=2)
    rgb = _to_uint8(_png_scaled(image, data), data)
    rgb[keyed] = 255
    return rgb


# Pillow's image transpose for each EXIF orientation (2 to 8; 1 is upright), as ImageOps.exif_transpose
_EXIF_TRANSPOSES = {
    2: Image.Transpose.FLIP_LEFT_RIGHT,
    3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM,
    5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270,
    7: Image.Transpose.TRANSVERSE,
    8: Image.Transpose.ROTATE_90,
}


def _decode_alpha16(header: Image.Image, data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 of a 16-bit PNG with an alpha channel (gray or RGB): composited over white at
    16 bits, then rounded to 8 as an opaque one is (round(v / 257), or by the whites its sBIT
    states: `_png_white`, the alpha's own); EXIF orientation applied. Pillow opens it as 8-bit
    RGBA of each sample's high byte (v // 256, and the alpha cut too)."""
    with quiet_opencv:
        stored = cv2.imdecode(_opencv_buffer(data), cv2.IMREAD_UNCHANGED)  # BGRA as stored: no orientation
    if stored is None or stored.dtype != np.uint16 or stored.shape[2:] != (4,):
        raise _corrupt(data)
    colour_bits, alpha_bits = _png_bits(data)
    white, opaque = _png_white(stored[..., :3], colour_bits), _png_white(stored[..., 3], alpha_bits)
    colour, alpha = stored[..., 2::-1].astype(np.float64), stored[..., 3:].astype(np.float64) / opaque
    over_white = white - (white - colour) * alpha
    rgb = Image.fromarray(np.floor(over_white / (white / 255) + 0.5).astype(np.uint8))
    orientation = header.getexif().get(ExifTags.Base.Orientation, 1)
    return np.asarray(rgb.transpose(_EXIF_TRANSPOSES[orientation]) if orientation in _EXIF_TRANSPOSES else rgb)


# Held while Pillow decodes with its limit lowered to max_pixels (`_pillow_limited`): the limit is
# Pillow's module-wide setting, which two threads must not set and restore across each other.
_PILLOW_LIMIT = threading.Lock()


@contextlib.contextmanager
def _pillow_limited(max_pixels: int) -> Iterator[None]:
    """Pillow's own size checks refuse above ``max_pixels`` while it decodes: they are what
    checks the images held by a format whose header mfsgen does not read (ICNS: a PNG inside,
    whose size no header before the decode states; a 300 KB ICNS of one 1024 x 1024 icon held a
    9000 x 9000 PNG, 370 MB to decode)."""
    with _PILLOW_LIMIT, warnings.catch_warnings():
        warnings.simplefilter("error", Image.DecompressionBombWarning)
        previous, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, max_pixels
        try:
            yield
        finally:
            Image.MAX_IMAGE_PIXELS = previous


def _decode_with_pillow(header: Image.Image, data: bytes, max_pixels: int) -> np.ndarray:
    """(H, W, 3) uint8 of an image `_pillow_decodes`: EXIF orientation applied, transparency over white."""
    key = _png_key(data)
    if key is not None:
        return _decode_keyed(data, key)
    if _format_of(data) == "PNG" and data[24] == 16 and data[25] in (4, 6):  # IHDR: 16-bit gray or RGB with alpha
        return _decode_alpha16(header, data)
    # Pillow applies every other kind of transparency in convert("RGBA") (OpenCV drops a gray
    # colour key).
    # Only a format whose header mfsgen does not read may decode more pixels than were checked
    # (`_native_size` reads an ICO's images): the others skip the lock, which serialised the
    # depth pass's prefetch threads on every transparent PNG.
    kind = _format_of(data)
    limited = _pillow_limited(max_pixels) if kind is None else contextlib.nullcontext()
    try:
        with limited:
            if getattr(header, "default_image", False):
                # an APNG whose IDAT image is no frame of its animation (a still for viewers
                # without APNG): the first frame, which browsers show and OpenCV reads from an
                # opaque APNG
                header.seek(1)
            rgba = np.asarray(ImageOps.exif_transpose(header).convert("RGBA"))
    except (Image.DecompressionBombWarning, Image.DecompressionBombError) as error:
        found = _BOMB_PIXELS.search(str(error))
        stated = f"{int(found[1]) / 1e6:.1f} Mpx" if found else "more pixels"
        raise SampleError("decode.too_many_pixels", f"an image it holds is {stated}, {_above(max_pixels)}") from error
    except (OSError, ValueError, SyntaxError, EOFError) as error:
        premultiplied = _premultiplied_planes(data)
        if premultiplied is None:
            raise _corrupt(data) from error
        return premultiplied
    if kind == "BMP" and not rgba[..., 3].any():
        # a 32-bit BMP whose header declares an alpha mask over bytes that are all 0 (writers that
        # leave the fourth byte unset): Windows and browsers show it opaque, not blank
        return np.ascontiguousarray(rgba[..., :3])
    return composite_over_white(rgba)


def _premultiplied_planes(data: bytes) -> np.ndarray | None:
    """(H, W, 3) uint8 of an 8-bit RGBA TIFF of separate planes with premultiplied alpha, which
    Pillow does not read ("unknown raw mode"): OpenCV's stored samples (the TIFF's Orientation
    applied, even unchanged) over white, c + 255 - a (a premultiplied colour already holds its
    alpha); None for any other file."""
    tags = _tiff_tags(data)
    if (
        _format_of(data) != "TIFF"
        or tuple(tags.get(tag) for tag in (_PLANAR, _SAMPLES, _BITS, _EXTRA_SAMPLES)) != _PREMULTIPLIED_PLANES
    ):
        return None
    with quiet_opencv:
        bgra = cv2.imdecode(_opencv_buffer(data), cv2.IMREAD_UNCHANGED)
    if bgra is None or bgra.dtype != np.uint8 or bgra.shape[2:] != (4,):
        return None
    transparency = cv2.bitwise_not(bgra[..., 3])
    return cv2.add(cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGB), cv2.merge([transparency] * 3))  # saturating


def composite_over_white(rgba: np.ndarray) -> np.ndarray:
    """Composite straight (not premultiplied) alpha over white, rounded to nearest.

    rgba: (H, W, 4) uint8. Returns (H, W, 3) uint8 = round((c a + 255 (255 - a)) / 255), which is
    255 - round((255 - c) a / 255): three uint8 passes in OpenCV, 9x faster than float32 numpy on a
    13 Mpx PNG, and the same bytes for every (c, a) (tests/images/test_decode_integrity.py checks all 65,536).
    """
    rgb = cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB)
    alpha = rgba[..., 3]
    if alpha.min() == 255:  # an alpha channel that makes nothing transparent (common in PNGs)
        return rgb
    cv2.bitwise_not(rgb, dst=rgb)
    cv2.multiply(rgb, cv2.merge([alpha, alpha, alpha]), dst=rgb, scale=1 / 255)
    return cv2.bitwise_not(rgb, dst=rgb)


def _to_uint8(image: np.ndarray, data: bytes) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if image.dtype in (np.float32, np.float64):
        return (np.clip(np.nan_to_num(image), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    # a TIFF described from its header: OpenCV's colour read made a 1-channel int16 one 3 channels
    raise _tiff_unsupported(data) or _unsupported(data, image)
