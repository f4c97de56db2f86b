"""Random superpixels baseline (paper supplement "Random Superpixels").

The disparity is a random plane over the image; Felzenszwalb superpixels of the left image become,
with p = 0.6 each, fronto-parallel foreground pieces at their mean plane disparity plus a random
offset. The right view is the synthesis core's forward warp (z-buffered collisions) of the left
image by that map, with its holes filled from another image as in mfs. scikit-image (the
``baselines`` extra) is imported only when a sample is made.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from mfsgen.common.arrays import as_rgb
from mfsgen.common.settings import setting
from mfsgen.synthesis.fill import BackgroundFill
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.shared import (
    OtherImages,
    background_rng,
    check_ranges,
    sample_stats,
)
from mfsgen.synthesis.views import DEFAULT_VIEWS, check_views, extra_baselines, make_views
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, WarpResult, warp_with_zbuffer


@dataclass(frozen=True)
class SuperpixelSettings:
    """Settings of the random superpixels baseline (docs/synthesis.md, "Random superpixels").
    Ranges are [low, high], drawn uniformly per sample."""

    method: Literal["superpixels"] = "superpixels"
    scale: tuple[float, float] = setting((50.0, 200.0), minimum=0, help="Felzenszwalb scale (larger: bigger segments)")
    sigma: tuple[float, float] = setting((0.0, 1.0), minimum=0, help="Felzenszwalb pre-smoothing, pixels")
    min_size: tuple[int, int] = setting((75, 275), minimum=1, help="Felzenszwalb minimum segment size, pixels (an integer draw)")
    plane_a: tuple[float, float] = setting((-0.025, 0.025), help="plane slope along x, px per px (see plane_reference_height)")
    plane_b: tuple[float, float] = setting((0.3, 0.4), help="plane slope along y, px per px (see plane_reference_height)")
    plane_c: tuple[float, float] = setting((15.0, 20.0), help="plane disparity at the top-left pixel, px")
    plane_reference_height: int | None = setting(
        480,
        minimum=1,
        help="a and b are per pixel of an image this many rows tall (scaled by this / H, so the plane spans the "
        "same disparities at any size); null: per pixel of the sample itself",
    )
    foreground_probability: float = setting(0.6, minimum=0, maximum=1, help="probability that a superpixel is foreground")
    foreground_offset: tuple[float, float] = setting(
        (0.0, 64.0), minimum=0, help="a foreground superpixel's disparity: its mean plane disparity + U[lo, hi], px"
    )
    d_max: float = setting(225.0, minimum=0, help="the disparity is clipped to [0, d_max], px (the paper's d_max)")
    fill: Literal["background", "black"] = setting("background", help="holes: a colour-transferred other image, or black")
    discontinuity: float = setting(
        DEFAULT_DISCONTINUITY, minimum=0, help="warp: disparity step, px, between adjacent pixels that separates surfaces"
    )
    views: tuple[float, ...] = setting(
        DEFAULT_VIEWS, minItems=1, help="baselines of the views to make, multiples of the disparity map (as mfs's views)"
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", check_views(self.views))
        check_ranges(self, "scale", "sigma", "min_size", "plane_a", "plane_b", "plane_c", "foreground_offset")


class SuperpixelDisparity(NamedTuple):
    """disparity: (H, W) float32, pixels, in [0, d_max]. labels: (H, W) int, superpixel of each
    pixel (0 .. n - 1). plane: (H, W) float32, pixels, the plane before clipping. foreground: (n,)
    bool. offsets: (n,) float64, pixels, each foreground superpixel's disparity minus its mean plane
    disparity (0 for background ones)."""

    disparity: np.ndarray
    labels: np.ndarray
    plane: np.ndarray
    foreground: np.ndarray
    offsets: np.ndarray


def plane_map(height: int, width: int, a: float, b: float, c: float, reference_height: int | None) -> np.ndarray:
    """(H, W) float32, pixels: d = k (a x + b y) + c at pixel (x, y), k = reference_height / H (1 if None)."""
    k = 1.0 if reference_height is None else reference_height / height
    xs = np.arange(width, dtype=np.float64)[None, :]
    ys = np.arange(height, dtype=np.float64)[:, None]
    return (k * (a * xs + b * ys) + c).astype(np.float32)


def superpixel_disparity(image: np.ndarray, rng: np.random.Generator, settings: SuperpixelSettings) -> SuperpixelDisparity:
    """Draw the segmentation, the plane and the foreground pieces of one sample.

    image: (H, W, 3) uint8, the left view. rng: the sample's generator. Background superpixels
    keep the plane; a foreground superpixel j takes mean(plane over j) + U[offset range]; the map
    is then clipped to [0, d_max]. Returns a ``SuperpixelDisparity``.
    """
    from skimage.segmentation import (
        felzenszwalb,  # the baselines extra: only this method needs it
    )

    image = as_rgb(image)
    height, width = image.shape[:2]
    labels = felzenszwalb(
        image,
        scale=rng.uniform(*settings.scale),
        sigma=rng.uniform(*settings.sigma),
        min_size=int(rng.integers(settings.min_size[0], settings.min_size[1] + 1)),
        channel_axis=-1,
    )
    plane = plane_map(
        height,
        width,
        rng.uniform(*settings.plane_a),
        rng.uniform(*settings.plane_b),
        rng.uniform(*settings.plane_c),
        settings.plane_reference_height,
    )
    count = int(labels.max()) + 1
    foreground = rng.random(count) < settings.foreground_probability
    offsets = np.where(foreground, rng.uniform(*settings.foreground_offset, count), 0.0)
    sizes = np.bincount(labels.ravel(), minlength=count)
    means = np.bincount(labels.ravel(), weights=plane.ravel(), minlength=count) / np.maximum(sizes, 1)
    pieces = (means + offsets).astype(np.float32)
    disparity = np.where(foreground[labels], pieces[labels], plane)
    return SuperpixelDisparity(np.clip(disparity, 0, settings.d_max).astype(np.float32), labels, plane, foreground, offsets)


def run_superpixels(
    image: np.ndarray, depth: np.ndarray, depth_kind: str, others: OtherImages, seed: int, settings: SuperpixelSettings
) -> SynthesisResult:
    """Random superpixels: the depth is not used. Forward warp and fill as in mfs (no sharpening:
    the map has no blurred edges). stats: scale 0.0 (no scale is drawn), flying fraction 0."""
    image = as_rgb(image)
    drawn = superpixel_disparity(image, np.random.default_rng(seed), settings)
    warp = warp_with_zbuffer(image, drawn.disparity, discontinuity=settings.discontinuity)
    background, source = others.draw(background_rng(seed)) if settings.fill == "background" else (None, None)
    filler = (
        None if background is None else BackgroundFill(background, image.shape[0], image.shape[1], image)
    )  # one for every view

    def fill(view: WarpResult) -> np.ndarray:
        return view.right if filler is None else filler(view.right, view.covered)

    stats = sample_stats(
        drawn.disparity, warp.covered, scale=0.0, collision_fraction=warp.collisions / drawn.disparity.size, fill=settings.fill
    )
    views = make_views(image, drawn.disparity, extra_baselines(settings.views), settings.discontinuity, fill, settings.fill)
    return SynthesisResult(
        right=fill(warp), disparity=drawn.disparity, covered=warp.covered, stats=stats, background=source, views=views
    )
