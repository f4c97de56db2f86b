"""Images whose header tells mfsgen's size check one size and the decoder another: each is refused
as `decode.too_many_pixels` from its header, before OpenCV decodes a pixel (the check after the
decode came after the memory was spent: 1 GB for a 280 KB TIFF, 890 MB for a 1.7 MB JPEG)."""

from __future__ import annotations

import io
import struct
import zlib

import cv2
import numpy as np
import pytest
from PIL import Image

from mfsgen.common.failures import SampleError
from mfsgen.images import decode
from mfsgen.images.decode import decode_image

MAX_PIXELS = 1_000_000
BIG = 1200  # 1.44 Mpx a side squared, above MAX_PIXELS
SIZES = {1: "B", 3: "H", 4: "I", 6: "b", 8: "h", 9: "i", 16: "Q", 17: "q"}


def _tiff(entries: list[tuple[int, int, int]], data: bytes, *, bigtiff: bool = False) -> bytes:
    """A little-endian TIFF (classic or BigTIFF) whose first IFD holds ``entries`` (tag, type,
    one value) in the order given (duplicates kept), then StripOffsets or TileOffsets (whichever
    of 273/324 ``entries`` names with value 0) pointing at ``data``."""
    entry_size, inline, count_format = (20, 8, "Q") if bigtiff else (12, 4, "I")
    header = 16 if bigtiff else 8
    ifd_size = (8 if bigtiff else 2) + entry_size * len(entries) + inline
    extra = b""  # values that do not fit an entry
    packed = []
    for tag, kind, value in entries:
        if tag in (273, 324) and value == 0:
            value = header + ifd_size + 8 * len(entries)  # data after the IFD and the extra block
        raw = struct.pack("<" + SIZES[kind], value)
        if len(raw) > inline:
            offset = header + ifd_size + len(extra)
            extra += raw
            raw = struct.pack("<" + count_format, offset)
        packed.append(struct.pack("<HH" + count_format, tag, kind, 1) + raw.ljust(inline, b"\0"))
    extra = extra.ljust(8 * len(entries), b"\0")
    count = struct.pack("<Q" if bigtiff else "<H", len(entries))
    start = b"II+\x00" + struct.pack("<HHQ", 8, 0, 16) if bigtiff else b"II*\x00" + struct.pack("<I", 8)
    return start + count + b"".join(packed) + struct.pack("<" + count_format, 0) + extra + data


def _two_channel_strip(first: list[tuple[int, int, int]], side: int = BIG) -> bytes:
    """A deflated 8-bit, 2-channel gray TIFF (which Pillow does not open, so only mfsgen's own
    header parse stands before OpenCV) of ``side`` x ``side``, its size given by ``first``."""
    data = zlib.compress(bytes(side * side * 2), 9)
    rest = [(258, 3, 8), (259, 3, 8), (262, 3, 1), (273, 4, 0), (277, 3, 2), (278, 4, side), (279, 4, len(data))]
    return _tiff([*first, *rest], data)


def _jpeg_after_a_standalone_marker() -> bytes:
    """A BIG x BIG JPEG with a TEM marker (no length) after its SOI, and a 16 x 16 start of frame
    in a comment where a parser that reads a length after TEM lands."""
    ok, encoded = cv2.imencode(".jpg", np.full((BIG, BIG), 128, np.uint8))
    assert ok
    real = encoded.tobytes()[2:]
    scan = real.index(b"\xff\xda")
    head = b"\xff\xd8\xff\x01" + b"\xff\xfe\x00\x04xx" + real[:scan]
    landing = 4 + 0xFFFE  # TEM's position + 2 + the "length" FF FE
    fake = b"\xff\xc0\x00\x11\x08\x00\x10\x00\x10\x03\x01\x22\x00\x02\x11\x01\x03\x11\x01"
    payload = b"y" * (landing - len(head) - 4) + fake
    return head + b"\xff\xfe" + struct.pack(">H", 2 + len(payload)) + payload + real[scan:]


CASES = {
    # libtiff reads the first of a tag given twice; a parser keeping the last saw 16 x 16
    "tiff-duplicate-size": (_two_channel_strip([(256, 4, BIG), (256, 4, 16), (257, 4, BIG), (257, 4, 16)]), "1200x1200"),
    # libtiff reads a size of any integer type (SLONG, LONG8), not only SHORT and LONG
    "tiff-slong-size": (_two_channel_strip([(256, 9, BIG), (256, 4, 16), (257, 9, BIG), (257, 4, 16)]), "1200x1200"),
    "tiff-long8-size": (_two_channel_strip([(256, 16, BIG), (256, 4, 16), (257, 16, BIG), (257, 4, 16)]), "1200x1200"),
    "jpeg-tem-marker": (_jpeg_after_a_standalone_marker(), "1200x1200"),
}


def _tiled(bigtiff: bool) -> bytes:
    """A 64 x 64 gray TIFF stored as one 1024 x 1024 tile (deflated zeros: a few KB)."""
    data = zlib.compress(bytes(1024 * 1024), 9)
    offsets = (324, 16 if bigtiff else 4, 0)
    entries = [(256, 4, 64), (257, 4, 64), (258, 3, 8), (259, 3, 8), (262, 3, 1), (277, 3, 1)]
    entries += [(322, 4, 1024), (323, 4, 1024), offsets, (325, 4, len(data))]
    return _tiff(entries, data, bigtiff=bigtiff)


def _png(side: int) -> bytes:
    ok, encoded = cv2.imencode(".png", np.zeros((side, side, 4), np.uint8))
    assert ok
    return encoded.tobytes()


