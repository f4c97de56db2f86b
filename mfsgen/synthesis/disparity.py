"""Monocular network output -> disparity in pixels (paper §3.1).

Every kind of model output is first made a finite, non-negative relative inverse depth (or, for
``"disparity"``, a finite non-negative pixel disparity); then it is normalised and multiplied by a
random scale ``s``, so that the largest disparity of a sample is ``s`` pixels. Metric depth can
instead follow the scene's geometry (rule ``"metric"``): d = f B / Z with a sampled baseline B.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np

from mfsgen.common.arrays import as_map
from mfsgen.depth.kinds import to_inverse_depth

ScaleRule = Literal["paper", "released", "width", "zerostereo", "metric"]
Normalise = Literal["max", "minmax"]
FocalRule = Literal["auto", "exif", "fov"]
FocalSource = Literal["model", "exif", "fov"]

SCALE_RULES: tuple[str, ...] = get_args(ScaleRule)
# Rules whose range is in fractions of the image width.
WIDTH_RULES: tuple[str, ...] = ("width", "zerostereo")
DISPARITY_NORMALISATIONS: tuple[str, ...] = get_args(Normalise)
FOCAL_RULES: tuple[str, ...] = get_args(FocalRule)

# Default ranges of s per rule. "width" and "zerostereo" are in fractions of the image width.
DEFAULT_RANGES: dict[str, tuple[float, float]] = {
    "paper": (50.0, 225.0),
    "released": (50.0, 192.0),
    "width": (0.05, 0.15),
    "zerostereo": (0.05, 0.15),
    # Metric: bounds on the largest disparity f B / Z_min (pixels), not a range to draw from.
    "metric": (1.0, 225.0),
}
# Stereo baseline range for rule "metric", metres: a RealSense-like 5 cm to KITTI's 54 cm.
DEFAULT_BASELINE = (0.05, 0.55)
# Horizontal field of view assumed for rule "metric" when the depth source gives no focal length.
DEFAULT_FOV_DEGREES = 60.0
# The released code's rare large scale: U[1.05 hi, 1.15 hi] (201.6-220.8 for hi = 192), p = 0.01.
RELEASED_TAIL_PROBABILITY = 0.01
RELEASED_TAIL = (1.05, 1.15)
# Width rule: with p = 0.1 each, s falls in a tail below [lo/2, lo] or above [hi, 1.5 hi].
WIDTH_TAIL_PROBABILITY = 0.1
WIDTH_TAIL_BELOW = 0.5
WIDTH_TAIL_ABOVE = 1.5
# ZeroStereo's rule (github.com/Windsrain/ZeroStereo, util/util.py::generate_disparity, MIT): the
# range is centre a ± half-width b, the tails are one b wide, (min(a - 2b, 0.01), a - b) below and
# (a + b, a + 2b) above, each with p = 0.1: (0, 0.05) W and (0.15, 0.20) W for the default range.
ZEROSTEREO_TAIL_FLOOR = 0.01


def _check_range(bounds: tuple[float, float]) -> tuple[float, float]:
    values = tuple(bounds)
    if len(values) != 2 or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in values):
        raise ValueError(f"max_disparity must be a pair of finite numbers (low, high), got {bounds!r}")
    low, high = float(values[0]), float(values[1])
    if not 0 < low <= high:
        raise ValueError(f"max_disparity must satisfy 0 < low <= high, got ({low}, {high})")
    return low, high


def sample_scale(
    rng: np.random.Generator,
    width: int,
    rule: ScaleRule = "paper",
    max_disparity: tuple[float, float] | None = None,
) -> float:
    """Draw the largest disparity ``s`` of a sample, in pixels.

    rng: the sample's generator (one or two draws). width: image width in pixels.
    rule:
      * ``"paper"``: s ~ U[lo, hi], default (50, 225).
      * ``"released"``: s ~ U[lo, hi], default (50, 192); with p = 0.01 instead
        s ~ U[1.05 hi, 1.15 hi] (201.6-220.8 px by default).
      * ``"width"``: (lo, hi) are fractions of ``width``, default (0.05, 0.15); s ~ U[lo, hi] W with
        p = 0.8, U[lo/2, lo] W with p = 0.1, U[hi, 1.5 hi] W with p = 0.1.
      * ``"zerostereo"``: ZeroStereo's (``width_tails``): as ``"width"`` but with tails one
        half-range wide, U[0, 0.05] W and U[0.15, 0.20] W for the default (0.05, 0.15).
    max_disparity: (lo, hi) replacing the rule's default range (fractions of the width for
    ``"width"`` and ``"zerostereo"``, pixels otherwise).
    """
    if rule not in SCALE_RULES:
        raise ValueError(f"unknown scale rule {rule!r}; expected one of {SCALE_RULES}")
    if rule == "metric":
        raise ValueError("rule 'metric' draws a baseline, not a scale: use disparity_from_metric_depth")
    if not width > 0:
        raise ValueError(f"width must be positive, got {width}")
    low, high = _check_range(DEFAULT_RANGES[rule] if max_disparity is None else max_disparity)
    if rule == "paper":
        return float(rng.uniform(low, high))
    if rule == "released":
        if rng.random() < RELEASED_TAIL_PROBABILITY:
            return float(rng.uniform(RELEASED_TAIL[0] * high, RELEASED_TAIL[1] * high))
        return float(rng.uniform(low, high))
    if high > 1:
        raise ValueError(f"max_disparity for rule {rule!r} is a fraction of the width (<= 1), got {high}")
    below, above = width_tails(rule, low, high)
    pick = rng.random()
    if pick < WIDTH_TAIL_PROBABILITY:
        low, high = below
    elif pick < 2 * WIDTH_TAIL_PROBABILITY:
        low, high = above
    return float(rng.uniform(low, high) * width)


def width_tails(rule: ScaleRule, low: float, high: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """The two tails (each drawn with p = 0.1) of a width-relative rule's range (low, high).

    Fractions of the width in and out. ``"width"``: (low/2, low) and (high, 1.5 high).
    ``"zerostereo"``: with a = (low + high)/2 and b = (high - low)/2 as in ZeroStereo's
    ``generate_disparity``, (min(a - 2b, 0.01), a - b) and (a + b, a + 2b); the lower bound is
    kept >= 0 (ZeroStereo's own range gives exactly 0; a wider one would give a negative s).
    These are the tails its code writes; its released data have none (its tail branches assign a
    misspelt variable: docs/synthesis.md).
    """
    if rule == "width":
        return (WIDTH_TAIL_BELOW * low, low), (high, WIDTH_TAIL_ABOVE * high)
    if rule != "zerostereo":
        raise ValueError(f"rule {rule!r} is not width-relative; expected one of {WIDTH_RULES}")
    centre, half = (low + high) / 2, (high - low) / 2
    return (max(0.0, min(centre - 2 * half, ZEROSTEREO_TAIL_FLOOR)), low), (high, centre + 2 * half)


def disparity_from_inverse_depth(inverse_depth: np.ndarray, scale: float, normalise: Normalise = "max") -> np.ndarray:
    """Relative inverse depth -> disparity whose largest value is ``scale``.

    inverse_depth: (H, W) finite, >= 0 (the output of ``to_inverse_depth``). scale: s, pixels.
    normalise:
      * ``"max"`` (the paper's D = s Z_max / Z): d = s x / max(x); far pixels keep d > 0.
      * ``"minmax"``: d = s (x - min) / (max - min); the farthest pixel gets d = 0.
    A flat map (no relative depth) becomes a fronto-parallel plane at d = s under both.
    Returns (H, W) float32, pixels, in [0, s].
    """
    values = as_map(inverse_depth, "inverse_depth").astype(np.float32, copy=False)
    if not (np.isfinite(scale) and scale >= 0):
        raise ValueError(f"scale must be finite and >= 0, got {scale}")
    if normalise not in DISPARITY_NORMALISATIONS:
        raise ValueError(f"unknown normalisation {normalise!r}; expected one of {DISPARITY_NORMALISATIONS}")
    low, high = float(values.min()), float(values.max())
    if not (np.isfinite(low) and np.isfinite(high)) or low < 0:
        raise ValueError("inverse_depth must be finite and >= 0; convert model output with to_inverse_depth")
    if low == high:
        return np.full(values.shape, scale, dtype=np.float32)
    factor = np.float32(scale / (high - low if normalise == "minmax" else high))
    disparity = (values - np.float32(low)) * factor if normalise == "minmax" else values * factor
    # float32 rounding can put the maximum a hair above s, which is documented as the maximum.
    return np.minimum(disparity, np.float32(scale), out=disparity)


def focal_from_fov(width: int, fov_degrees: float) -> float:
    """Focal length in pixels of a pinhole camera ``width`` pixels wide with that horizontal FOV."""
    if not 0 < fov_degrees < 180:
        raise ValueError(f"field of view must be in (0, 180) degrees, got {fov_degrees}")
    return float(width / 2 / np.tan(np.radians(fov_degrees) / 2))


def choose_focal(
    rule: FocalRule,
    width: int,
    fov_degrees: float,
    model_focal_px: float | None = None,
    exif_focal_px: float | None = None,
) -> tuple[float, FocalSource]:
    """The focal length rule ``metric`` uses, pixels of a ``width``-pixel-wide image, and its source.

    rule ``auto``: the depth model's (a metric model's depth is metric for the focal length it
    gives or assumes, so f B / Z holds with that pair: Metric3D's depth scales with its canonical
    focal), else the image's EXIF, else the ``fov_degrees`` pinhole. ``exif``: EXIF, else the
    field of view, ignoring the model's. ``fov``: the field of view always. model_focal_px,
    exif_focal_px: pixels of this image, None where there is none.
    """
    if rule not in FOCAL_RULES:
        raise ValueError(f"unknown focal rule {rule!r}; expected one of {FOCAL_RULES}")
    if rule == "auto" and model_focal_px is not None:
        return float(model_focal_px), "model"
    if rule in ("auto", "exif") and exif_focal_px is not None:
        return float(exif_focal_px), "exif"
    return focal_from_fov(width, fov_degrees), "fov"


def disparity_from_metric_depth(
    depth: np.ndarray,
    focal_px: float,
    baseline: float,
    max_disparity: tuple[float, float] | None = None,
) -> tuple[np.ndarray, float]:
    """Metric depth -> the disparity of a rectified stereo pair, d = f B / Z.

    depth: (H, W) real, metres (invalid values as for ``to_inverse_depth(..., "metric_depth")``:
    +inf is infinitely far, d = 0). focal_px: f, pixels at this map's resolution. baseline: B,
    metres. max_disparity: (lo, hi) pixels, default (1, 225): when the largest disparity f B / Z_min
    falls outside, the baseline is scaled so that it becomes hi (or lo) - the pair a narrower (or
    wider) rig would have taken, so the geometry stays consistent. A scene entirely at infinity
    stays at d = 0.
    Returns ((H, W) float32 disparity, pixels; the baseline actually used, metres).
    """
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise ValueError(f"focal length must be a positive number of pixels, got {focal_px}")
    if not (np.isfinite(baseline) and baseline > 0):
        raise ValueError(f"baseline must be a positive number of metres, got {baseline}")
    low, high = _check_range(DEFAULT_RANGES["metric"] if max_disparity is None else max_disparity)
    inverse = to_inverse_depth(depth, "metric_depth")  # 1/m
    largest = float(inverse.max()) * focal_px * baseline
    if largest > high:
        baseline *= high / largest
    elif 0 < largest < low:
        baseline *= low / largest
    disparity = inverse * np.float32(focal_px * baseline)
    if largest > 0:
        # float32 rounding can put the maximum a hair above the bound it was scaled to.
        np.minimum(disparity, np.float32(min(max(largest, low), high)), out=disparity)
    return disparity, float(baseline)
