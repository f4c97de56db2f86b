"""The EXIF focal length: read from the header, in pixels of the prepared (resized, oriented) image."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
from PIL import Image, TiffImagePlugin

from mfsgen.images.decode import FULL_FRAME_DIAGONAL_MM, decode_image, decode_with_focal, exif_focal
from mfsgen.images.step import ImageLoader, ImageSettings
from mfsgen.sources.listing import InputImage

ORIENTATION, EXIF_IFD = 0x0112, 0x8769
FOCAL_35MM, FOCAL, PLANE_X_RESOLUTION, PLANE_UNIT = 0xA405, 0x920A, 0xA20E, 0xA210


def image_bytes(size, tags=None, orientation=None, fmt="JPEG"):
    """A (W, H) = size image file in ``fmt`` whose Exif IFD holds ``tags``."""
    rng = np.random.default_rng(0)
    image = Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    exif = Image.Exif()
    if orientation is not None:
        exif[ORIENTATION] = orientation
    if tags is not None:
        exif[EXIF_IFD] = tags
    buffer = io.BytesIO()
    image.save(buffer, fmt, exif=exif.tobytes())
    return buffer.getvalue()


def prepared(tmp_path, data, name="a.jpg"):
    (tmp_path / name).write_bytes(data)
    return ImageLoader(ImageSettings()).load(InputImage(0, str(tmp_path), name, "test"))


@pytest.mark.parametrize(
    ("stored", "orientation", "shown", "diagonal"),
    [
        ((2000, 1500), None, (1280, 960), 1600),  # shrunk to the long side 1280
        ((2000, 1500), 6, (960, 1280), 1600),  # shown rotated: the same diagonal, other sides
        ((400, 300), None, (608, 456), 760),  # grown until the 608 x 320 crop fits
    ],
)
def test_35mm_equivalent_gives_pixels_of_the_prepared_image(tmp_path, stored, orientation, shown, diagonal):
    result = prepared(tmp_path, image_bytes(stored, {FOCAL_35MM: 28}, orientation))
    assert result.image.shape[1::-1] == shown
    # 28 mm on the 43.27 mm full-frame diagonal, on this image's diagonal.
    assert result.exif_focal_px == pytest.approx(28 * diagonal / 43.2666, rel=1e-5)


def test_focal_plane_resolution_gives_the_camera_pixels_scaled_to_the_prepared_image():
    # A 36 mm wide sensor imaged on 2000 px: 2000 / 36 px per mm; a 50 mm lens is 2777.8 px there.
    per_inch = TiffImagePlugin.IFDRational(round(2000 / 36 * 25.4 * 1000), 1000)
    tags = {FOCAL: TiffImagePlugin.IFDRational(50, 1), PLANE_X_RESOLUTION: per_inch, PLANE_UNIT: 2}
    header = Image.open(io.BytesIO(image_bytes((2000, 1500), tags)))
    assert exif_focal(header) * math.hypot(2000, 1500) == pytest.approx(50 * 2000 / 36, rel=1e-5)
    per_cm = TiffImagePlugin.IFDRational(round(2000 / 3.6 * 1000), 1000)
    in_cm = {**tags, PLANE_X_RESOLUTION: per_cm, PLANE_UNIT: 3}
    assert exif_focal(Image.open(io.BytesIO(image_bytes((2000, 1500), in_cm)))) == pytest.approx(exif_focal(header))
    # The unit defaults to inches, as EXIF says; the 35 mm equivalent wins when both are there.
    no_unit = {FOCAL: 50.0, PLANE_X_RESOLUTION: per_inch}
    assert exif_focal(Image.open(io.BytesIO(image_bytes((2000, 1500), no_unit)))) == pytest.approx(exif_focal(header))
    both = {**tags, FOCAL_35MM: 28}
    assert exif_focal(Image.open(io.BytesIO(image_bytes((2000, 1500), both)))) == pytest.approx(28 / FULL_FRAME_DIAGONAL_MM)


@pytest.mark.parametrize(
    "tags",
    [
        None,  # no Exif IFD at all
        {FOCAL_35MM: 0},  # EXIF's "unknown"
        {FOCAL_35MM: 9000},  # no camera has a 9 m lens
        {FOCAL_35MM: 2},  # nor a 2 mm full-frame equivalent
        {FOCAL: 50.0},  # a focal length in mm with no sensor size is not pixels
        {FOCAL: TiffImagePlugin.IFDRational(50, 0), PLANE_X_RESOLUTION: 2822.0, PLANE_UNIT: 2},  # 50/0
        {FOCAL: 50.0, PLANE_X_RESOLUTION: 2822.0, PLANE_UNIT: 1},  # "no unit"
        {FOCAL: 50.0, PLANE_X_RESOLUTION: 0.0, PLANE_UNIT: 2},
    ],
)
def test_missing_or_implausible_exif_is_no_focal(tmp_path, tags):
    result = prepared(tmp_path, image_bytes((800, 600), tags))
    assert result.exif_focal_px is None
    assert result.image.shape == (600, 800, 3)  # the image itself is unaffected


def test_the_focal_comes_from_the_header_without_a_second_decode(monkeypatch):
    data = image_bytes((800, 600), {FOCAL_35MM: 50})
    image, diagonals = decode_with_focal(data)
    np.testing.assert_array_equal(image, decode_image(data))
    assert diagonals == pytest.approx(50 / FULL_FRAME_DIAGONAL_MM)
    # A PNG without EXIF before its pixels: Pillow would decode them to look further; we do not.
    header = Image.open(io.BytesIO(image_bytes((80, 60), fmt="PNG")))
    monkeypatch.setattr(header, "load", lambda: pytest.fail("the pixels were decoded to read EXIF"))
    assert exif_focal(header) is None


@pytest.mark.parametrize("fmt", ["PNG", "WEBP"])
def test_exif_in_png_and_webp(fmt):
    data = image_bytes((800, 600), {FOCAL_35MM: 35}, fmt=fmt)
    assert decode_with_focal(data)[1] == pytest.approx(35 / FULL_FRAME_DIAGONAL_MM)
