"""Forward warp of the left image to the right view, x_r = x_l - d (paper §3.2).

Each image row is a chain of samples at x_l - d(x_l). Neighbouring samples whose disparities differ
by at most ``discontinuity`` pixels lie on one surface: the right-view pixels between them are
linearly interpolated (colour and disparity), which makes a constant shift exactly a linear
resampling and stretches slanted surfaces without cracks. Across a larger difference the surfaces
are separate and the pixels between them are holes (disocclusions), unless another surface lands
there, as are right pixels no sample reaches at all (the right border strip). Where several
candidates reach one right pixel, the largest disparity (nearest) wins: a per-row z-buffer, O(H W),
with no special case for adjacent columns. (A candidate sampling the left image at u has disparity
u - x_r, so the winner is also the one sampling furthest right.)

Where a surface ends over a farther one (at a discontinuity, or where it folds away), its end pixel
also covers the half pixel beyond its centre that its footprint spans: right pixels already reached
within that half pixel take the end pixel's colour if it is nearer. Without this the farther
surface shows through half a pixel too far at every occluding edge, which is where most of the
error on a real pair came from (docs/synthesis.md, "Warp fidelity").

Colours are rounded to nearest, never truncated, so a constant image stays exactly constant, and
coverage is returned explicitly: black content is never mistaken for a hole.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from mfsgen.common.arrays import as_disparity_map, as_rgb

DEFAULT_DISCONTINUITY = 2.0


class WarpResult(NamedTuple):
    """right: (H, W, 3) uint8, 0 where not covered. covered: (H, W) bool, right-view pixels reached
    by warped left pixels. right_disparity: (H, W) float32 pixels, disparity seen from the right view
    (0 where not covered). collisions: number of left pixels hidden in the right view by a nearer
    surface (landing inside the view where the winner is more than ``discontinuity`` px nearer);
    0 when the warp was asked not to count them."""

    right: np.ndarray
    covered: np.ndarray
    right_disparity: np.ndarray
    collisions: int


# Interpolation weights in fixed point: 12 bits keep the colour within 0.53 grey levels of exact
# linear interpolation (0.5 of it rounding) and make the colour pass integer-only.
_WEIGHT_BITS = 12
_ONE = 1 << _WEIGHT_BITS
_HALF = _ONE >> 1


@njit(cache=True, nogil=True)
def _warp_rows(image, disparity, discontinuity, scale, count_collisions, right, covered, right_disparity):
    """The warp of every row (``warp_with_zbuffer``'s arrays filled in place); returns the
    number of collisions (0 unless ``count_collisions``: a pass of its own over every row). One
    z-buffer, reused by each row: the stages below fill it in turn."""
    height, width = disparity.shape
    depth = np.empty(width, np.float64)  # z-buffer: disparity of the current winner
    source = np.empty(width, np.int32)  # left-image column the winner interpolates from ...
    weight = np.empty(width, np.int32)  # ... and its weight towards the next column, in 1/_ONE
    ends = np.empty(width, np.int32)  # columns where a visible surface ends: +x starts, -x - 1 stops
    collisions = 0
    for y in range(height):
        row = disparity[y]
        depth[:] = -np.inf
        n_ends = _splat_row(row, discontinuity, scale, depth, source, weight, ends)
        _cover_surface_ends(row, scale, ends, n_ends, depth, source, weight)
        _shade_row(image[y], depth, source, weight, right[y], covered[y], right_disparity[y])
        if count_collisions:
            collisions += _row_collisions(row, scale, depth, discontinuity)
    return collisions


@njit(cache=True, nogil=True)
def _splat_row(row, discontinuity, scale, depth, source, weight, ends):
    """Every sample of one row into the z-buffer (depth, source, weight), as the module says:
    joined segments interpolated, isolated samples on their nearest pixel. Writes the row's
    surface ends into ``ends`` (+x: a visible surface starts at x, -x - 1: it stops) and returns
    how many there are."""
    width = row.shape[0]
    joined_left = False
    forward_left = False  # the segment (x - 1, x) is joined and faces the right camera
    n_ends = 0
    d1 = np.float64(row[0])
    for x in range(width):
        d0 = d1
        p0 = x - scale * d0
        joined_right = False
        if x + 1 < width:
            d1 = np.float64(row[x + 1])
            # NaN fails the comparison: a pixel without disparity joins no surface
            joined_right = abs(d1 - d0) <= discontinuity and math.isfinite(d0) and math.isfinite(d1)
        if not math.isfinite(d0):
            pass  # no disparity (e.g. invalid ground truth): the pixel is not warped
        elif joined_right:
            # Right-view pixels on the closed segment [p0, p1] between this sample and the next;
            # none when p1 < p0 (the surface folds back, facing away from the right camera).
            # Inline, not a helper: one call per pixel made the warp 1.5-1.9x slower (per row: as fast).
            p1 = x + 1 - scale * d1
            span = p1 - p0
            first = max(math.ceil(p0), 0)
            last = min(math.floor(p1), width - 1)
            if span > 0:
                inverse_span = 1.0 / span
                for t in range(first, last + 1):
                    w = (t - p0) * inverse_span
                    z = d0 + w * (d1 - d0)
                    if z > depth[t]:
                        depth[t] = z
                        source[t] = x
                        weight[t] = np.int32(w * _ONE + 0.5)
            elif first == last and d1 > depth[first]:
                # span == 0 (d1 = d0 + 1): both samples land on one pixel; the nearer, x + 1, wins.
                depth[first] = d1
                source[first] = x
                weight[first] = _ONE
        elif not joined_left and 0 <= math.floor(p0 + 0.5) < width:
            # An isolated sample (a surface one pixel wide, e.g. a pole) has no neighbour to
            # interpolate with: it lands on its nearest pixel rather than vanishing.
            t = math.floor(p0 + 0.5)
            if d0 > depth[t]:
                depth[t] = d0
                source[t] = x
                weight[t] = 0
        joined_left = joined_right
        forward_right = joined_right and scale * (d1 - d0) < 1
        if forward_left != forward_right and 0 < x < width - 1:
            ends[n_ends] = x if forward_right else -x - 1
            n_ends += 1
        forward_left = forward_right
    return n_ends


@njit(cache=True, nogil=True)
def _cover_surface_ends(row, scale, ends, n_ends, depth, source, weight):
    """A pixel's footprint reaches half a pixel either side of its centre. Where a visible surface
    (a run of segments facing the right camera) ends over a farther surface, at a discontinuity
    or a fold, its end pixel hides the farther one up to half a pixel beyond its centre; segments
    alone stop at the centre and let the farther surface show through there (docs/synthesis.md,
    "Warp fidelity"). Only pixels already reached (by every segment of the row) are re-tested, so
    holes and the border strip keep their geometry; the image border is no surface end."""
    width = depth.shape[0]
    for i in range(n_ends):
        starts = ends[i] >= 0
        x = ends[i] if starts else -ends[i] - 1
        d = np.float64(row[x])
        p = x - scale * d
        t = math.ceil(p - 0.5) if starts else math.floor(p + 0.5)  # the open side
        if 0 <= t < width and (t < p if starts else t > p) and depth[t] != -np.inf and d > depth[t]:
            depth[t] = d
            source[t] = x
            weight[t] = 0


@njit(cache=True, nogil=True)
def _shade_row(pixels, depth, source, weight, out, covered, right_disparity):
    """One right-view row from its z-buffer: each reached pixel's colour interpolated from the
    left row ``pixels`` (integer-only, rounded half up), its coverage and disparity; 0 elsewhere."""
    for t in range(depth.shape[0]):
        z = depth[t]
        if z == -np.inf:
            covered[t] = False
            right_disparity[t] = 0.0
            for c in range(3):
                out[t, c] = 0
            continue
        covered[t] = True
        right_disparity[t] = z
        x0 = source[t]
        w = weight[t]
        x1 = x0 + 1 if w > 0 else x0
        for c in range(3):
            a = np.int32(pixels[x0, c])
            b = np.int32(pixels[x1, c])
            out[t, c] = np.uint8((a * (_ONE - w) + b * w + _HALF) >> _WEIGHT_BITS)  # rounds half up


@njit(cache=True, nogil=True)
def _row_collisions(row, scale, depth, discontinuity):
    """Left pixels of one row that land inside the view where the winner is more than
    ``discontinuity`` px nearer."""
    width = depth.shape[0]
    collisions = 0
    for x in range(width):
        d = np.float64(row[x])
        if not math.isfinite(d):
            continue
        t = math.floor(x - scale * d + 0.5)
        if 0 <= t < width and depth[t] > d + discontinuity:
            collisions += 1
    return collisions


def _check_inputs(image: np.ndarray, disparity: np.ndarray, discontinuity: float) -> tuple[np.ndarray, np.ndarray]:
    image = as_rgb(image)
    disparity = np.asarray(disparity)
    if disparity.shape != image.shape[:2]:
        raise ValueError(f"disparity must be (H, W) = {image.shape[:2]}, got shape {disparity.shape}")
    disparity = as_disparity_map(disparity, allow_invalid=True)
    if not (math.isfinite(discontinuity) and discontinuity >= 0):
        raise ValueError(f"discontinuity must be finite and >= 0, got {discontinuity}")
    return image, disparity


def warp_with_zbuffer(
    image: np.ndarray,
    disparity: np.ndarray,
    *,
    discontinuity: float = DEFAULT_DISCONTINUITY,
    baseline: float = 1.0,
    count_collisions: bool = True,
) -> WarpResult:
    """Forward-warp ``image`` by ``disparity`` with z-buffered collisions.

    image: (H, W, 3) uint8, the left view. disparity: (H, W) real, pixels, left view (any sign;
    larger is nearer); NaN or ±inf marks a pixel without disparity (invalid ground truth, as in
    Middlebury or KITTI maps), which is not warped. discontinuity: largest disparity difference, pixels, between
    horizontally adjacent left pixels that still counts as one surface. baseline: the view to make,
    x' = x - baseline·d (non-zero; 1: the right view). Disparities and the discontinuity stay in
    the units of ``disparity``: the returned right-view disparity is ``disparity`` carried to the
    view, and neighbours are one surface in every view alike. A negative baseline, a view on the
    left, is the mirror image's warp mirrored back (the nearer surface still wins), through
    mirrored views of the arrays rather than copies. count_collisions: False skips counting them
    (a sixth of the warp's time), for callers that do not report them.
    Returns a ``WarpResult`` (right image, coverage, right-view disparity, collision count).
    """
    if not (math.isfinite(baseline) and baseline != 0):
        raise ValueError(f"baseline must be finite and non-zero, got {baseline}")
    image, disparity = _check_inputs(image, disparity, discontinuity)
    height, width = disparity.shape
    right = np.empty((height, width, 3), dtype=np.uint8)
    covered = np.empty((height, width), dtype=np.bool_)
    right_disparity = np.empty((height, width), dtype=np.float32)
    arrays: list[np.ndarray] = [image, disparity, right, covered, right_disparity]
    if baseline < 0:
        arrays = [array[:, ::-1] for array in arrays]
    source, source_disparity, *outputs = arrays
    scale = float(abs(baseline))
    collisions = _warp_rows(source, source_disparity, float(discontinuity), scale, count_collisions, *outputs)
    return WarpResult(right, covered, right_disparity, int(collisions))


def forward_warp(
    image: np.ndarray, disparity: np.ndarray, *, discontinuity: float = DEFAULT_DISCONTINUITY
) -> tuple[np.ndarray, np.ndarray]:
    """Synthesize the right view: each left pixel moves to x_r = x_l - d.

    image: (H, W, 3) uint8. disparity: (H, W) float32 (any real dtype), pixels, left view; NaN/inf
    pixels (no disparity) are not warped.
    Returns (right (H, W, 3) uint8, covered (H, W) bool). Uncovered pixels (holes) are 0 in
    ``right``; use ``covered``, never the colour, to find them. See ``warp_with_zbuffer``.
    """
    result = warp_with_zbuffer(image, disparity, discontinuity=discontinuity, count_collisions=False)
    return result.right, result.covered


def left_occlusion(
    disparity: np.ndarray, right_disparity: np.ndarray, covered: np.ndarray, discontinuity: float = DEFAULT_DISCONTINUITY
) -> np.ndarray:
    """Left-view pixels the right view does not see: (H, W) bool, True where occluded.

    disparity: (H, W) float32 px, left view. right_disparity, covered: the warp's right-view
    disparity and coverage (``warp_with_zbuffer``). A left pixel at x lands at x - d: it is
    occluded when that lies outside the image, or when the right view there shows another surface:
    one whose disparity differs by more than ``discontinuity`` px (the warp's own rule for separate
    surfaces; nearer, in nearly every case: the surface that hides it).
    """
    disparity = as_disparity_map(disparity, allow_invalid=True)
    height, width = disparity.shape
    target = np.arange(width, dtype=np.float32)[None, :] - disparity
    outside = ~np.isfinite(target) | (target < -0.5) | (target > width - 0.5)
    column = np.clip(np.rint(np.nan_to_num(target)), 0, width - 1).astype(np.intp)
    seen = np.take_along_axis(right_disparity, column, axis=1)
    reached = np.take_along_axis(covered, column, axis=1)
    return outside | ~reached | (np.abs(seen - disparity) > discontinuity)
