"""Real-world variants of the formats the images step reads: each decodes to what a viewer shows
(upright, 8-bit RGB, colours on their full range) or is refused as a valid file mfsgen does not
read (``decode.unsupported``, naming what), never to wrong pixels or a "truncated" row."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image, features

from mfsgen.common.failures import SampleError
from mfsgen.images.decode import decode_image

RNG = np.random.default_rng(7)
# 40x24 RGB noise with a red block top-left: a rotation or a flip moves it
PIXELS = RNG.integers(0, 256, (24, 40, 3), dtype=np.uint8)
PIXELS[:6, :10] = (255, 0, 0)


def _saved(image: Image.Image, fmt: str, **options) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, fmt, **options)
    return buffer.getvalue()


def _refused(data: bytes) -> SampleError:
    with pytest.raises(SampleError) as caught:
        decode_image(data)
    return caught.value


@pytest.mark.parametrize(
    ("header", "maxval"),
    [(b"P5\n40 24\n4095\n", 4095), (b"P5 40 24 100 ", 100), (b"P5\n# a comment\n40 24\n# another\n1023\n", 1023)],
    ids=["12-bit", "maxval-100", "comments"],
)
def test_a_pnm_is_scaled_by_its_maxval(header, maxval):
    """Netpbm: a sample is value / maxval. OpenCV returns the stored values: a 12-bit camera's PGM
    came out nearly black."""
    gray = RNG.integers(0, maxval + 1, (24, 40))
    gray[0, 0] = maxval
    data = header + gray.astype(">u2" if maxval > 255 else np.uint8).tobytes()
    rgb = decode_image(data)
    expected = np.floor(gray * 255 / maxval + 0.5).astype(np.uint8)  # rounded half up
    assert rgb.shape == (24, 40, 3) and tuple(rgb[0, 0]) == (255, 255, 255)
    assert np.array_equal(rgb, np.dstack([expected] * 3))


def test_an_ascii_ppm_is_scaled_by_its_maxval():
    values = RNG.integers(0, 1024, (24, 40, 3))
    data = b"P3\n40 24\n1023\n" + " ".join(map(str, values.ravel())).encode() + b"\n"
    assert np.array_equal(decode_image(data), np.floor(values * 255 / 1023 + 0.5).astype(np.uint8))


@pytest.mark.parametrize("maxval", [1, 15, 100, 200, 254])
@pytest.mark.parametrize("channels", [1, 3])
def test_a_plain_pnm_of_a_small_maxval_decodes_as_its_binary_twin(maxval, channels):
    """OpenCV scales a plain (text) PNM of maxval < 255 itself, truncating, and a binary one not:
    a text PGM of maxval 15 came out all but white. Both forms now give the same pixels."""
    values = RNG.integers(0, maxval + 1, (24, 40, channels))
    values[0, 0] = maxval
    header = f"{'P2' if channels == 1 else 'P3'}\n40 24\n{maxval}\n".encode()
    plain = header + " ".join(map(str, values.ravel())).encode() + b"\n"
    binary = f"{'P5' if channels == 1 else 'P6'}\n40 24\n{maxval}\n".encode() + values.astype(np.uint8).tobytes()
    expected = np.floor(values * 255 / maxval + 0.5).astype(np.uint8)
    assert np.array_equal(decode_image(plain), decode_image(binary))
    assert np.array_equal(decode_image(plain), np.broadcast_to(expected, (24, 40, 3)))


@pytest.mark.parametrize("magic", ["P1", "P2", "P3"])
def test_a_plain_pnm_may_end_right_after_its_last_sample(magic):
    """Netpbm needs no whitespace after the last sample; OpenCV read such a file as truncated."""
    samples = {"P1": "0 1 1 0", "P2": "255\n0 50 100 255", "P3": "255\n0 50 100 255 9 8 7 6 5 4 3 2"}[magic]
    data = f"{magic}\n4 1\n{samples}".encode()
    assert np.array_equal(decode_image(data), decode_image(data + b"\n"))


@pytest.mark.parametrize("bits", [8, 16])
def test_pnms_of_full_range_maxval_are_read_as_before(bits):
    maxval = (1 << bits) - 1
    gray = RNG.integers(0, maxval + 1, (24, 40))
    data = f"P5\n40 24\n{maxval}\n".encode() + gray.astype(">u2" if bits == 16 else np.uint8).tobytes()
    expected = gray if bits == 8 else (gray + 128) // 257
    assert np.array_equal(decode_image(data), np.dstack([expected.astype(np.uint8)] * 3))


def _planar_tiff(planes: np.ndarray, photometric: str, alpha: int = 2, **options) -> bytes:
    """alpha: the ExtraSamples value of a 2nd or 4th plane (2 straight, 1 premultiplied)."""
    tifffile = pytest.importorskip("tifffile")  # scikit-image's dependency: writes separate planes
    buffer = io.BytesIO()
    extrasamples = [alpha] if planes.shape[0] in (2, 4) else None
    tifffile.imwrite(buffer, planes, photometric=photometric, planarconfig="separate", extrasamples=extrasamples, **options)
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("planes", "photometric", "what"),
    [
        (np.moveaxis(PIXELS, -1, 0).astype(np.uint16) * 257, "rgb", "3 channels of 16-bit samples"),
        (np.moveaxis(PIXELS, -1, 0).astype(np.float32) / 255, "rgb", "3 channels of 32-bit samples"),
        (np.stack([PIXELS[..., 0], np.full((24, 40), 255, np.uint8)]), "minisblack", "2 channels of 8-bit samples"),
    ],
    ids=["rgb16", "float32", "gray-alpha8"],
)
def test_a_tiff_of_separate_planes_that_decodes_wrong_is_refused(planes, photometric, what):
    """OpenCV decoded a 16-bit RGB TIFF of separate planes to coloured noise, silently."""
    error = _refused(_planar_tiff(planes, photometric))
    assert error.code == "decode.unsupported" and what in error.detail and "PlanarConfiguration 2" in error.detail


def test_an_8_bit_rgb_tiff_of_separate_planes_still_decodes():
    assert np.array_equal(decode_image(_planar_tiff(np.moveaxis(PIXELS, -1, 0).copy(), "rgb")), PIXELS)


@pytest.mark.parametrize("orientation", [1, 6])
def test_an_rgba_tiff_of_separate_planes_with_premultiplied_alpha_decodes_over_white(orientation):
    """Pillow reads no such file ("unknown raw mode"), so it was ``decode.truncated``: now c + 255 - a
    of the stored (premultiplied) samples, upright, as the same pixels stored together decode."""
    alpha = RNG.integers(0, 256, (24, 40), dtype=np.uint8)
    premultiplied = (PIXELS.astype(np.uint16) * alpha[..., None] // 255).astype(np.uint8)
    tag = [(274, 3, 1, orientation, True)]  # Orientation: 6 turns the picture a quarter right
    planes = _planar_tiff(np.concatenate([np.moveaxis(premultiplied, -1, 0), alpha[None]]), "rgb", alpha=1, extratags=tag)
    expected = np.minimum(premultiplied.astype(np.int32) + 255 - alpha[..., None], 255).astype(np.uint8)
    assert np.array_equal(decode_image(planes), expected if orientation == 1 else np.rot90(expected, -1))
    together = io.BytesIO()
    pytest.importorskip("tifffile").imwrite(
        together, np.dstack([premultiplied, alpha]), photometric="rgb", extrasamples=[1], extratags=tag
    )
    stored_together = decode_image(together.getvalue()).astype(int)  # by Pillow, whose unpremultiplying rounds
    assert np.abs(stored_together - decode_image(planes)).max() <= 1


def _jpeg_of_precision(bits: int) -> bytes:
    """A JPEG whose frame header states ``bits``-bit samples (SOF1, extended sequential), as a
    12-bit camera writes; the scan is an 8-bit one (the decode is refused before it)."""
    data = bytearray(_saved(Image.fromarray(PIXELS), "JPEG"))
    sof = data.index(b"\xff\xc0")
    data[sof + 1], data[sof + 4] = 0xC1, bits
    return bytes(data)


def test_a_12_bit_jpeg_is_unsupported_not_truncated():
    error = _refused(_jpeg_of_precision(12))
    assert error.code == "decode.unsupported" and "12-bit samples" in error.detail


@pytest.mark.parametrize(
    "data",
    [b"\xff\x0a\xfa\x7f\x01\x90\x08" + bytes(64), b"\x00\x00\x00\x0cJXL \r\n\x87\n" + bytes(64)],
    ids=["codestream", "container"],
)
def test_a_jpeg_xl_file_is_named_unsupported_not_unknown(data):
    if "JXL" in Image.OPEN:
        pytest.skip("a Pillow plugin reads JPEG XL here")
    error = _refused(data)
    assert error.code == "decode.unsupported" and error.detail.startswith("JPEG XL image")


@pytest.mark.skipif(not features.check("avif"), reason="Pillow reads no AVIF here")
def test_an_avif_keeps_its_orientation():
    """Pillow writes EXIF orientation 6 as the AVIF irot box, which OpenCV ignored (sideways)."""
    exif = Image.Exif()
    exif[0x0112] = 6
    rgb = decode_image(_saved(Image.fromarray(PIXELS), "AVIF", quality=100, exif=exif.tobytes())).astype(int)
    assert rgb.shape == (40, 24, 3)
    red = rgb[1:9, -5:].mean(axis=(0, 1))  # the red block, turned to the top right (lossy: its inside)
    assert red[0] > 200 and red[1] < 60 and red[2] < 60


@pytest.mark.skipif(not features.check("avif"), reason="Pillow reads no AVIF here")
@pytest.mark.parametrize("bits", [10, 12])
def test_a_deep_avif_is_scaled_to_8_bits(bits):
    """OpenCV returned 10- and 12-bit samples unscaled, as if 16-bit: nearly black."""
    options = [cv2.IMWRITE_AVIF_DEPTH, bits, cv2.IMWRITE_AVIF_QUALITY, 100]
    deep = (PIXELS[..., ::-1].astype(np.uint32) * ((1 << bits) - 1) // 255).astype(np.uint16)  # OpenCV writes them as given
    ok, encoded = cv2.imencode(".avif", deep, options)
    if not ok:
        pytest.skip("OpenCV writes no AVIF here")
    # the file's own samples, as OpenCV reads them (BGR, 0 to 2^bits - 1), on 0..255
    stored = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)[..., ::-1] / ((1 << bits) - 1) * 255
    assert stored.max() > 200
    assert np.abs(decode_image(encoded.tobytes()) - stored).max() < 1


def _bmp(bits: int, masks: tuple[int, ...], rows: list[bytes], header: int = 40) -> bytes:
    """A BI_BITFIELDS BMP, rows given top first; ``header`` 40 (masks after it) or 124 (V5)."""
    width, height = 40, len(rows)
    pixels = b"".join(reversed(rows))
    dib = struct.pack("<IiiHHIIiiII", header, width, height, 1, bits, 3, len(pixels), 2835, 2835, 0, 0)
    dib += struct.pack(f"<{len(masks)}I", *masks)
    dib += bytes(header - len(dib)) if header > 40 else b""
    offset = 14 + len(dib)
    return b"BM" + struct.pack("<IHHI", offset + len(pixels), 0, 0, offset) + dib + pixels


def test_a_32_bit_bmp_whose_alpha_is_all_zero_is_opaque():
    """A V5 header declares an alpha mask, the writer left every alpha byte 0: Windows and browsers
    show the picture; composited, it was a blank white image."""
    bgra = np.dstack([PIXELS[..., ::-1], np.zeros((24, 40), np.uint8)])
    masks = (0xFF0000, 0xFF00, 0xFF, 0xFF000000)
    assert np.array_equal(decode_image(_bmp(32, masks, [row.tobytes() for row in bgra], header=124)), PIXELS)
    bgra[:, 20:, 3] = 255  # some alpha: the left half transparent, over white
    expected = PIXELS.copy()
    expected[:, :20] = 255
    assert np.array_equal(decode_image(_bmp(32, masks, [row.tobytes() for row in bgra], header=124)), expected)


@pytest.mark.parametrize(
    ("masks", "green_bits"), [((0x7C00, 0x03E0, 0x001F), 5), ((0xF800, 0x07E0, 0x001F), 6)], ids=["555", "565"]
)
def test_a_16_bit_bmp_spans_the_full_range(masks, green_bits):
    """OpenCV widened 5-bit channels by a shift: white was (248, 248, 248)."""
    levels = np.arange(40) % 32
    green = np.arange(40) % (1 << green_bits)
    value = (levels << (10 if green_bits == 5 else 11)) | (green << 5) | levels
    data = _bmp(16, masks, [value.astype("<u2").tobytes()] * 2)
    rgb = decode_image(data).astype(int)
    expected = np.stack([levels * 255 / 31, green * 255 / ((1 << green_bits) - 1), levels * 255 / 31], axis=-1)
    assert np.abs(rgb - expected).max() < 1  # Pillow's v * 255 // 31: within one level
    assert rgb[0, 31, 0] == rgb[0, 31, 2] == 255


@pytest.mark.parametrize("mode", ["RGB", "RGBA"])
def test_an_apng_whose_still_is_not_a_frame_gives_its_first_frame(mode):
    """The IDAT image of this APNG is a still for viewers without APNG; browsers, and OpenCV for an
    opaque one, show the animation's first frame. With an alpha channel Pillow decoded the still."""
    still, first, second = (Image.fromarray(pixels).convert(mode) for pixels in (255 - PIXELS, PIXELS, PIXELS[::-1].copy()))
    data = _saved(still, "PNG", save_all=True, append_images=[first, second], default_image=True)
    assert np.array_equal(decode_image(data), PIXELS)