def _ico(inside: bytes) -> bytes:
    """An ICO whose one directory entry says 16 x 16, holding the PNG ``inside``."""
    return b"\x00\x00\x01\x00\x01\x00" + struct.pack("<BBBBHHII", 16, 16, 0, 0, 1, 32, len(inside), 22) + inside


def _icns(inside: bytes) -> bytes:
    """An ICNS of one 128 x 128 icon ('ic07'), holding the PNG ``inside``."""
    element = b"ic07" + struct.pack(">I", 8 + len(inside)) + inside
    return b"icns" + struct.pack(">I", 8 + len(element)) + element


ICONS = {
    # Pillow opens an ICO by decoding its image, whatever the directory says
    "ico": (_ico(_png(BIG)), "1200x1200 is 1.4 Mpx"),
    # and decodes an ICNS's PNG before it compares its size with the icon's
    "icns": (_icns(_png(BIG)), "an image it holds is 1.4 Mpx"),
}


@pytest.fixture
def no_decode(monkeypatch):
    """OpenCV's decoder replaced by one that fails the test: the refusal must come first."""

    def decode(*args, **kwargs):
        raise AssertionError("cv2.imdecode ran: the header check let the image through")

    monkeypatch.setattr(cv2, "imdecode", decode)


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_size_the_decoder_reads_otherwise_is_refused_before_decoding(name, no_decode):
    data, stated = CASES[name]
    with pytest.raises(SampleError) as raised:
        decode_image(data, max_pixels=MAX_PIXELS)
    assert raised.value.code == "decode.too_many_pixels", str(raised.value)
    assert f"{stated} is 1.4 Mpx, above images.max_pixels {MAX_PIXELS}" in str(raised.value)


@pytest.mark.parametrize("bigtiff", [False, True], ids=["tiff", "bigtiff"])
def test_tiles_larger_than_max_pixels_are_refused_whatever_the_image_size(bigtiff, no_decode):
    with pytest.raises(SampleError) as raised:
        decode_image(_tiled(bigtiff), max_pixels=MAX_PIXELS)
    assert raised.value.code == "decode.too_many_pixels"
    assert f"its tiles are 1024x1024, 1.0 Mpx each (decoded whole), above images.max_pixels {MAX_PIXELS}" in str(raised.value)


def test_the_same_files_decode_as_before_when_they_are_within_the_bound():
    """The header parse reads what the decoder reads: the disguised files decode at their real size."""
    for name, (data, _) in CASES.items():
        assert decode_image(data, max_pixels=BIG * BIG).shape == (BIG, BIG, 3), name
    assert decode_image(_tiled(bigtiff=True), max_pixels=1024 * 1024).shape == (64, 64, 3)


@pytest.mark.parametrize("name", sorted(ICONS))
def test_an_icon_holding_a_larger_image_is_refused_before_pillow_decodes_it(name, no_decode, monkeypatch):
    from PIL import PngImagePlugin

    def load(self):
        raise AssertionError("Pillow decoded the PNG the icon holds")

    monkeypatch.setattr(PngImagePlugin.PngImageFile, "load", load)
    data, stated = ICONS[name]
    with pytest.raises(SampleError) as raised:
        decode_image(data, max_pixels=MAX_PIXELS)
    assert raised.value.code == "decode.too_many_pixels", str(raised.value)
    assert f"{stated}, above images.max_pixels {MAX_PIXELS}" in str(raised.value)


@pytest.mark.parametrize("name", sorted(ICONS))
def test_icons_within_the_bound_still_decode(name):
    small = {"ico": _ico(_png(48)), "icns": _icns(_png(128))}[name]
    assert decode_image(small, max_pixels=MAX_PIXELS).shape[2] == 3


@pytest.mark.parametrize("kind", ["PNG", "GIF", "WEBP", "TIFF", "ICO"])
def test_transparent_images_of_formats_whose_header_is_read_decode_without_the_pillow_limit(kind, monkeypatch):
    """The limit's lock is for formats whose header mfsgen does not read: the depth pass's prefetch
    threads decode transparent images side by side."""

    class Refused:
        def __enter__(self):
            raise AssertionError("the Pillow limit's lock was taken")

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(decode, "_PILLOW_LIMIT", Refused())
    rgba = Image.new("RGBA", (48, 48), (10, 200, 30, 128))
    buffer = io.BytesIO()
    rgba.save(buffer, format=kind)
    assert decode_image(buffer.getvalue(), max_pixels=MAX_PIXELS).shape == (48, 48, 3)


def test_an_ico_entry_cut_short_hides_no_other_entry_from_the_check(no_decode, monkeypatch):
    """An entry that points past the file (which Pillow cannot read either) is passed over: it left
    the icon without a size of mfsgen's own parse, and Pillow's open decoded the other, larger one."""
    from PIL import PngImagePlugin

    def load(self):
        raise AssertionError("Pillow decoded the PNG the icon holds")

    monkeypatch.setattr(PngImagePlugin.PngImageFile, "load", load)
    inside = _png(BIG)
    directory = struct.pack("<BBBBHHII", 0, 0, 0, 0, 1, 32, len(inside), 38)  # 0: 256 x 256
    directory += struct.pack("<BBBBHHII", 16, 16, 0, 0, 1, 32, 100, 1 << 30)  # past the end
    with pytest.raises(SampleError) as raised:
        decode_image(b"\x00\x00\x01\x00\x02\x00" + directory + inside, max_pixels=MAX_PIXELS)
    assert raised.value.code == "decode.too_many_pixels", str(raised.value)
    assert f"1200x1200 is 1.4 Mpx, above images.max_pixels {MAX_PIXELS}" in str(raised.value)
