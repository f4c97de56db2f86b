"""`images.max_pixels` holds whatever Pillow's header parse says (issue 23): the size comes from
the format's own header, an unreadable one is refused, and OpenCV's own limit is set."""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from mfsgen.common.constants import MAX_PIXELS_LIMIT
from mfsgen.common.failures import SampleError
from mfsgen.images import decode as decode_module
from mfsgen.images.decode import _header, decode_image, pixel_size


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def ztxt_bomb(width: int = 12000, height: int = 12000, text_bytes: int = 2 << 20) -> bytes:
    """A PNG whose IHDR says width x height, with a zTXt chunk that inflates to `text_bytes` before
    its (tiny) pixel data: Pillow gives up reading the header ("Decompressed data too large")."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    ztxt = b"Comment\0\0" + zlib.compress(b"A" * text_bytes, 9)
    idat = _chunk(b"IDAT", zlib.compress(b"\0" * 100))
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"zTXt", ztxt) + idat + _chunk(b"IEND", b"")


@pytest.fixture
def no_pixel_decoding(monkeypatch):
    """Fail the test if OpenCV or Pillow is asked to decode pixels."""

    def refuse(*args, **kwargs):
        raise AssertionError("pixels were decoded")

    monkeypatch.setattr(decode_module.cv2, "imdecode", refuse)
    monkeypatch.setattr(decode_module, "_decode_with_pillow", refuse)


def test_a_ztxt_bomb_is_refused_from_its_ihdr_without_decoding(no_pixel_decoding):
    data = ztxt_bomb()
    assert len(data) < 20_000 and _header(data, 64_000_000) is None  # Pillow cannot size it
    with pytest.raises(SampleError) as caught:
        decode_image(data)
    assert caught.value.code == "decode.too_many_pixels" and "12000x12000" in caught.value.detail


def test_a_small_image_with_a_ztxt_bomb_still_decodes():
    data = ztxt_bomb(40, 30)
    raw = b"".join(b"\0" + bytes(range(120)) for _ in range(30))
    data = data.replace(_chunk(b"IDAT", zlib.compress(b"\0" * 100)), _chunk(b"IDAT", zlib.compress(raw)))
    assert decode_image(data).shape == (30, 40, 3)


def test_an_image_whose_size_cannot_be_read_is_refused(no_pixel_decoding):
    _, png = cv2.imencode(".png", np.zeros((20, 30, 3), np.uint8))
    broken = png.tobytes().replace(b"IHDR", b"IHDX", 1)
    with pytest.raises(SampleError) as caught:
        decode_image(broken)
    assert caught.value.code == "decode.truncated" and "size cannot be read" in caught.value.detail
    with pytest.raises(SampleError) as caught:
        decode_image(b"\xff\xd8\xff\xe0" + b"\0" * 40)  # a JPEG cut before its frame header
    assert caught.value.code == "decode.truncated"


def _pillow(image: Image.Image, fmt: str, **options) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **options)
    return buffer.getvalue()


def _cases() -> dict[str, bytes]:
    rgb = Image.fromarray(np.random.default_rng(0).integers(0, 255, (23, 37, 3), dtype=np.uint8))
    rgba = rgb.convert("RGBA")
    cases = {
        "png": _pillow(rgb, "PNG"),
        "png-palette": _pillow(rgb.convert("P"), "PNG"),
        "jpeg": _pillow(rgb, "JPEG"),
        "jpeg-progressive": _pillow(rgb, "JPEG", progressive=True),
        "gif": _pillow(rgb, "GIF"),
        "bmp": _pillow(rgb, "BMP"),
        "webp-lossy": _pillow(rgb, "WEBP"),
        "webp-lossless": _pillow(rgb, "WEBP", lossless=True),
        "webp-alpha": _pillow(rgba, "WEBP"),
        "tiff": _pillow(rgb, "TIFF"),
        "ppm": _pillow(rgb, "PPM"),
        "pgm": _pillow(rgb.convert("L"), "PPM"),
        "pgm-comment": b"P5\n# a comment\n37 23\n255\n" + bytes(37 * 23),
    }
    for name, ext, image in [
        ("tiff-float", ".tiff", np.random.default_rng(1).random((23, 37, 3), dtype=np.float32)),
        ("bmp-opencv", ".bmp", np.zeros((23, 37, 3), np.uint8)),
        ("tiff-opencv-16bit", ".tiff", np.zeros((23, 37, 3), np.uint16)),
    ]:
        cases[name] = cv2.imencode(ext, image)[1].tobytes()
    cases["tiff-big-endian"] = _big_endian_gray_tiff(37, 23)
    return cases


def _big_endian_gray_tiff(width: int, height: int) -> bytes:
    """A minimal Motorola-order (MM) 8-bit gray TIFF, LONG-typed sides (Pillow writes only II)."""
    tags = [(256, 4, width), (257, 4, height), (258, 3, 8), (259, 3, 1), (262, 3, 1), (273, 4, 0), (277, 3, 1)]
    tags += [(278, 4, height), (279, 4, width * height)]
    pixels_at = 8 + 2 + 12 * len(tags) + 4
    ifd = struct.pack(">H", len(tags))
    for tag, kind, value in tags:
        value = pixels_at if tag == 273 else value
        ifd += struct.pack(">HHI", tag, kind, 1) + (struct.pack(">HH", value, 0) if kind == 3 else struct.pack(">I", value))
    return b"MM\x00*" + struct.pack(">I", 8) + ifd + b"\0\0\0\0" + bytes(width * height)


@pytest.mark.parametrize(("name", "data"), list(_cases().items()), ids=list(_cases()))
def test_the_format_header_gives_the_size_decoding_gives(name, data):
    assert decode_module._native_size(data, decode_module._format_of(data)) == (37, 23), name
    assert pixel_size(data, _header(data, 64_000_000)) == (37, 23)
    assert decode_image(data).shape == (23, 37, 3)


def test_max_pixels_is_bounded_by_the_opencv_limit():
    from mfsgen.common.settings import SettingsError, build
    from mfsgen.images.step import ImageSettings

    assert build(ImageSettings, {"max_pixels": MAX_PIXELS_LIMIT}, "images").max_pixels == MAX_PIXELS_LIMIT
    with pytest.raises(SettingsError, match="images.max_pixels"):
        build(ImageSettings, {"max_pixels": MAX_PIXELS_LIMIT + 1}, "images")


def test_opencv_refuses_beyond_the_limit_from_its_own_header():
    """A fresh process (OpenCV reads OPENCV_IO_MAX_IMAGE_PIXELS once, when it loads)."""
    side = 20000  # 400 Mpx: above MAX_PIXELS_LIMIT, below OpenCV's default 2^30
    assert side * side > MAX_PIXELS_LIMIT
    script = (
        "import sys, numpy, mfsgen.images.decode, cv2\n"
        "data = numpy.frombuffer(sys.stdin.buffer.read(), numpy.uint8)\n"
        "try:\n    cv2.imdecode(data, cv2.IMREAD_COLOR)\nexcept cv2.error as error:\n    print(error)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    done = subprocess.run(
        [sys.executable, "-c", script], input=ztxt_bomb(side, side, 10), capture_output=True, timeout=120, env=env
    )
    assert "CV_IO_MAX_IMAGE_PIXELS" in done.stdout.decode(), done.stderr.decode()[-2000:]
