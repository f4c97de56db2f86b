"""Bad-input corpus of issue 11: transparency (#5), pixel limit and reason codes (#7)."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from mfsgen.common import storage
from mfsgen.common.failures import SampleError
from mfsgen.images.decode import DEFAULT_MAX_PIXELS, composite_over_white, decode_image, read_image_bytes
from mfsgen.images.resize import target_size

RED = (255, 0, 0)
WHITE = (255, 255, 255)


def _half_transparent_rgba() -> Image.Image:
    """30x20 red; the left 10 columns fully transparent."""
    rgba = np.zeros((20, 30, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[:, 10:, 3] = 255
    return Image.fromarray(rgba, "RGBA")


def _palette_with_trns(fmt: str) -> bytes:
    """A palette image (index 0 black and transparent via tRNS/GIF transparency, index 1 red)."""
    image = Image.new("P", (30, 20), 1)
    image.putpalette([0, 0, 0, 255, 0, 0] + [0] * 762)
    image.paste(0, (0, 0, 10, 20))
    buffer = io.BytesIO()
    image.save(buffer, fmt, transparency=0)
    return buffer.getvalue()


def _saved(image: Image.Image, fmt: str, **options) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **options)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "data",
    [
        _saved(_half_transparent_rgba(), "WEBP", lossless=True),
        _saved(_half_transparent_rgba(), "TIFF"),
        _palette_with_trns("PNG"),
        _palette_with_trns("GIF"),
        _saved(Image.new("RGB", (30, 20), RED).crop((0, 0, 30, 20)), "PNG"),  # control: no alpha
    ],
    ids=["rgba-webp", "rgba-tiff", "palette-png-trns", "gif-transparency", "opaque-png"],
)
def test_transparency_of_every_format_is_composited_over_white(data):
    rgb = decode_image(data)
    assert rgb.shape == (20, 30, 3)
    assert tuple(rgb[5, 20]) == RED
    opaque = Image.open(io.BytesIO(data)).mode == "RGB"
    assert tuple(rgb[5, 2]) == (RED if opaque else WHITE)


def test_compositing_over_white_rounds_every_colour_and_alpha_exactly():
    colour, alpha = np.meshgrid(np.arange(256), np.arange(256))
    rgba = np.stack([colour, 255 - colour, colour // 2, alpha], axis=-1).astype(np.uint8)
    # round(v / 255) for integers v >= 0 is (v + 127) // 255: halves cannot occur (255 is odd)
    expected = (rgba[..., :3].astype(np.int64) * alpha[..., None] + 255 * (255 - alpha[..., None]) + 127) // 255
    assert np.array_equal(composite_over_white(rgba), expected)
    opaque = rgba.copy()
    opaque[..., 3] = 255
    assert np.array_equal(composite_over_white(opaque), rgba[..., :3])


def test_transparent_images_keep_their_exif_orientation():
    image = _half_transparent_rgba()
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90° clockwise to display
    rgb = decode_image(_saved(image, "WEBP", lossless=True, exif=exif.tobytes()))
    assert rgb.shape == (30, 20, 3)
    assert tuple(rgb[2, 5]) == WHITE and tuple(rgb[25, 5]) == RED


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR claims width x height RGB, followed by a little pixel data."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000))


@pytest.mark.parametrize(("side", "says"), [(10000, "10000x10000"), (30000, "30000x30000 is 900.0 Mpx"), (40000, "40000x40000")])
def test_pixel_limit_is_checked_from_the_header_before_decoding(side, says):
    # The pixel data is a few bytes: decoding would fail as truncated, so the header decided.
    with pytest.raises(SampleError) as caught:
        decode_image(_png_header_only(side, side))
    assert caught.value.code == "decode.too_many_pixels"
    assert says in caught.value.detail and "\n" not in caught.value.detail
    assert side * side > DEFAULT_MAX_PIXELS


def test_pixel_limit_is_a_parameter():
    _, png = cv2.imencode(".png", np.zeros((100, 120, 3), np.uint8))
    assert decode_image(png.tobytes(), max_pixels=12000).shape == (100, 120, 3)
    with pytest.raises(SampleError, match="120x100") as caught:
        decode_image(png.tobytes(), max_pixels=11999)
    assert caught.value.code == "decode.too_many_pixels"


def test_images_stage_errors_have_stable_codes(tmp_path):
    _, jpeg = cv2.imencode(".jpg", np.zeros((40, 40, 3), np.uint8))
    cases = {
        b"": ("decode.empty", "empty file"),
        jpeg.tobytes()[:200]: ("decode.truncated", "corrupt or truncated JPEG file"),
        b"<html>404</html>": ("decode.not_an_image", "not an image (unknown format, starts with 3c68746d6c3e3430)"),
    }
    for data, (code, detail) in cases.items():
        with pytest.raises(SampleError) as caught:
            decode_image(data)
        assert (caught.value.code, caught.value.detail) == (code, detail)
    for size, code in [((10, 400), "resize.too_small"), ((4000, 100), "resize.aspect_ratio")]:
        with pytest.raises(SampleError) as caught:
            target_size(*size, (608, 320), 1280)
        assert caught.value.code == code
    with pytest.raises(SampleError) as caught:
        read_image_bytes(tmp_path / "gone.jpg", storage.DEFAULT)
    assert caught.value.code == "read.missing"
    with pytest.raises(SampleError) as caught:
        read_image_bytes(tmp_path, storage.DEFAULT)
    assert caught.value.code == "read.error"


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


@pytest.mark.parametrize("channels", [1, 3], ids=["gray16", "rgb16"])
@pytest.mark.parametrize("orientation", [1, 6])
def test_a_16_bit_png_colour_key_is_white_and_the_rest_scaled_not_clipped(channels, orientation):
    # every 16-bit value once (256 x 256); the key 25700 (8 bits: 100) is one of them
    values = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    key = 25700
    _, encoded = cv2.imencode(".png", np.dstack([values] * channels))
    exif = Image.Exif()
    exif[0x0112] = orientation
    trns = struct.pack(">H", key) * channels
    # tRNS (and eXIf) right after the 33 bytes of signature and IHDR, before the pixels
    data = (
        encoded.tobytes()[:33]
        + _png_chunk(b"eXIf", exif.tobytes().removeprefix(b"Exif\x00\x00"))
        + _png_chunk(b"tRNS", trns)
        + encoded.tobytes()[33:]
    )
    rgb = decode_image(data)
    shown = values if orientation == 1 else np.rot90(values, -1)  # 6: turned 90° clockwise
    expected = np.where(shown == key, 255, (shown.astype(np.uint32) + 128) // 257)
    assert rgb.shape == (256, 256, 3)
    assert np.array_equal(rgb, np.dstack([expected] * 3))
