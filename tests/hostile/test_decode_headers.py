"""Valid images of pixel formats mfsgen does not convert, and headers that declare too many pixels
(issue 31, item 12): `decode.unsupported` naming the format, with nothing of OpenCV's on stderr;
`decode.too_many_pixels` in the `max_pixels` rule's words, never Pillow's decompression-bomb text."""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.common.failures import SampleError
from mfsgen.images.decode import decode_image
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.manifests import folder_run
from tests.helpers.photos import write_photos


def _tiff(shape: tuple[int, ...], dtype) -> bytes:
    ok, buffer = cv2.imencode(".tiff", (np.random.default_rng(0).random(shape) * 100).astype(dtype))
    assert ok
    return buffer.tobytes()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares width x height RGB, with one empty IDAT."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"")) + _chunk(b"IEND", b"")


UNSUPPORTED = {
    "float32_gray.tiff": (_tiff((8, 8), np.float32), "TIFF with 1 channel of 32-bit float pixels"),
    "float64_gray.tiff": (_tiff((8, 8), np.float64), "TIFF with 1 channel of 64-bit float pixels"),
    "int32_gray.tiff": (_tiff((8, 8), np.int32), "TIFF with 1 channel of 32-bit signed integer pixels"),
    "int32_rgb.tiff": (_tiff((8, 8, 3), np.int32), "TIFF with 3 channels of 32-bit signed integer pixels"),
    "float32_rgba.tiff": (_tiff((8, 8, 4), np.float32), "TIFF with 4 channels of 32-bit float pixels"),
    # OpenCV reads these in colour, as 3 channels: the detail is the header's
    "int16_gray.tiff": (_tiff((8, 8), np.int16), "TIFF with 1 channel of 16-bit signed integer pixels"),
    "int8_gray.tiff": (_tiff((8, 8), np.int8), "TIFF with 1 channel of 8-bit signed integer pixels"),
}


@pytest.mark.parametrize("name", sorted(UNSUPPORTED))
def test_valid_images_of_unconverted_pixel_formats_are_unsupported_and_opencv_stays_quiet(capfd, name):
    data, message = UNSUPPORTED[name]
    capfd.readouterr()
    with pytest.raises(SampleError) as raised:
        decode_image(data)
    assert raised.value.code == "decode.unsupported" and message in str(raised.value)
    _, err = capfd.readouterr()
    assert "[ERROR" not in err and "[ WARN" not in err, err


@pytest.mark.parametrize(
    ("dtype", "shape", "message"),
    [
        (np.float16, (8, 8), "TIFF with 1 channel of 16-bit float pixels"),
        (np.float16, (8, 8, 3), "TIFF with 3 channels of 16-bit float pixels"),
        (np.complex64, (8, 8), "TIFF with 1 channel of 64-bit complex float pixels"),
        (np.float64, (8, 8, 5), "TIFF with 5 channels of 64-bit float pixels"),
        (np.uint8, (8, 8, 6), "TIFF with 6 channels of 8-bit unsigned integer pixels"),
    ],
)
def test_tiffs_opencv_cannot_read_at_all_are_told_from_their_header(capfd, dtype, shape, message):
    tifffile = pytest.importorskip("tifffile")  # scikit-image's dependency: writes what OpenCV cannot
    buffer = io.BytesIO()
    pixels = (np.random.default_rng(0).random(shape) * 100).astype(dtype)
    tifffile.imwrite(buffer, pixels, photometric="rgb" if shape[-1:] == (3,) else "minisblack", planarconfig="contig")
    capfd.readouterr()
    with pytest.raises(SampleError) as raised:
        decode_image(buffer.getvalue())
    assert raised.value.code == "decode.unsupported" and message in str(raised.value), str(raised.value)
    assert "[ERROR" not in capfd.readouterr().err


def test_a_truncated_tiff_is_still_truncated():
    data = _tiff((8, 8, 3), np.uint8)
    with pytest.raises(SampleError) as raised:
        decode_image(data[: len(data) // 2])
    assert raised.value.code == "decode.truncated"


def test_a_three_channel_float_tiff_still_decodes(capfd):
    assert decode_image(_tiff((8, 8, 3), np.float32)).shape == (8, 8, 3)
    assert "[ERROR" not in capfd.readouterr().err


def test_opencv_logging_is_restored_after_a_decode():
    before = cv2.utils.logging.getLogLevel()
    with pytest.raises(SampleError):
        decode_image(UNSUPPORTED["float32_gray.tiff"][0])
    assert cv2.utils.logging.getLogLevel() == before


def _gif(width: int, height: int) -> bytes:
    return b"GIF89a" + struct.pack("<HH", width, height) + b"\x00\x00\x00" + b"\x2c" + b"\0" * 9 + b"\x02\x02\x44\x01\x00\x3b"


def _bmp(width: int, height: int) -> bytes:
    info = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 54 + len(info), 0, 0, 54) + info


def _jpeg(width: int, height: int) -> bytes:
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 17, 8, height, width, 3) + b"\x01\x11\x00\x02\x11\x01\x03\x11\x01"
    return b"\xff\xd8" + sof + b"\xff\xd9"


