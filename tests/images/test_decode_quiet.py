"""Decoding prints nothing of its C libraries' on the terminal for a PNG whose metadata chunks are
malformed (libpng's warnings), and libpng's error once for a corrupt one; the chunks dropped to
that end give OpenCV the same pixels, for every PNG colour type, bit depth and interlacing."""

from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import ImageCms

from mfsgen.common.failures import SampleError
from mfsgen.images.decode import decode_image, png_without_metadata

SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour types: gray, RGB, palette, gray + alpha, RGBA; their channels and bit depths.
CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
# Adam7's passes: first column and row, column and row steps.
ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _scanlines(samples: np.ndarray, depth: int) -> bytes:
    """Filter-type-0 scanlines of (H, W, C) samples below 2**depth, packed at ``depth`` bits."""
    rows = samples.reshape(samples.shape[0], -1)
    if depth == 16:
        packed = rows.astype(">u2").view(np.uint8).reshape(rows.shape[0], -1)
    else:
        per_byte = 8 // depth
        padded = np.zeros((rows.shape[0], -(-rows.shape[1] // per_byte) * per_byte), np.uint8)
        padded[:, : rows.shape[1]] = rows
        shifts = np.arange(per_byte - 1, -1, -1, dtype=np.uint8) * depth
        packed = np.bitwise_or.reduce(padded.reshape(rows.shape[0], -1, per_byte) << shifts, axis=2).astype(np.uint8)
    return b"".join(b"\0" + row.tobytes() for row in packed)


def _entries(depth: int) -> int:
    """The palette entries of the test's palette images: at most 16, and what the depth indexes."""
    return min(16, 2**depth)


def encode_png(samples: np.ndarray, colour: int, depth: int, interlaced: bool, before: bytes = b"", after: bytes = b"") -> bytes:
    """A PNG of (H, W, C) ``samples`` (palette indices for colour type 3, with `_entries` colours),
    ``before`` its palette and ``after`` its pixels (chunks), several IDAT chunks."""
    height, width = samples.shape[:2]
    passes = [samples[y::dy, x::dx] for x, y, dx, dy in ADAM7] if interlaced else [samples]
    stream = zlib.compress(b"".join(_scanlines(part, depth) for part in passes if part.size))
    palette = chunk(b"PLTE", bytes(range(3 * _entries(depth)))) if colour == 3 else b""
    idat = b"".join(chunk(b"IDAT", stream[i : i + 64]) for i in range(0, len(stream), 64))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, int(interlaced))
    return SIGNATURE + chunk(b"IHDR", ihdr) + before + palette + idat + after + chunk(b"IEND", b"")


def _metadata(colour: int, depth: int) -> tuple[bytes, bytes, bytes]:
    """Well-formed metadata chunks that libpng reads and stores (so would apply if OpenCV asked):
    before the palette, between it and the pixels, after them."""
    gray_or_rgb = 1 if colour in (0, 4) else 3
    bkgd = b"\x01" if colour == 3 else b"\x00\x01" * gray_or_rgb  # a palette index, else 16-bit samples
    # an ICC profile for RGB images; gray ones say sRGB (an RGB profile is not allowed on them)
    srgb_profile = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    colour_space = chunk(b"sRGB", b"\x01") if gray_or_rgb == 1 else chunk(b"iCCP", b"sRGB\0\0" + zlib.compress(srgb_profile))
    before = b"".join(
        [
            chunk(b"gAMA", struct.pack(">I", 20000)),  # gamma 0.2: far from any display's
            chunk(b"cHRM", struct.pack(">8I", 31270, 32900, 64000, 33000, 21000, 71000, 15000, 6000)),
            chunk(b"sBIT", bytes([max(1, min(depth, 8) - 1)] * (CHANNELS[colour] if colour != 3 else 3))),
            colour_space,
            chunk(b"cICP", b"\x01\x0d\x00\x01"),
            chunk(b"mDCV", struct.pack(">8HII", 35400, 14600, 8500, 39850, 6550, 2300, 15635, 16450, 10000000, 1)),
            chunk(b"cLLI", struct.pack(">II", 10000000, 4000000)),
        ]
    )
    between = chunk(b"bKGD", bkgd)
    between += chunk(b"hIST", b"\x00\x01" * _entries(depth)) if colour == 3 else b""
    between += chunk(b"pHYs", struct.pack(">IIB", 2835, 2835, 1)) + chunk(b"tEXt", b"Comment\0made for a test")
    between += chunk(b"sPLT", b"six\0\x08" + bytes(range(6)) * 6) + chunk(b"oFFs", struct.pack(">iiB", 3, 4, 0))
    between += chunk(b"sCAL", b"\x011.5\x002.5")
    between += chunk(b"pCAL", b"height\0" + struct.pack(">iiBB", 0, 100, 0, 2) + b"m\0" + b"0\x001")
    after = chunk(b"tIME", struct.pack(">HBBBBB", 2024, 5, 6, 7, 8, 9)) + chunk(b"zTXt", b"Title\0\0" + zlib.compress(b"x" * 40))
    after += chunk(b"iTXt", b"Author\0\0\0en\0Autor\0someone")
    return before, between, after


def _samples(colour: int, depth: int) -> np.ndarray:
    """(23, 37, C) samples that take every value of the depth (palette: every entry's index)."""
    top = _entries(depth) if colour == 3 else 2**depth
    values = np.arange(23 * 37 * CHANNELS[colour], dtype=np.uint32) * 7919 % top
    return values.reshape(23, 37, CHANNELS[colour]).astype(np.uint16 if depth == 16 else np.uint8)


CASES = [(colour, depth, interlaced) for colour, depths in DEPTHS.items() for depth in depths for interlaced in (False, True)]


@pytest.mark.parametrize(("colour", "depth", "interlaced"), CASES)
def test_dropping_metadata_chunks_gives_opencv_the_same_pixels(colour, depth, interlaced):
    samples = _samples(colour, depth)
    plain = encode_png(samples, colour, depth, interlaced)
    before, between, after = _metadata(colour, depth)
    full = _with_between(encode_png(samples, colour, depth, interlaced, before, after), between)
    assert png_without_metadata(full) == plain  # exactly these chunks dropped, the rest in order
    for flags in (cv2.IMREAD_COLOR_RGB | cv2.IMREAD_ANYDEPTH, cv2.IMREAD_UNCHANGED, cv2.IMREAD_COLOR):
        decoded = cv2.imdecode(np.frombuffer(full, np.uint8), flags)
        assert decoded is not None
        assert np.array_equal(decoded, cv2.imdecode(np.frombuffer(plain, np.uint8), flags))


def _with_between(png: bytes, chunks: bytes) -> bytes:
    """``png`` with ``chunks`` just before its first IDAT chunk (after the palette)."""
    first = png.index(b"IDAT") - 4
    return png[:first] + chunks + png[first:]


def _rgb_png(before: bytes = b"", after: bytes = b"") -> bytes:
    """A 37 x 23 8-bit RGB PNG with ``before`` and ``after`` its pixels (chunks)."""
    return encode_png(_samples(2, 8), 2, 8, False, before, after)


def _bad_crc(kind: bytes, body: bytes) -> bytes:
    good = chunk(kind, body)
    return good[:-1] + bytes([good[-1] ^ 1])


# Metadata chunks libpng warns about, one line each: what it prints.
MALFORMED = {
    "iCCP: too short": chunk(b"iCCP", b"x\0\0" + zlib.compress(b"abc")),
    "sRGB: invalid": chunk(b"sRGB", b"\x07"),
    "tEXt: CRC error": _bad_crc(b"tEXt", b"Comment\0hello"),
}


@pytest.mark.parametrize("where", ["before", "after"])
def test_malformed_metadata_chunks_print_nothing_and_keep_the_pixels(capfd, where):
    chunks = b"".join(MALFORMED.values())
    noisy = _rgb_png(before=chunks) if where == "before" else _rgb_png(after=chunks + chunk(b"tIME", bytes(7)))
    expected = decode_image(_rgb_png())
    capfd.readouterr()
    assert np.array_equal(decode_image(noisy), expected)
    assert capfd.readouterr().err == ""


def test_a_png_s_exif_orientation_is_kept(capfd):
    exif = b"MM\0*\0\0\0\x08\0\x01" + struct.pack(">HHIHH", 0x0112, 3, 1, 6, 0) + b"\0\0\0\0"  # orientation 6
    image = decode_image(_rgb_png(before=chunk(b"eXIf", exif) + MALFORMED["iCCP: too short"]))
    assert image.shape == (37, 23, 3)  # rotated 90 degrees: 23 wide, 37 high
    assert capfd.readouterr().err == ""


def test_a_corrupt_png_prints_libpng_s_error_once(capfd):
    png = _rgb_png()
    last = png.rindex(b"IDAT") - 4
    body = bytearray(png[last + 8 : last + 8 + int.from_bytes(png[last : last + 4])])
    body[-1] ^= 0xFF  # the zlib stream's last byte: its checksum fails
    corrupt = png[:last] + chunk(b"IDAT", bytes(body)) + png[last + 12 + len(body) :]
    with pytest.raises(SampleError) as caught:
        decode_image(corrupt)
    assert caught.value.code == "decode.truncated"
    assert capfd.readouterr().err.count("libpng error") == 1


def test_a_png_without_metadata_or_cut_short_is_passed_on_uncopied():
    png = _rgb_png(before=chunk(b"vpAg", bytes(9)))  # an unknown chunk is kept
    assert png_without_metadata(png) is png
    cut = _rgb_png(before=MALFORMED["sRGB: invalid"])[:-20]  # a chunk runs past the end
    assert png_without_metadata(cut) is cut
    jpeg = b"\xff\xd8\xff\xe0" + bytes(20)
    assert png_without_metadata(jpeg) is jpeg


def test_a_png_whose_metadata_opencv_alone_refuses_decodes():
    # OpenCV's chunk reader refuses a bKGD of other than 1, 2 or 6 bytes; libpng only warns
    png = _rgb_png(before=chunk(b"bKGD", bytes(4)))
    assert np.array_equal(decode_image(png), decode_image(_rgb_png()))
