"""The images step's other images: full or reduced background decode."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from mfsgen.common.steps import Sample
from mfsgen.images.step import CollectionImages, ImageLoader, ImageSettings, ImagesStep
from mfsgen.sources.listing import InputImage

ORIENTATION = 0x0112  # EXIF tag; 6: the stored image is shown rotated 90° clockwise


def write_jpeg(path, size, orientation=None, seed=0):
    """A smooth random (W, H) = size JPEG, optionally tagged with an EXIF orientation."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (size[1] // 40, size[0] // 40, 3), dtype=np.uint8)
    image = Image.fromarray(cv2.resize(coarse, size, interpolation=cv2.INTER_CUBIC))
    exif = Image.Exif()
    if orientation is not None:
        exif[ORIENTATION] = orientation
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=92, exif=exif.tobytes())
    path.write_bytes(buffer.getvalue())


@pytest.mark.parametrize(("size", "orientation"), [((2600, 1500), None), ((2600, 1500), 6), ((1400, 3600), None)])
def test_reduced_background_decode_has_the_full_decodes_shape_and_colours(tmp_path, size, orientation):
    write_jpeg(tmp_path / "a.jpg", size, orientation)
    item = InputImage(0, str(tmp_path), "a.jpg", "test")
    loader = ImageLoader(ImageSettings(background_decode="reduced"))
    full, full_size, _ = loader.load(item, bounded=False)  # as a background: 1400x3600 is too elongated for a sample
    reduced, reduced_size, _ = loader.load(item, reduced=True, bounded=False)
    assert reduced.shape == full.shape and reduced_size == full_size
    if orientation == 6:
        assert full_size == (size[1], size[0])
    difference = np.abs(reduced.astype(int) - full).mean()
    assert 0 < difference < 2  # decoded at 1/2 (not bit-identical), yet the same picture


@pytest.mark.parametrize("mode", ["full", "reduced"])
def test_collection_images_decode_backgrounds_as_the_setting_says(tmp_path, mode):
    write_jpeg(tmp_path / "a.jpg", (3000, 2000), seed=1)
    write_jpeg(tmp_path / "b.jpg", (3000, 2000), seed=2)
    inputs = [InputImage(i, str(tmp_path), name, "test") for i, name in enumerate(("a.jpg", "b.jpg"))]
    loader = ImageLoader(ImageSettings(background_decode=mode))
    background, source = CollectionImages(inputs, loader).for_sample(0).draw(np.random.default_rng(0))
    assert source == "b.jpg"
    np.testing.assert_array_equal(background, loader.load(inputs[1], reduced=mode == "reduced").image)
    assert np.array_equal(background, loader.load(inputs[1]).image) == (mode == "full")


@pytest.mark.parametrize("mode", ["full", "reduced"])
def test_left_views_decode_as_the_setting_says(tmp_path, mode):
    write_jpeg(tmp_path / "a.jpg", (3000, 2000), orientation=6, seed=3)
    items = [InputImage(0, str(tmp_path), "a.jpg", "test")]
    settings = ImageSettings(left_decode=mode)
    sample = Sample(0, "000000000", 0, str(tmp_path), "a.jpg", "test")
    ImagesStep(settings, items).process(sample)
    full = ImageLoader(settings).load(items[0])
    assert sample.image.shape == full.image.shape == (1280, 853, 3)  # EXIF-rotated, resized
    assert sample.orig_size == full.orig_size == (2000, 3000)  # the file's size, as displayed
    difference = np.abs(sample.image.astype(int) - full.image).mean()
    assert difference == 0 if mode == "full" else 0 < difference < 2


def test_a_broken_background_is_read_once_and_the_draws_stay_the_same(tmp_path):
    """A file that cannot serve as a fill background is not read again when drawn again; the
    draws (a function of the seed) and what they give are those of a fresh collection's."""
    write_jpeg(tmp_path / "good.jpg", (64, 48), seed=1)
    (tmp_path / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0" + bytes(64))
    names = ("self.jpg", "broken.jpg", "good.jpg")
    write_jpeg(tmp_path / "self.jpg", (64, 48), seed=2)
    inputs = [InputImage(i, str(tmp_path), name, "test") for i, name in enumerate(names)]
    reads: list[str] = []

    class CountingLoader(ImageLoader):
        def load(self, item, **options):  # noqa: ANN001, ANN003, ANN202
            reads.append(item.source)
            return super().load(item, **options)

    kept = CollectionImages(inputs, CountingLoader(ImageSettings())).for_sample(0)
    for seed in range(12):
        fresh = CollectionImages(inputs, ImageLoader(ImageSettings())).for_sample(0)
        assert kept.draw(np.random.default_rng(seed))[1] == fresh.draw(np.random.default_rng(seed))[1]
    assert reads.count("broken.jpg") == 1 and reads.count("good.jpg") == 1