def _png(rows: np.ndarray, bits: int, colour: int, extra: bytes = b"") -> bytes:
    """A PNG of ``rows`` ((H, W, samples) integers, or (H, W) packed low-bit gray bytes), colour
    type ``colour``, with ``extra`` chunks (pre-built) before its IDAT."""
    height, width = rows.shape[:2]
    if bits < 8:  # pack the samples of each row
        width = rows.shape[1]
        unpacked = np.unpackbits(rows[..., None].astype(np.uint8), axis=-1)[..., 8 - bits :].reshape(height, -1)
        body = np.packbits(unpacked, axis=-1)
    else:
        body = rows.astype(">u2" if bits == 16 else np.uint8).reshape(height, -1).view(np.uint8)
    raw = b"".join(b"\x00" + row.tobytes() for row in body)
    ihdr = struct.pack(">IIBBBBB", width, height, bits, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + extra + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b"")


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


@pytest.mark.parametrize("bits", [1, 2, 4])
@pytest.mark.parametrize("key", [0, 1])
def test_a_low_bit_gray_png_s_colour_key_is_white(bits, key):
    # Pillow keeps such a key at the file's depth while it scales the samples: key 1 of 2 bits (shown
    # as 85) stayed 85
    samples = (np.arange(8 * 16).reshape(8, 16) % 2**bits).astype(np.uint8)
    decoded = decode_image(_png(samples, bits, 0, _chunk(b"tRNS", struct.pack(">H", key))))
    shown = samples.astype(np.int32) * (255 // (2**bits - 1))
    expected = np.where(samples == key, 255, shown).astype(np.uint8)
    np.testing.assert_array_equal(decoded, np.repeat(expected[..., None], 3, axis=2))


@pytest.mark.parametrize("colour", [4, 6])  # gray with alpha, RGB with alpha
def test_a_16_bit_png_with_alpha_is_composited_at_16_bits_and_rounded(colour):
    channels = 2 if colour == 4 else 4
    samples = RNG.integers(0, 65536, (6, 9, channels), dtype=np.uint16)
    samples[0, :, -1] = 65535  # an opaque row: round(v / 257), as without alpha
    value, alpha = samples[..., :-1].astype(np.float64), samples[..., -1:] / 65535
    expected = np.floor((65535 - (65535 - value) * alpha) / 257 + 0.5).astype(np.uint8)
    decoded = decode_image(_png(samples, 16, colour))
    np.testing.assert_array_equal(decoded, np.broadcast_to(expected, (6, 9, 3)))
    opaque = ((samples[0, :, :-1].astype(np.uint32) + 128) // 257).astype(np.uint8)
    np.testing.assert_array_equal(decoded[0], np.broadcast_to(opaque, (9, 3)))


@pytest.mark.parametrize("orientation", range(1, 9))
def test_a_16_bit_png_with_alpha_is_turned_upright_as_one_without(orientation):
    samples = RNG.integers(0, 65536, (6, 9, 4), dtype=np.uint16)
    samples[..., 3] = 65535
    exif = Image.Exif()
    exif[0x0112] = orientation
    chunk = _chunk(b"eXIf", exif.tobytes().removeprefix(b"Exif\x00\x00"))  # the chunk holds the TIFF header on
    opaque = decode_image(_png(samples[..., :3], 16, 2, chunk))  # OpenCV turns it
    np.testing.assert_array_equal(decode_image(_png(samples, 16, 6, chunk)), opaque)


def test_a_cmyk_jpeg_is_rounded_as_its_formula():
    cmyk = np.array([[[255, 255, 255, 0], [100, 50, 200, 30], [128, 128, 128, 128], [0, 0, 0, 0]]], np.uint8)
    cmyk = np.repeat(np.repeat(cmyk, 8, axis=0), 8, axis=1)
    data = _saved(Image.fromarray(cmyk, "CMYK"), "JPEG", quality=100, subsampling=0)
    stored = np.asarray(Image.open(io.BytesIO(data))).astype(np.float64)  # the values the file holds, as CMYK
    expected = np.floor(255 * (1 - stored[..., :3] / 255) * (1 - stored[..., 3:] / 255) + 0.5)
    decoded = decode_image(data)
    assert np.abs(decoded.astype(np.int32) - expected).max() <= 1  # Pillow's integer rounding of the product
    assert decoded[4, 4].tolist() == [0, 0, 0]  # black, not OpenCV's (1, 1, 1)


@pytest.mark.parametrize("tile", [16, 48, 80])
def test_an_uncompressed_tiled_tiff_that_opencv_refuses_is_read(tile):
    tifffile = pytest.importorskip("tifffile")
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, PIXELS, tile=(tile, tile), photometric="rgb")
    np.testing.assert_array_equal(decode_image(buffer.getvalue()), PIXELS)


def _with_sbit(png: bytes, bits: bytes) -> bytes:
    """``png`` with an sBIT chunk of ``bits`` (a byte per channel) right after its IHDR."""
    return png[:33] + _chunk(b"sBIT", bits) + png[33:]


def _encoded(samples: np.ndarray) -> bytes:
    """A 16-bit PNG of (H, W, C) RGB or RGBA ``samples`` as cv2.imwrite writes a camera's frame (the
    values as they are), or gray with alpha, which OpenCV cannot write."""
    if samples.shape[2] == 2:
        return _png(samples, 16, 4)
    channels = samples.shape[2]
    stored = (
        samples[..., 0] if channels == 1 else cv2.cvtColor(samples, cv2.COLOR_RGB2BGR if channels == 3 else cv2.COLOR_RGBA2BGRA)
    )
    return cv2.imencode(".png", stored)[1].tobytes()


TWELVE_BITS = RNG.integers(0, 4096, (6, 9, 4), dtype=np.uint16)
TWELVE_BITS[0, 0] = 4095


def _of_4095(samples: np.ndarray) -> np.ndarray:
    return np.floor(samples.astype(np.float64) * 255 / 4095 + 0.5).astype(np.uint8)  # rounded half up


@pytest.mark.parametrize("channels", [1, 3, 2, 4])  # gray, RGB, gray with alpha, RGBA
def test_a_16_bit_png_whose_sbit_states_12_bits_spans_the_full_range(channels):
    """A 12-bit camera's frame (0..4095) with sBIT 12 came out nearly black (v / 257: 0..16)."""
    samples = TWELVE_BITS[..., :channels].copy()
    colours = 1 if channels < 3 else 3
    if channels in (2, 4):
        samples[..., -1] = 65535  # opaque, of 16 significant bits
    sbit = bytes([12] * colours + [16] * (channels - colours))
    expected = _of_4095(samples[..., :colours])
    np.testing.assert_array_equal(decode_image(_with_sbit(_encoded(samples), sbit)), np.broadcast_to(expected, (6, 9, 3)))


def test_the_largest_of_the_channels_sbit_bits_is_the_white():
    samples = TWELVE_BITS[..., :3]
    expected = _of_4095(samples)
    np.testing.assert_array_equal(decode_image(_with_sbit(_encoded(samples), bytes([10, 12, 8]))), expected)


@pytest.mark.parametrize("channels", [2, 4])
def test_a_16_bit_png_s_alpha_is_scaled_by_its_own_sbit(channels):
    samples = TWELVE_BITS[..., :channels]
    colours = samples[..., :-1].astype(np.float64)
    over_white = 4095 - (4095 - colours) * samples[..., -1:] / 4095
    expected = _of_4095(over_white)
    decoded = decode_image(_with_sbit(_encoded(samples), bytes([12] * channels)))
    np.testing.assert_array_equal(decoded, np.broadcast_to(expected, (6, 9, 3)))


def test_a_16_bit_png_s_colour_key_is_white_with_sbit():
    samples = TWELVE_BITS[..., :3].copy()
    samples[1, 1] = (1, 2, 3)
    data = _png(samples, 16, 2, _chunk(b"sBIT", bytes([12] * 3)) + _chunk(b"tRNS", struct.pack(">3H", 1, 2, 3)))
    expected = _of_4095(samples)
    expected[1, 1] = 255
    np.testing.assert_array_equal(decode_image(data), expected)


@pytest.mark.parametrize(
    ("scale", "sbit"),
    [(1, b""), (16, b"\x0c\x0c\x0c"), (1, b"\x00\x0c\x0c")],
    ids=["no-sbit", "scaled-up-as-the-spec-asks", "malformed-sbit"],
)
def test_a_16_bit_png_is_otherwise_read_as_v_over_257(scale, sbit):
    """Without sBIT 12-bit samples cannot be told from dark 16-bit ones; with it, samples above
    4095 were scaled up to 16 bits by their writer (the PNG spec asks so), as sBIT's do not fit."""
    samples = TWELVE_BITS[..., :3] * scale
    png = _encoded(samples)
    expected = ((samples.astype(np.uint32) + 128) // 257).astype(np.uint8)
    np.testing.assert_array_equal(decode_image(_with_sbit(png, sbit) if sbit else png), expected)


@pytest.mark.parametrize("linear", [False, True], ids=["shifted", "linear"])
def test_a_dark_16_bit_png_scaled_up_is_read_as_scaled_up(linear):
    """A dark 12-bit image (0..255 of 4095) scaled up to 16 bits with sBIT 12 fits in 12 bits too:
    it was read as a frame stored as it is, 16 times brighter. The spec's scalings: a left shift
    (bit replication of values below 256 is the same) and its linear one, which leaves low bits."""
    dark = TWELVE_BITS[..., :3] % 256
    samples = np.floor(dark * (65535 / 4095) + 0.5).astype(np.uint16) if linear else dark << 4
    expected = ((samples.astype(np.uint32) + 128) // 257).astype(np.uint8)
    np.testing.assert_array_equal(decode_image(_with_sbit(_encoded(samples), b"\x0c\x0c\x0c")), expected)


def test_an_8_bit_png_s_sbit_changes_nothing():
    samples = (TWELVE_BITS[..., :3] % 16).astype(np.uint8)  # 4 significant bits, stored as they are
    np.testing.assert_array_equal(decode_image(_with_sbit(_encoded(samples), b"\x04\x04\x04")), samples)
