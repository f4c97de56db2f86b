"""Many views of one sample: the source image forward-warped by its one disparity, scaled per view.

A view's baseline ``b`` is a multiple of the sample's drawn scale: the source image is the view at
0, the sample's right view (``right.png``) the view at 1. With ``d`` the source's disparity (pixels,
positive: the right view sees a pixel shifted left), the view at ``b`` sees the source pixel ``x`` at
``x - b·d(x)``: ``b < 0`` is a view to the left of the source, ``0 < b < 1`` one in between, ``b > 1``
one beyond the right view. Every view comes from the one sharpened disparity and is filled from
the one fill source, so the views are consistent with each other.

Each view stores its own disparity at the unit baseline, ``d_b`` (the source disparity carried to
the view's pixel grid by the warp, 0 where no source pixel lands): any two views ``i``, ``j`` then
form a labelled pair, ``view_j[y, x - (b_j - b_i)·d_i(x)] = view_i[y, x]``, and the pixel disparity
of the pair with ``i`` on the left is ``(b_j - b_i)·d_i``.

The warp's z-buffer keeps the largest disparity (the nearest surface) of a rightward view. A view
to the left is the mirror image's rightward view, mirrored back: there too the nearer pixel wins.
The warp moves pixels by ``b·d`` but keeps disparities and its ``discontinuity`` at the unit
baseline, so that every view splits the same neighbours into separate surfaces (and a fill that
reads disparities, the depth-aware inpainting, decides alike in every view).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from mfsgen.synthesis.result import ExtraView as ExtraView  # the contract's, re-exported for the methods
from mfsgen.synthesis.shared import fill_stats
from mfsgen.synthesis.warp import WarpResult, warp_with_zbuffer

# The sample's right view (right.png): every multi-view sample has it.
RIGHT_BASELINE = 1.0
DEFAULT_VIEWS = (RIGHT_BASELINE,)
# Views beyond the right one a sample may have (each its own members and index columns).
MAX_EXTRA_VIEWS = 6

# What fills a view's holes: the view's warp (its right_disparity the view's own at the unit
# baseline) -> the filled image (H, W, 3) uint8. Made once per sample from its one fill source.
ViewFill = Callable[[WarpResult], np.ndarray]


def stored_baseline(baseline: float) -> float:
    """A baseline as the index stores it (float32, ``view{k}_baseline``), as the shortest decimal
    float32 reads back to it: -0.3 stays -0.3, 1/3 is 0.33333334. Views are looked up by these,
    so a baseline typed as the manifest has it finds its view, whichever record it was read from."""
    return float(str(np.float32(baseline)))


def check_views(views: Sequence[float]) -> tuple[float, ...]:
    """The baselines as floats; ValueError unless they are finite, distinct as stored (float32),
    non-zero (the source is the view at 0), include the right view 1.0 and at most
    ``MAX_EXTRA_VIEWS`` others."""
    values = tuple(float(v) for v in views)
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"views: baselines must be finite, got {list(values)}")
    stored = [stored_baseline(v) for v in values]
    if 0.0 in stored:
        raise ValueError("views: 0 is the source image itself (left.png), not a view to make")
    if len(set(stored)) != len(stored):
        twice = "twice" if len(set(values)) != len(values) else "twice as the index stores baselines (float32)"
        raise ValueError(f"views: lists a baseline {twice}: {list(values)}")
    if RIGHT_BASELINE not in values:
        raise ValueError(
            f"views: {list(values)} lacks 1.0, the sample's right view (right.png, the pair every loader and export reads); "
            "scale all views with max_disparity instead"
        )
    if len(values) - 1 > MAX_EXTRA_VIEWS:
        raise ValueError(f"views: at most {MAX_EXTRA_VIEWS} views besides 1.0, got {len(values) - 1}")
    return values


def extra_baselines(views: Sequence[float]) -> tuple[float, ...]:
    """The baselines of the views beyond the right one, in ascending order: view slot k (1-based)
    holds the k-th of them."""
    return tuple(sorted(v for v in views if v != RIGHT_BASELINE))


def make_views(
    image: np.ndarray, disparity: np.ndarray, baselines: Sequence[float], discontinuity: float, fill: ViewFill, fill_name: str
) -> tuple[ExtraView, ...]:
    """The views at ``baselines`` (none of them 0), in that order.

    image: (H, W, 3) uint8, the source. disparity: (H, W) float32, pixels, the source's (the
    sample's target). discontinuity: px, the warp's at the unit baseline. fill: fills a view's
    holes from the sample's one fill source. fill_name: the fill's name (``fill_stats``).
    """
    views = []
    for baseline in baselines:
        warp = warp_with_zbuffer(image, disparity, discontinuity=discontinuity, baseline=baseline, count_collisions=False)
        filled = float(fill_stats(fill_name, warp.covered)["filled_fraction"])
        hole_fraction = 1.0 - np.count_nonzero(warp.covered) / warp.covered.size
        views.append(ExtraView(baseline, fill(warp), warp.covered, warp.right_disparity, float(hole_fraction), filled))
    return tuple(views)
