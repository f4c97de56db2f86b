"""A member that states another size than its index row is refused before anything decodes it
(a 1 MB PNG can state 20000 x 20000: 1.2 GB decoded, or OpenCV's own limit as a traceback), by
the one member reader that the loader, `mfsgen verify`, `export` and `curate` read through."""

from __future__ import annotations

import hashlib
import io
import struct
import tarfile
import zlib

import numpy as np
import pytest

from mfsgen.common.codecs import decode_exr_sized, decode_rgb, encode_exr, encode_png
from mfsgen.shards.read import MemberReader, SampleReadError


def _stated_png(width: int, height: int) -> bytes:
    """A PNG whose IHDR states width x height RGB, with one short IDAT."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 64)) + chunk(b"IEND", b"")


def _stated_exr(width: int, height: int) -> bytes:
    """A 6 x 4 disparity EXR whose header states a data window of width x height instead."""
    data = encode_exr(np.ones((4, 6), np.float32))
    window = data.index(b"dataWindow\x00box2i\x00") + len(b"dataWindow\x00box2i\x00") + 4  # after the value's size
    return data[:window] + struct.pack("<iiii", 0, 0, width - 1, height - 1) + data[window + 16 :]


def _shard_row(root, data: bytes, field: str = "left.png") -> dict:
    """A one-member shard under ``root`` and the index row of its 4x6 sample, consistent with it."""
    (root / "shards").mkdir()
    column = field.split(".")[0]
    with tarfile.open(root / "shards" / "000000.tar", "w", format=tarfile.USTAR_FORMAT) as archive:
        info = tarfile.TarInfo(f"000000000.{field}")
        info.size = len(data)
        archive.addfile(info, io.BytesIO(data))
    sha = hashlib.sha256(data).hexdigest()
    return {
        "key": "000000000",
        "tar": "shards/000000.tar",
        "height": 4,
        "width": 6,
        f"{column}_offset": 512,
        f"{column}_size": len(data),
        f"{column}_sha256": sha,
    }


@pytest.mark.parametrize("stated", [(20000, 20000), (6, 5), (7, 4)])
def test_a_png_member_stating_another_size_is_refused_unread(tmp_path, stated):
    row = _shard_row(tmp_path, _stated_png(*stated))
    with (
        MemberReader(str(tmp_path)) as reader,
        pytest.raises(SampleReadError, match=rf"a PNG of {stated[0]}x{stated[1]}, but the index records 6x4"),
    ):
        reader.read_member(row, "left.png")


@pytest.mark.parametrize("stated", [(16384, 16384), (7, 4)])
def test_an_exr_member_stating_another_size_is_refused_unread(tmp_path, stated):
    """A 1.1 MB EXR of zeros may state 16384 x 16384: 1 GiB decoded (10 GB in an export)."""
    row = _shard_row(tmp_path, _stated_exr(*stated), "disp.exr")
    with (
        MemberReader(str(tmp_path)) as reader,
        pytest.raises(SampleReadError, match=rf"an EXR of {stated[0]}x{stated[1]}, but the index records 6x4"),
    ):
        reader.read_member(row, "disp.exr")


def test_members_of_their_row_s_size_are_read(tmp_path):
    row = _shard_row(tmp_path, _stated_exr(6, 4), "disp.exr")
    with MemberReader(str(tmp_path)) as reader:
        np.testing.assert_array_equal(reader.read_value(row, "disp.exr"), np.ones((4, 6), np.float32))


def test_a_png_member_of_its_row_s_size_is_read(tmp_path):
    image = np.arange(72, dtype=np.uint8).reshape(4, 6, 3)
    row = _shard_row(tmp_path, encode_png(image))
    with MemberReader(str(tmp_path)) as reader:
        np.testing.assert_array_equal(reader.read_value(row, "left.png"), image)


def test_opencv_s_own_size_limit_is_a_value_error():
    with pytest.raises(ValueError, match="not a decodable image"):
        decode_rgb(_stated_png(2**20, 2**20))


def test_a_depth_cache_map_stating_another_size_is_refused_undecoded():
    """The reader's `depth(i)` (online mode) reads cache maps through this check."""
    with pytest.raises(ValueError, match=r"a map of \(16384, 16384\) \(H, W\), not \(4, 6\)"):
        decode_exr_sized(_stated_exr(16384, 16384), (4, 6))
    np.testing.assert_array_equal(decode_exr_sized(_stated_exr(6, 4), (4, 6)), np.ones((4, 6), np.float32))
