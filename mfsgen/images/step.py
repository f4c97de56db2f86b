"""The images step: read, decode and isotropically resize each input; other images on demand."""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from mfsgen.common.constants import MAX_PIXELS_LIMIT
from mfsgen.common.failures import SampleError
from mfsgen.common.settings import setting
from mfsgen.common.steps import InputRecord, Sample, SampleStep, StepResources
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.images.decode import (
    DEFAULT_MAX_PIXELS,
    decode_with_focal,
    jpeg_size,
    read_image_bytes,
)
from mfsgen.images.resize import fitted_size, resize_image, target_size

# Tries to find a decodable other image before a sample fails (paper §3.2: "a random other image").
BACKGROUND_ATTEMPTS = 5
# Other images kept decoded per worker: neighbouring samples often draw the same ones.
OTHER_IMAGE_CACHE = 8


@dataclass(frozen=True)
class ImageSettings:
    """How inputs become left views (paper §3.4: isotropic resize so the training crop fits)."""

    min_size: tuple[int, int] = setting((608, 320), minimum=1, help="[W, H] training crop: smaller images grow until it fits")
    max_long_side: int = setting(
        1280,
        minimum=1,
        help="larger images shrink to this long side (px); an image that would pass it to hold the crop fails as "
        "resize.aspect_ratio (a limit below the crop's longer side counts as that side)",
    )
    max_upscale: float = setting(
        2.0,
        minimum=1,
        help="at most this many times per side may an image grow to hold the crop; smaller images fail as "
        "resize.too_small (at the default crop and 2: below 304x160)",
    )
    max_pixels: int = setting(
        DEFAULT_MAX_PIXELS,
        minimum=1,
        maximum=MAX_PIXELS_LIMIT,
        help="images with more pixels (W x H, read from the file header) fail as decode.too_many_pixels before decoding",
    )
    background_decode: Literal["full", "reduced"] = setting(
        "reduced",
        help="other images (fill backgrounds): full decode, or JPEG DCT-scaled decode at the largest 1/2, 1/4 or 1/8 "
        "still >= their resized size (several times faster on large photos; not bit-identical)",
    )
    left_decode: Literal["full", "reduced"] = setting(
        "full",
        help="the inputs themselves (left views): full decode, or DCT-scaled as background_decode (large photos "
        "decode 2x faster; within ~1 grey level of full, not bit-identical)",
    )


def portrait_crop_warning(settings: ImageSettings) -> str | None:
    """A line when ``min_size`` is taller than wide: stereo training crops are landscape, so it is
    likely a loader's crop (h, w) written here as it is, which grows every landscape photo until
    it is that tall ([320, 608] blew 640x480 photos up 1.27x); None otherwise."""
    width, height = settings.min_size
    if width >= height:
        return None
    return (
        f"images.min_size [{width}, {height}] is [width, height]: a crop taller than wide; the loaders' crop is "
        f"(h, w), so crop=({width}, {height}) is min_size [{height}, {width}]. As written, a landscape photo under "
        f"{height} pixels high grows to {height}, with detail it lacks: write [{height}, {width}] unless a portrait "
        "crop is meant"
    )


class PreparedImage(NamedTuple):
    """image: (H, W, 3) uint8 RGB at its training size. orig_size: (W, H) of the decoded source,
    as displayed. exif_focal_px: the focal length its EXIF gives, in pixels of ``image`` (None:
    no usable EXIF focal; ``mfsgen.images.decode.exif_focal``)."""

    image: np.ndarray
    orig_size: tuple[int, int]
    exif_focal_px: float | None


