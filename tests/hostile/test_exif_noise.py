"""An EXIF block whose tags claim more data than it holds decodes quietly (red-team round three):
Pillow skipped each such tag with a warning of its own, so a JPEG of 200 of them printed 400
lines on stderr per worker, between the progress bar's."""

from __future__ import annotations

import io
import struct
import warnings

from PIL import Image

from mfsgen.images.decode import decode_with_focal

EXIF_IFD = 0x8769


def _exif_of_oversized_tags(count: int) -> bytes:
    """A little-endian TIFF block: IFD0 pointing to an EXIF IFD of ``count`` UNDEFINED tags, each
    claiming 1 MiB at offset 0."""
    head = b"II*\x00" + struct.pack("<I", 8)
    ifd0 = struct.pack("<H", 1) + struct.pack("<HHII", EXIF_IFD, 4, 1, 26) + struct.pack("<I", 0)
    tags = b"".join(struct.pack("<HHII", 0x9000 + i, 7, 1 << 20, 0) for i in range(count))
    return head + ifd0 + struct.pack("<H", count) + tags + struct.pack("<I", 0)


def test_exif_tags_past_the_blocks_end_are_skipped_without_a_warning_each():
    buffer = io.BytesIO()
    Image.new("RGB", (32, 24), (90, 120, 150)).save(buffer, "JPEG")
    plain = buffer.getvalue()
    app1 = b"Exif\x00\x00" + _exif_of_oversized_tags(200)
    jpeg = plain[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + plain[2:]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        image, focal = decode_with_focal(jpeg)
    assert [str(warning.message) for warning in caught] == []
    assert image.shape == (24, 32, 3) and focal is None
