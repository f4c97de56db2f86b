"""Random pasted shapes baseline (paper supplement "Random Pasted Shapes", after Mayer et al. 2018).

An affine warp with a small d_max is the background scene. On top of it, up to ``max_patches``
masked regions of other images are pasted on the left view, each one a fronto-parallel layer with
its own constant disparity, and pasted translated by that disparity on the right view. Layers are
pasted in increasing disparity, so each is nearer than everything it covers and the painter's
order is the z-order in both views and in the disparity map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import cv2
import numpy as np

from mfsgen.common.settings import setting
from mfsgen.synthesis.affine import TRAINING_CROP, AffineWarp, affine_warp, draw_shifts
from mfsgen.synthesis.fill import resize_to_canvas
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.shared import (
    OtherImages,
    background_rng,
    check_ranges,
    sample_stats,
)
from mfsgen.synthesis.warp import warp_with_zbuffer

KINDS = ("rectangle", "ellipse", "polygon", "thin")
BASE_LAYER = -1  # layer id of the affine background in the layer maps


@dataclass(frozen=True)
class PastedShapesSettings:
    """Settings of the random pasted shapes baseline (docs/synthesis.md, "Random pasted shapes").
    Ranges are [low, high]; x-like values are fractions of the width W, y-like of the height H."""

    method: Literal["pasted_shapes"] = "pasted_shapes"
    d_max: float = setting(50.0, minimum=0, help="d_max of the affine background warp, pixels (paper: 50)")
    top_larger_probability: float = setting(0.5, minimum=0, maximum=1, help="as in the affine baseline")
    min_size: tuple[int, int] | None = setting(
        TRAINING_CROP, minimum=1, help="(width, height), px, the sample is at least (as in the affine baseline)"
    )
    max_patches: int = setting(10, minimum=0, help="number of pasted regions ~ U{0, ..., max_patches}")
    shape_disparity_max: float = setting(
        225.0,
        minimum=0,
        help="each region's disparity ~ U[largest background disparity, shape_disparity_max], pixels "
        "(not in the paper: its d_max); nearer regions are pasted later",
    )
    box: tuple[float, float] = setting(
        (0.1, 0.9), minimum=0, maximum=1, help="rectangle bounds and shape centres: x ~ U[lo W, hi W], y ~ U[lo H, hi H]"
    )
    full_ellipse_probability: float = setting(0.75, minimum=0, maximum=1, help="partial ellipses are full with this p")
    ellipse_axes: tuple[float, float] = setting(
        (0.1, 0.9), minimum=0, help="partial ellipses: each half-axis (OpenCV's `axes`) ~ U[lo W, hi W]"
    )
    polygon_sides: tuple[int, int] = setting((3, 20), minimum=3, help="polygons: number of sides ~ U{lo, ..., hi}")
    polygon_spikiness: float = setting(0.8, minimum=0, maximum=1, help="polygons: radius std / mean radius")
    polygon_irregularity: float = setting(
        0.5, minimum=0, maximum=1, help="polygons: angular steps vary by up to this fraction of 2 pi / sides"
    )
    polygon_radius: tuple[float, float] = setting((0.01, 0.3), minimum=0, help="polygons: mean radius ~ U[lo W, hi W]")
    thin_minor: tuple[float, float] = setting((0.001, 0.025), minimum=0, help="thin objects: minor half-axis ~ U[lo H, hi H]")
    thin_major: tuple[float, float] = setting((0.1, 0.5), minimum=0, help="thin objects: major half-axis ~ U[lo W, hi W]")

    def __post_init__(self) -> None:
        check_ranges(self, "box", "ellipse_axes", "polygon_sides", "polygon_radius", "thin_minor", "thin_major")
        if self.shape_disparity_max < self.d_max:
            raise ValueError(
                f"setting shape_disparity_max ({self.shape_disparity_max}) must be >= d_max ({self.d_max}): "
                "regions are nearer than the background"
            )


@dataclass(frozen=True)
class Patch:
    """One pasted region. mask: (H, W) bool, where it is in the left view. disparity: pixels,
    constant. image: (H, W, 3) uint8, the other image on the canvas (its pixels under the mask are
    pasted). kind: one of ``KINDS``. source: the other image's path."""

    mask: np.ndarray
    disparity: float
    image: np.ndarray
    kind: str
    source: str


