"""Depth sharpening: flying pixels take the disparity of the nearest solid pixel (paper §3.3).

Mono networks blur depth edges; warped, the blurred band scatters "flying pixels" between the two
surfaces. Pixels whose Sobel edge response exceeds a threshold (3 px by default) are flying, and each
takes the disparity of the nearest non-flying pixel, which turns a blurred edge into a step.
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from mfsgen.common.arrays import as_disparity_map

# OpenCV's 3x3 Sobel uses [1, 2, 1] smoothing (sum 4) where skimage uses [1, 2, 1] / 4, and the
# magnitude is sqrt((Gx^2 + Gy^2) / 2): both factors fold into one constant.
_SKIMAGE_DIVISOR = 4.0 * np.sqrt(2.0)
_SOBEL_TO_SKIMAGE = np.float32(1.0 / _SKIMAGE_DIVISOR)
# scipy.ndimage's "reflect" (d c b a | a b c d), which skimage.filters.sobel uses by default.
_BORDER = cv2.BORDER_REFLECT
# ZeroStereo's optional pre-dilation: a 3x3 ellipse (a cross), once.
_DILATION_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def sobel_magnitude(disparity: np.ndarray) -> np.ndarray:
    """Sobel edge response, numerically skimage.filters.sobel: sqrt((Gx^2 + Gy^2) / 2).

    disparity: (H, W) real, pixels. Gx, Gy use [1, 0, -1] differences and [1, 2, 1] / 4 smoothing with
    "reflect" borders, so a ramp of slope g px/px responds sqrt(2) g and an ideal step of D px
    responds D / sqrt(2) on both adjacent pixels.
    Returns (H, W) float32, pixels.
    """
    return _sobel(as_disparity_map(disparity))


def _sobel(values: np.ndarray) -> np.ndarray:
    """`sobel_magnitude` of an already checked (H, W) float32 map."""
    gx = cv2.Sobel(values, cv2.CV_32F, 1, 0, ksize=3, borderType=_BORDER)
    gy = cv2.Sobel(values, cv2.CV_32F, 0, 1, ksize=3, borderType=_BORDER)
    magnitude: np.ndarray = cv2.magnitude(gx, gy)  # float32, as gx and gy
    magnitude *= _SOBEL_TO_SKIMAGE
    return magnitude


@njit(cache=True, nogil=True)
def _flying_rows(values, limit, flying):
    """flying[y, x] = Gx^2 + Gy^2 > limit, with OpenCV's 3x3 Sobel sums (before its factors) and
    reflected borders (at distance one, reflecting is repeating the edge pixel). Interior columns
    are a loop of their own, free of border tests, so that it vectorizes."""
    height, width = values.shape
    for y in range(height):
        above = values[max(y - 1, 0)]
        row = values[y]
        below = values[min(y + 1, height - 1)]
        out = flying[y]
        for x in range(1, width - 1):
            gx = (
                (np.float64(above[x + 1]) - np.float64(above[x - 1]))
                + 2.0 * (np.float64(row[x + 1]) - np.float64(row[x - 1]))
                + (np.float64(below[x + 1]) - np.float64(below[x - 1]))
            )
            gy = (
                (np.float64(below[x - 1]) - np.float64(above[x - 1]))
                + 2.0 * (np.float64(below[x]) - np.float64(above[x]))
                + (np.float64(below[x + 1]) - np.float64(above[x + 1]))
            )
            out[x] = gx * gx + gy * gy > limit
        for x in (0, width - 1):
            left, right = max(x - 1, 0), min(x + 1, width - 1)
            gx = (
                (np.float64(above[right]) - np.float64(above[left]))
                + 2.0 * (np.float64(row[right]) - np.float64(row[left]))
                + (np.float64(below[right]) - np.float64(below[left]))
            )
            gy = (
                (np.float64(below[left]) - np.float64(above[left]))
                + 2.0 * (np.float64(below[x]) - np.float64(above[x]))
                + (np.float64(below[right]) - np.float64(above[right]))
            )
            out[x] = gx * gx + gy * gy > limit


def flying_pixels(disparity: np.ndarray, threshold: float) -> np.ndarray:
    """Pixels whose Sobel response exceeds ``threshold``: ``sobel_magnitude(disparity) > threshold``.

    disparity: (H, W) real, finite, pixels. threshold: pixels, finite, >= 0.
    One fused pass (4x faster than the three OpenCV passes of ``sobel_magnitude``): the squared
    sums are compared in float64 with (threshold times the divisor of ``sobel_magnitude``)^2, so
    the two agree except within float32 rounding of the threshold.
    Returns (H, W) bool.
    """
    if not (np.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"sharpen threshold must be finite and >= 0, got {threshold}")
    return _flying(as_disparity_map(disparity), threshold)


def _flying(values: np.ndarray, threshold: float) -> np.ndarray:
    """`flying_pixels` of an already checked (H, W) float32 map and threshold."""
    flying = np.empty(values.shape, np.bool_)
    _flying_rows(values, (float(threshold) * _SKIMAGE_DIVISOR) ** 2, flying)
    return flying


# The exact search for each flying pixel's nearest solid pixel runs when at most this fraction of
# the pixels fly (thin bands along blurred edges: then it takes a fraction of the distance
# transform's millisecond; over a sixth of the pixels both cost the same, ~2.4 ms at 640x480) ...
SEARCH_MAX_FRACTION = 0.02
# ... looks this far (px) ...
SEARCH_RADIUS = 8
# ... and gives up, for the distance transform, after visiting this many pixels per flying pixel
# on average (thin bands need ~50): regions too wide for it cost about 0.4 ms at 640x480.
SEARCH_VISITS_PER_PIXEL = 64


@njit(cache=True, nogil=True)
def _copy_nearest_solid(flying, values, out, max_radius, budget):
    """For each flying pixel in raster order, out[y, x] = values at its nearest (Euclidean) solid
    pixel, searching square rings of growing radius until no farther ring can hold a nearer one
    (ties: the first found). Returns False, leaving ``out`` partly written, when some pixel has no
    solid pixel within ``max_radius`` or the search visited more than ``budget`` pixels."""
    height, width = flying.shape
    visited = 0
    for y in range(height):
        for x in range(width):
            if not flying[y, x]:
                continue
            best, best_y, best_x = (2 * max_radius + 1) ** 2, -1, -1
            for r in range(1, max_radius + 1):
                top, bottom, left, right = y - r, y + r, x - r, x + r
                for cx in range(max(left, 0), min(right, width - 1) + 1):
                    distance = (cx - x) ** 2 + r * r
                    if top >= 0 and not flying[top, cx] and distance < best:
                        best, best_y, best_x = distance, top, cx
                    if bottom < height and not flying[bottom, cx] and distance < best:
                        best, best_y, best_x = distance, bottom, cx
                for cy in range(max(top + 1, 0), min(bottom - 1, height - 1) + 1):
                    distance = (cy - y) ** 2 + r * r
                    if left >= 0 and not flying[cy, left] and distance < best:
                        best, best_y, best_x = distance, cy, left
                    if right < width and not flying[cy, right] and distance < best:
                        best, best_y, best_x = distance, cy, right
                visited += 8 * r
                if best <= (r + 1) ** 2:  # every pixel of the rings beyond is at least r + 1 away
                    break
            if best > (max_radius + 1) ** 2 or visited > budget:
                return False
            out[y, x] = values[best_y, best_x]
    return True


def _copy_nearest_by_transform(flying: np.ndarray, values: np.ndarray, out: np.ndarray) -> None:
    """`_copy_nearest_solid` for any flying region, from OpenCV's 5x5 L2 distance transform with
    labels (distances within 2 % of exact: nearly equidistant solid pixels may swap)."""
    # Every flying pixel gets the label of its nearest zero (solid) pixel. OpenCV numbers the zero
    # pixels 1, 2, ... in raster order (tests/synthesis/test_sharpen.py checks it), so label k is the k-th solid
    # pixel; working on the flying pixels' flat indices keeps the gathers small.
    _, labels = cv2.distanceTransformWithLabels(flying.view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    flying_index = np.flatnonzero(flying)
    solid_index = np.flatnonzero(~flying)
    nearest = solid_index[labels.ravel()[flying_index] - 1]
    out.ravel()[flying_index] = values.ravel()[nearest]


def sharpen(disparity: np.ndarray, threshold: float = 3.0, dilate: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Replace flying pixels by the disparity of the nearest non-flying pixel.

    disparity: (H, W) real, finite, pixels. threshold: Sobel response (``sobel_magnitude``, pixels)
    above which a pixel is flying. dilate: first dilate the map with a 3x3 ellipse (grows the near
    side of every edge by one pixel, as ZeroStereo does).
    Nearest is Euclidean in image space. Where few pixels fly (thin bands along blurred edges,
    ``SEARCH_MAX_FRACTION``) each finds its exact nearest solid pixel by a local search (within
    ``SEARCH_RADIUS`` px, ties to the first found); otherwise, or where the bands are too wide for
    the search, OpenCV's 5x5 L2 distance transform with labels gives it, whose distances are
    within 2 % of exact, so that there nearly equidistant surfaces may swap.
    Returns (sharpened (H, W) float32 pixels, flying (H, W) bool). When every pixel is flying there
    is no solid pixel to copy from: the input is returned unchanged (not dilated) with an all-True
    mask.
    """
    original = as_disparity_map(disparity)
    if not (np.isfinite(threshold) and threshold >= 0):
        raise ValueError(f"sharpen threshold must be finite and >= 0, got {threshold}")
    values = cv2.dilate(original, _DILATION_KERNEL) if dilate else original
    flying = _flying(values, threshold)
    count = np.count_nonzero(flying)
    if count == flying.size:
        return original.copy(), flying
    sharpened = values.copy()
    if count == 0:
        return sharpened, flying
    searched = count <= SEARCH_MAX_FRACTION * flying.size and _copy_nearest_solid(
        flying, values, sharpened, SEARCH_RADIUS, SEARCH_VISITS_PER_PIXEL * count
    )
    if not searched:
        _copy_nearest_by_transform(flying, values, sharpened)
    return sharpened, flying