def _qoi(width: int, height: int) -> bytes:  # a format whose size mfsgen does not parse itself: Pillow's does
    return b"qoif" + struct.pack(">II", width, height) + bytes([3, 0]) + b"\0" * 7 + b"\1"


@pytest.mark.parametrize(
    ("data", "stated"),
    [
        (_png_header(16384, 16384), "16384x16384 is 268.4 Mpx"),
        (_png_header(2**31 - 1, 2**31 - 1), "2147483647x2147483647"),
        (_png_header(10000, 10000), "10000x10000 is 100.0 Mpx"),
        (_gif(65535, 65535), "65535x65535"),
        (_bmp(20000, -20000), "20000x20000"),
        (_jpeg(60000, 60000), "60000x60000"),
        (_qoi(20000, 20000), "400.0 Mpx as its header states"),
        (_qoi(10000, 10000), "10000x10000 is 100.0 Mpx"),
    ],
    ids=["png-16k", "png-2^31", "png-10k", "gif-64k", "bmp-top-down-20k", "jpeg-60k", "qoi-20k", "qoi-10k"],
)
def test_headers_declaring_too_many_pixels_get_the_max_pixels_rule(data, stated):
    with pytest.raises(SampleError) as raised:
        decode_image(data, max_pixels=64_000_000)
    message = str(raised.value)
    assert raised.value.code == "decode.too_many_pixels", message
    assert stated in message and "above images.max_pixels 64000000" in message, message
    assert "decompression bomb" not in message and "178956970" not in message


def test_in_a_run_they_become_failure_rows_with_their_codes(tmp_path):
    images = tmp_path / "images"
    write_photos(images, 1)
    (images / "float.tiff").write_bytes(UNSUPPORTED["float32_gray.tiff"][0])
    (images / "huge.png").write_bytes(_png_header(16384, 16384))
    raw = folder_run(images, tmp_path / "out", 4, images={"min_size": [64, 48], "max_long_side": 96}, depth={"model": "builtin"})
    run(manifest_module.validate(raw), progress=False)
    rows = {Path(row["source"]).name: row for row in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    assert rows["float.tiff"]["error_code"] == "decode.unsupported"
    assert "TIFF with 1 channel of 32-bit float pixels" in rows["float.tiff"]["error"]
    assert rows["huge.png"]["error_code"] == "decode.too_many_pixels"
    assert "16384x16384 is 268.4 Mpx, above images.max_pixels" in rows["huge.png"]["error"]


def _jpeg_with_fill(count: int) -> bytes:
    ok, jpeg = cv2.imencode(".jpg", np.full((48, 64, 3), 90, np.uint8))
    assert ok
    return jpeg.tobytes()[:2] + b"\xff" * count + jpeg.tobytes()[2:]  # fill bytes before its first marker


def test_a_jpeg_of_megabytes_of_fill_bytes_is_refused_from_its_header():
    """Any number of fill bytes may precede a marker, but Pillow's header parser reads them one at
    a time: 20 MB of them held a worker for a minute before the file failed anyway."""
    assert decode_image(_jpeg_with_fill(100)).shape == (48, 64, 3)  # a few, as encoders may write
    for data in (_jpeg_with_fill(5_000_000), b"\xff\xd8" + b"\xff" * 5_000_000):
        with pytest.raises(SampleError) as refused:
            decode_image(data)
        assert refused.value.code == "decode.truncated" and "fill bytes before one marker" in refused.value.detail


def test_a_file_larger_than_any_image_of_max_pixels_is_refused_unread(tmp_path):
    """A 6 GB file named .jpg was read whole into a worker's memory."""
    from mfsgen.common.storage import DEFAULT
    from mfsgen.images.decode import max_file_bytes, read_image_bytes

    huge = tmp_path / "huge.jpg"
    with huge.open("wb") as handle:
        handle.write(b"\xff\xd8")
        handle.truncate(max_file_bytes(1) + 1)  # sparse: nothing on the disk
    with pytest.raises(SampleError) as refused:
        read_image_bytes(huge, DEFAULT, max_pixels=1)
    assert (
        refused.value.code == "read.too_large" and "more than an image of images.max_pixels 1 pixels can" in refused.value.detail
    )
    assert len(read_image_bytes(huge, DEFAULT, max_pixels=2)) == max_file_bytes(1) + 1