class ImageLoader:
    """Reads and prepares one input image: (H, W, 3) uint8 RGB at its training size, reading it
    with ``storage`` (the run's storage options: inputs may be URLs)."""

    def __init__(self, settings: ImageSettings, storage: Storage = DEFAULT) -> None:
        self.settings = settings
        self.storage = storage

    def load(self, item: InputRecord, reduced: bool = False, bounded: bool = True) -> PreparedImage:
        """The prepared image, the decoded source size and the EXIF focal length. Raises SampleError.

        reduced: a JPEG may be decoded at 1/2, 1/4 or 1/8 of its size when that still covers the
        prepared size (same shape as without; not bit-identical). bounded: refuse an image that
        would grow past ``max_upscale`` or ``max_long_side`` (`target_size`), as a sample must be;
        an other image (a fill's background) is only resized (`fitted_size`).
        """
        if item.error:
            raise SampleError(item.error_code or "list.missing", item.error)
        image, (width, height), diagonals = self._decode(
            read_image_bytes(item.path, self.storage, self.settings.max_pixels), reduced
        )
        settings = self.settings
        size = (
            target_size(width, height, settings.min_size, settings.max_long_side, settings.max_upscale)
            if bounded
            else fitted_size(width, height, settings.min_size, settings.max_long_side)[0]
        )
        focal = None if diagonals is None else diagonals * math.hypot(*size)
        return PreparedImage(resize_image(image, size), (width, height), focal)

    def _decode(self, data: bytes, reduced: bool) -> tuple[np.ndarray, tuple[int, int], float | None]:
        """The decoded image, its full size (W, H), as displayed, and its EXIF focal in diagonals."""
        stored = jpeg_size(data) if reduced else None
        if stored is None:
            image, diagonals = decode_with_focal(data, self.settings.max_pixels)
            return image, (image.shape[1], image.shape[0]), diagonals
        width, height = stored
        # EXIF orientation may swap the sides: ask for a long and a short side that cover the
        # prepared size either way, in the stored orientation.
        # fitted_size, not target_size: the orientation it is not in may be refused
        sizes = [fitted_size(w, h, self.settings.min_size, self.settings.max_long_side)[0] for w, h in (stored, stored[::-1])]
        long_side, short_side = max(max(s) for s in sizes), max(min(s) for s in sizes)
        at_least = (long_side, short_side) if width >= height else (short_side, long_side)
        image, diagonals = decode_with_focal(data, self.settings.max_pixels, at_least)
        swapped = (image.shape[1] >= image.shape[0]) != (width >= height)
        return image, ((height, width) if swapped else (width, height)), diagonals


class ImagesStep(SampleStep):
    """Fills ``sample.image`` (the left view), ``sample.orig_size`` and ``sample.exif_focal_px``."""

    name = "images"
    Settings = ImageSettings
    gives = ("image", "orig_size", "exif_focal_px")

    def __init__(self, settings: ImageSettings, inputs: Sequence[InputRecord], storage: Storage = DEFAULT) -> None:
        self.loader = ImageLoader(settings, storage)
        self.inputs = inputs

    @classmethod
    def build(cls, settings: ImageSettings, resources: StepResources) -> ImagesStep:
        return cls(settings, resources.inputs, resources.storage)

    @classmethod
    def warnings(cls, settings: ImageSettings) -> list[str]:
        found = portrait_crop_warning(settings)
        return [] if found is None else [found]

    def process(self, sample: Sample) -> None:
        reduced = self.loader.settings.left_decode == "reduced"
        sample.image, sample.orig_size, sample.exif_focal_px = self.loader.load(self.inputs[sample.index], reduced=reduced)


class CollectionImages:
    """Other images of the collection for one sample (hole fill, pasted regions).

    ``draw(rng)`` is uniform over every input but the sample's own; with a single-image
    collection the image itself, mirrored, is the only other view there is, and so it is when
    `BACKGROUND_ATTEMPTS` draws found no other image that decodes (a collection of one good
    image and broken files must not fail its good image).
    """

    def __init__(self, inputs: Sequence[InputRecord], loader: ImageLoader) -> None:
        self.inputs = inputs
        self.loader = loader
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        # images whose file is broken (a SampleError, not a storage error that may pass): not
        # read again for each sample that draws them (a 20 MB file, libpng's line on stderr)
        self._unusable: set[int] = set()
        self.index = 0

    def for_sample(self, index: int) -> CollectionImages:
        self.index = index
        return self

    def _image(self, index: int) -> np.ndarray:
        if index not in self._cache:
            reduced = self.loader.settings.background_decode == "reduced"
            self._cache[index] = self.loader.load(self.inputs[index], reduced=reduced, bounded=False).image
            if len(self._cache) > OTHER_IMAGE_CACHE:
                self._cache.popitem(last=False)
        return self._cache[index]

    def draw(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        item = self.inputs[self.index]
        if len(self.inputs) == 1:
            return self._image(self.index)[:, ::-1], f"{item.source} (mirrored: the collection has one image)"
        for _ in range(BACKGROUND_ATTEMPTS):
            other = int(rng.integers(len(self.inputs) - 1))
            other += other >= self.index  # uniform over every index but this one
            if other in self._unusable:
                continue
            try:
                return self._image(other), self.inputs[other].source
            except SampleError:  # an image that cannot serve is its own row's problem
                self._unusable.add(other)
            except Exception:  # a storage error (it may pass): drawn again
                continue
        # Deterministic like the draws (a function of the seed and the input list only).
        mirrored = f"{item.source} (mirrored: no other image decoded in {BACKGROUND_ATTEMPTS} draws)"
        return self._image(self.index)[:, ::-1], mirrored
