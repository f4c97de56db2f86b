"""An EXR's values are bounded over all its channels, not only its window's pixels (red-team round
three): OpenEXR decodes every channel of every part, so a map of many channels, each within the
pixel bound, was decoded whole from a shard's disp.exr or a depth cache (a 1.1 MB file of 257
channels of 1024 x 1024 zeros took 1.1 GB; nothing bounded the channels' number)."""

from __future__ import annotations

import struct

import numpy as np
import OpenEXR
import pytest

from mfsgen.common.codecs import decode_exr
from mfsgen.common.constants import MAX_PIXELS_LIMIT


def _exr(tmp_path, channels: int, side: int, declared: int) -> bytes:
    """A ZIP EXR of ``channels`` channels of ``side`` x ``side`` zeros whose header declares a
    ``declared`` x ``declared`` data window (its pixel data stays the small one's: the header is
    what is checked)."""
    zeros = np.zeros((side, side), np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {f"c{i:03d}": zeros for i in range(channels)}) as file:
        file.write(str(tmp_path / "map.exr"))
    data = bytearray((tmp_path / "map.exr").read_bytes())
    at = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    data[at : at + 16] = struct.pack("<4i", 0, 0, declared - 1, declared - 1)
    return bytes(data)


def test_more_values_over_its_channels_than_a_map_may_have_are_refused_from_the_header(tmp_path):
    data = _exr(tmp_path, 300, 8, 1024)
    values = 300 * 1024 * 1024
    assert values > MAX_PIXELS_LIMIT > 1024 * 1024
    with pytest.raises(ValueError, match=f"its header declares {values} values over its channels, above the {MAX_PIXELS_LIMIT}"):
        decode_exr(data, "c000")


def test_a_map_of_a_few_channels_still_decodes(tmp_path):
    assert decode_exr(_exr(tmp_path, 3, 8, 8), "c001").shape == (8, 8)