class PastedScene(NamedTuple):
    """left, right: (H, W, 3) uint8. disparity: (H, W) float32, pixels, left view. covered: (H, W)
    bool, right pixels whose content is the left pixel they correspond to (False: content the left
    view does not show, revealed behind a region or a region's part hidden in the left view).
    layer_left, layer_right: (H, W) int16, which layer each view shows (``BASE_LAYER`` or the
    patch's index). collision_fraction: left pixels hidden in the right view by a nearer layer."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    covered: np.ndarray
    layer_left: np.ndarray
    layer_right: np.ndarray
    collision_fraction: float


def _centre(rng: np.random.Generator, height: int, width: int, box: tuple[float, float]) -> tuple[int, int]:
    return round(rng.uniform(box[0] * width, box[1] * width)), round(rng.uniform(box[0] * height, box[1] * height))


def rectangle_mask(rng: np.random.Generator, height: int, width: int, settings: PastedShapesSettings) -> np.ndarray:
    """(H, W) bool: an axis-aligned rectangle, x bounds ~ U[lo W, hi W], y bounds ~ U[lo H, hi H]."""
    low, high = settings.box
    x0, x1 = np.rint(np.sort(rng.uniform(low * width, high * width, 2))).astype(int)
    y0, y1 = np.rint(np.sort(rng.uniform(low * height, high * height, 2))).astype(int)
    mask = np.zeros((height, width), bool)
    mask[y0 : y1 + 1, x0 : x1 + 1] = True
    return mask


def ellipse_mask(rng: np.random.Generator, height: int, width: int, settings: PastedShapesSettings) -> np.ndarray:
    """(H, W) bool: an ellipse, full with p = ``full_ellipse_probability``, else the sector between
    two angles ~ U[0, 360] (OpenCV fills it as a pie slice); rotation ~ U[0, 360]; half-axes ~ U[lo W, hi W]."""
    centre = _centre(rng, height, width, settings.box)
    start, end = (0.0, 360.0) if rng.random() < settings.full_ellipse_probability else tuple(rng.uniform(0, 360, 2))
    angle = rng.uniform(0, 360)
    axes = tuple(int(a) for a in np.rint(rng.uniform(settings.ellipse_axes[0] * width, settings.ellipse_axes[1] * width, 2)))
    mask = np.zeros((height, width), np.uint8)
    cv2.ellipse(mask, centre, axes, angle, min(start, end), max(start, end), 1, -1)
    return mask.astype(bool)


def polygon_vertices(
    rng: np.random.Generator, centre: tuple[float, float], mean_radius: float, sides: int, irregularity: float, spikiness: float
) -> np.ndarray:
    """(sides, 2) float64 vertices (x, y), pixels, of a random star-shaped polygon (Ounsworth 2020).

    Vertices go once around ``centre`` from a random angle; each angular step is
    U[(1 - irregularity), (1 + irregularity)] x 2 pi / sides, rescaled to sum to 2 pi; each radius
    is N(mean_radius, spikiness x mean_radius) clipped to [0, 2 mean_radius].
    """
    step = 2 * math.pi / sides
    steps = rng.uniform(step * (1 - irregularity), step * (1 + irregularity), sides)
    steps *= 2 * math.pi / steps.sum()
    angles = rng.uniform(0, 2 * math.pi) + np.concatenate(([0.0], np.cumsum(steps[:-1])))
    radii = np.clip(rng.normal(mean_radius, spikiness * mean_radius, sides), 0, 2 * mean_radius)
    return np.stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)], axis=1)


def polygon_mask(rng: np.random.Generator, height: int, width: int, settings: PastedShapesSettings) -> np.ndarray:
    """(H, W) bool: a ``polygon_vertices`` polygon, sides ~ U{lo..hi}, mean radius ~ U[lo W, hi W]."""
    centre = _centre(rng, height, width, settings.box)
    sides = int(rng.integers(settings.polygon_sides[0], settings.polygon_sides[1] + 1))
    radius = rng.uniform(settings.polygon_radius[0] * width, settings.polygon_radius[1] * width)
    vertices = polygon_vertices(rng, centre, radius, sides, settings.polygon_irregularity, settings.polygon_spikiness)
    mask = np.zeros((height, width), np.uint8)
    cv2.fillPoly(mask, [np.rint(vertices).astype(np.int32)], 1)
    return mask.astype(bool)


def thin_mask(rng: np.random.Generator, height: int, width: int, settings: PastedShapesSettings) -> np.ndarray:
    """(H, W) bool: a full ellipse, minor half-axis ~ U[lo H, hi H], major ~ U[lo W, hi W], rotation
    ~ U[0, 360]. A minor half-axis that rounds to 0 draws a 1 px wide line."""
    centre = _centre(rng, height, width, settings.box)
    angle = rng.uniform(0, 360)
    minor = round(rng.uniform(settings.thin_minor[0] * height, settings.thin_minor[1] * height))
    major = round(rng.uniform(settings.thin_major[0] * width, settings.thin_major[1] * width))
    mask = np.zeros((height, width), np.uint8)
    cv2.ellipse(mask, centre, (major, minor), angle, 0, 360, 1, -1)
    return mask.astype(bool)


_MASKS = {"rectangle": rectangle_mask, "ellipse": ellipse_mask, "polygon": polygon_mask, "thin": thin_mask}


def draw_patches(
    rng: np.random.Generator,
    others: OtherImages,
    others_rng: np.random.Generator,
    height: int,
    width: int,
    background_max: float,
    settings: PastedShapesSettings,
) -> list[Patch]:
    """The regions of one sample, in pasting order (increasing disparity).

    rng: the sample's generator (count, disparities, kinds, shapes). others / others_rng: where
    the regions' images come from, each resized to cover the height x width canvas. background_max:
    the largest disparity of the background, pixels: every disparity is drawn from
    U[background_max, shape_disparity_max], so each region is nearer than all it covers.
    """
    count = int(rng.integers(0, settings.max_patches + 1))
    disparities = np.sort(rng.uniform(background_max, settings.shape_disparity_max, count))
    patches = []
    for disparity in disparities:
        kind = KINDS[int(rng.integers(len(KINDS)))]
        mask = _MASKS[kind](rng, height, width, settings)
        other, source = others.draw(others_rng)
        patches.append(Patch(mask, float(disparity), resize_to_canvas(other, height, width), kind, source))
    return patches


def paste(base: AffineWarp, patches: list[Patch]) -> PastedScene:
    """Paste ``patches``, in order, on the views of ``base``: later patches cover earlier ones.

    Left: the patch's image under its mask. Right: the patch's image translated left by its
    disparity (linear interpolation at the exact position, the core's warp kernel) under the mask
    translated the same way (nearest pixel: right pixel t shows the patch when the mask holds at
    the left pixel nearest t + d). Returns a ``PastedScene``.
    """
    left, right, disparity = base.left.copy(), base.right.copy(), base.disparity.copy()
    height, width = disparity.shape
    layer_left = np.full((height, width), BASE_LAYER, np.int16)
    layer_right = np.full((height, width), BASE_LAYER, np.int16)
    right_disparity = disparity.copy()  # the base's rows are constant: the same in both views
    columns = np.arange(width)
    for index, patch in enumerate(patches):
        if patch.mask.shape != (height, width) or patch.image.shape != (height, width, 3):
            raise ValueError(
                f"patch {index} must be {(height, width)} like the base, got mask {patch.mask.shape}, image {patch.image.shape}"
            )
        rows = np.flatnonzero(patch.mask.any(axis=1))
        if rows.size == 0:
            continue
        band = slice(rows[0], rows[-1] + 1)  # only the rows the region spans: views, written in place
        mask = patch.mask[band]
        left[band][mask] = patch.image[band][mask]
        disparity[band][mask] = patch.disparity
        layer_left[band][mask] = index
        shifted = warp_with_zbuffer(patch.image[band], np.full(mask.shape, patch.disparity, np.float32), count_collisions=False)
        source = np.floor(columns + patch.disparity + 0.5).astype(np.int64)
        mask_right = mask[:, np.minimum(source, width - 1)] & (source < width) & shifted.covered
        right[band][mask_right] = shifted.right[mask_right]
        layer_right[band][mask_right] = index
        right_disparity[band][mask_right] = patch.disparity
    # A right pixel shows its left pixel when both interpolation taps at t + d show the same layer.
    position = columns[None, :] + right_disparity.astype(np.float64)
    tap0 = np.floor(position).astype(np.int64)
    tap1 = np.where(position > tap0, tap0 + 1, tap0)
    inside = tap1 < width
    tap0, tap1 = np.minimum(tap0, width - 1), np.minimum(tap1, width - 1)
    ys = np.arange(height)[:, None]
    covered = inside & (layer_left[ys, tap0] == layer_right) & (layer_left[ys, tap1] == layer_right)
    # A left pixel is hidden when its nearest right pixel shows another layer.
    target = np.floor(columns[None, :] - disparity.astype(np.float64) + 0.5).astype(np.int64)
    lands = target >= 0
    hidden = lands & (layer_right[ys, np.maximum(target, 0)] != layer_left)
    return PastedScene(left, right, disparity, covered, layer_left, layer_right, float(np.count_nonzero(hidden) / hidden.size))


def run_pasted_shapes(
    image: np.ndarray, depth: np.ndarray, depth_kind: str, others: OtherImages, seed: int, settings: PastedShapesSettings
) -> SynthesisResult:
    """Random pasted shapes: the depth is not used; the regions' images come from ``others``.
    stats: scale = the background's max(s_top, s_bottom); flying fraction 0. ``left`` is the
    cropped input with the regions pasted; background is None (no hole fill: holes in the right
    view show the scene's own hidden layers, and ``covered`` is False there)."""
    rng = np.random.default_rng(seed)
    s_top, s_bottom = draw_shifts(rng, settings.d_max, settings.top_larger_probability)
    base = affine_warp(image, s_top, s_bottom, settings.min_size)
    height, width = base.disparity.shape
    patches = draw_patches(rng, others, background_rng(seed), height, width, max(s_top, s_bottom), settings)
    scene = paste(base, patches)
    stats = sample_stats(
        scene.disparity, scene.covered, scale=max(s_top, s_bottom), collision_fraction=scene.collision_fraction, fill="scene"
    )
    return SynthesisResult(right=scene.right, disparity=scene.disparity, covered=scene.covered, stats=stats, left=scene.left)
