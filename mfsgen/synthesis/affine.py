"""Affine warps baseline (paper supplement "Affine Warps"; after DeTone et al.).

The right view is the left image sheared horizontally: row y moves left by a disparity that is
linear in y, from ``s_top`` on the first row to ``s_bottom`` on the last. The right view's right
border strip has no source pixels; both views are cropped to the columns every row covers, which
leaves the disparity values unchanged (same columns in both views, no vertical crop).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import cv2
import numpy as np

from mfsgen.common.arrays import as_rgb
from mfsgen.common.failures import SampleError
from mfsgen.common.settings import setting
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.shared import OtherImages, sample_stats
from mfsgen.synthesis.warp import warp_with_zbuffer

TRAINING_CROP = (608, 320)  # (width, height) the paper trains on


@dataclass(frozen=True)
class AffineSettings:
    """Settings of the affine warps baseline (docs/synthesis.md, "Affine warps")."""

    method: Literal["affine"] = "affine"
    d_max: float = setting(
        225.0, minimum=0, help="the larger of s_top, s_bottom is drawn from U[0, d_max], pixels (the paper's d_max)"
    )
    top_larger_probability: float = setting(
        0.5, minimum=0, maximum=1, help="probability that s_top ~ U[0, d_max] and s_bottom ~ U[0, s_top] (else the reverse)"
    )
    min_size: tuple[int, int] | None = setting(
        TRAINING_CROP,
        minimum=1,
        help="(width, height), px, the cropped sample is at least: a smaller one is made from the input "
        "scaled up isotropically before warping; null keeps the input's scale (samples lose up to d_max columns)",
    )


class AffineWarp(NamedTuple):
    """left, right: (h, w, 3) uint8, both views after the crop. disparity: (h, w) float32, pixels,
    left view, linear in y and constant along each row. covered: (h, w) bool, right pixels whose
    source t + d(y) lies in the cropped left view; the rest (a strip of about d(y) columns on the
    right) show real content that the left view's crop cut off, as a real right camera sees past the
    left one's right edge: not black, but with no left pixel to match. s_top, s_bottom: the
    disparity of the first and last row, pixels."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    covered: np.ndarray
    s_top: float
    s_bottom: float


def draw_shifts(rng: np.random.Generator, d_max: float, top_larger_probability: float = 0.5) -> tuple[float, float]:
    """(s_top, s_bottom), pixels: with p = ``top_larger_probability`` s_top ~ U[0, d_max] and
    s_bottom ~ U[0, s_top]; otherwise s_bottom ~ U[0, d_max] and s_top ~ U[0, s_bottom]."""
    top_larger = rng.random() < top_larger_probability
    larger = rng.uniform(0.0, d_max)
    smaller = rng.uniform(0.0, larger)
    return (larger, smaller) if top_larger else (smaller, larger)


def row_disparity(height: int, s_top: float, s_bottom: float) -> np.ndarray:
    """(height,) float32, pixels: linear from ``s_top`` on row 0 to ``s_bottom`` on row height - 1
    (pixel centres, so the map's range is exactly [min, max] of the two)."""
    if height == 1:
        return np.array([s_top], np.float32)
    return np.linspace(s_top, s_bottom, height, dtype=np.float64).astype(np.float32)


def prescale(width: int, height: int, crop: int, min_size: tuple[int, int] | None) -> float:
    """Isotropic factor (>= 1) that keeps a ``width`` x ``height`` image at least ``min_size``
    (width, height) after ``crop`` columns are cut off; 1 when ``min_size`` is None."""
    if min_size is None:
        return 1.0
    return max(1.0, (min_size[0] + crop) / width, min_size[1] / height)


def affine_warp(image: np.ndarray, s_top: float, s_bottom: float, min_size: tuple[int, int] | None = TRAINING_CROP) -> AffineWarp:
    """Shear ``image`` into a right view and crop both views to the columns with no black border.

    image: (H, W, 3) uint8, the left view. s_top, s_bottom: >= 0, pixels. The crop cuts
    m = ceil(max(s_top, s_bottom)) columns on the right of both views (row y's right view has
    sources up to column W - 1 - d(y)). With ``min_size`` the image is first scaled up by
    ``prescale`` (linear interpolation) so the result is at least that size; the shifts stay pixels
    of the result. Resampling is linear at exact float positions (the core's warp kernel, whose
    colours are within 0.53 grey levels of exact; cv2.remap quantises positions to 1/32 px).
    Returns an ``AffineWarp``. Raises SampleError ``synthesis.too_narrow`` when, without
    ``min_size``, the crop would leave no column.
    """
    image = as_rgb(image)
    if not (math.isfinite(s_top) and math.isfinite(s_bottom) and s_top >= 0 and s_bottom >= 0):
        raise ValueError(f"shifts must be finite and >= 0, got s_top={s_top}, s_bottom={s_bottom}")
    height, width = image.shape[:2]
    crop = math.ceil(max(s_top, s_bottom))
    factor = prescale(width, height, crop, min_size)
    if factor > 1:
        width, height = math.ceil(width * factor), math.ceil(height * factor)
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)
    if crop >= width:
        raise SampleError("synthesis.too_narrow", f"an affine shift of {crop} px leaves nothing of a {width} px wide image")
    disparity = np.repeat(row_disparity(height, s_top, s_bottom)[:, None], width, axis=1)
    warp = warp_with_zbuffer(image, disparity, count_collisions=False)
    kept = width - crop
    return AffineWarp(
        left=np.ascontiguousarray(image[:, :kept]),
        right=np.ascontiguousarray(warp.right[:, :kept]),
        disparity=np.ascontiguousarray(disparity[:, :kept]),
        covered=warp.covered[:, :kept] & (np.arange(kept)[None, :] + disparity[:, :kept] <= kept - 1),
        s_top=float(s_top),
        s_bottom=float(s_bottom),
    )


def run_affine(
    image: np.ndarray, depth: np.ndarray, depth_kind: str, others: OtherImages, seed: int, settings: AffineSettings
) -> SynthesisResult:
    """Affine warps: the depth and the other images are not used. The crop leaves no black border;
    ``covered`` is False only where the right view sees past the cropped left view (``AffineWarp``),
    and hole_fraction is that strip's share (warped from beyond the crop: true content, so the
    fill is ``scene``, nothing invented). stats: scale = max(s_top, s_bottom), flying and
    collision fractions 0. The result's ``left`` is the cropped (maybe scaled) input."""
    rng = np.random.default_rng(seed)
    s_top, s_bottom = draw_shifts(rng, settings.d_max, settings.top_larger_probability)
    warp = affine_warp(image, s_top, s_bottom, settings.min_size)
    stats = sample_stats(warp.disparity, warp.covered, scale=max(s_top, s_bottom), fill="scene")
    return SynthesisResult(right=warp.right, disparity=warp.disparity, covered=warp.covered, stats=stats, left=warp.left)
