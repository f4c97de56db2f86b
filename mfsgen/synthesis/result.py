"""What a synthesis method makes: the contract between synthesis and the steps after it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# A per-sample statistic: a float, the boolean ``all_flying`` or a text (``fill``, ``focal_source``).
Stat = float | bool | str

# Float statistics of each sample; with the boolean all_flying they are columns of the index.
STATS_COLUMNS = (
    "scale",
    "disp_min",
    "disp_max",
    "disp_mean",
    "flying_fraction",
    "hole_fraction",
    "collision_fraction",
    "filled_fraction",
)
# What made the right view's uncovered pixels (a text column of the index): the fill's name.
FILL_TEXT_KEYS = ("fill",)
# The per-sample statistics every method reports, in the index's column order.
STAT_KEYS = (*STATS_COLUMNS, "all_flying", *FILL_TEXT_KEYS)
# Added by mfs's rule "metric" only (index columns, null otherwise): the baseline (m) and focal
# length (px),
METRIC_STAT_KEYS = ("baseline", "focal_px")
# and where the focal length came from (``model``, ``exif`` or ``fov``: a text column).
METRIC_TEXT_KEYS = ("focal_source",)


@dataclass
class ExtraView:
    """One extra view of a sample.

    baseline: multiple of the drawn scale (0 is the source, 1 the right view). image: (H, W, 3)
    uint8, filled. covered: (H, W) bool, pixels a warped source pixel reached. disparity: (H, W)
    float32, pixels at the unit baseline, seen from this view (0 where not covered).
    hole_fraction, filled_fraction: as the sample's (``fill_stats``), for this view.
    """

    baseline: float
    image: np.ndarray
    covered: np.ndarray
    disparity: np.ndarray
    hole_fraction: float
    filled_fraction: float


@dataclass
class SynthesisResult:
    """right: (H, W, 3) uint8, the synthetic right view. disparity: (H, W) float32, pixels, the
    training target (left view, sharpened). covered: (H, W) bool, right-view pixels reached by warped
    left pixels (False where filled). stats: the per-sample statistics, keys ``STAT_KEYS`` (rule
    metric adds ``METRIC_STAT_KEYS`` and ``METRIC_TEXT_KEYS``).
    background: source of the other image the holes were filled from (None: none used).
    left: the left view to store when the method changes it (a crop, pasted regions); None: the
    input image as it is. right_disparity: (H, W) float32 px, the disparity seen from the right
    view (0 where no left pixel lands), when the method computes it (None: the encode step warps
    the disparity to get it)."""

    right: np.ndarray
    disparity: np.ndarray
    covered: np.ndarray
    stats: dict[str, Stat]
    background: str | None = None
    left: np.ndarray | None = None
    right_disparity: np.ndarray | None = None
    views: tuple[ExtraView, ...] = ()
