"""Affine point maps -> depth and focal length (pure array work).

Some networks (MoGe-2) output a point map P = (x, y, z) per pixel that is the camera-space point
up to a shift t of z (and, without a metric head, a scale s): the camera point is s (x, y, z + t).
A pinhole camera with its principal point at the image centre then sees pixel (u, v) at
(u, v) = f (x, y) / (z + t), with u, v measured from the centre in units of half the image
diagonal. Neither f nor t is in the graph's output; :func:`recover_shift_and_focal` finds the
pair that makes the points project onto their pixels best.
"""

from __future__ import annotations

import numpy as np

# Points used for the solve: evenly spread over the valid pixels (the fit has two unknowns).
SOLVE_POINTS = 4096
# Shift search: t = -min(z) + delta, delta over this many decades either side of the z range.
SHIFT_DECADES = 4
SHIFT_GRID = 81
GOLDEN_STEPS = 60
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0


class PointMapError(ValueError):
    """A point map from which no depth can be recovered (no valid pixel, no camera fits)."""


def view_plane_uv(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u (W,), v (H,)) from the image centre, in half image diagonals."""
    half_diagonal = np.hypot(width, height) / 2.0
    u = (np.arange(width, dtype=np.float64) + 0.5 - width / 2.0) / half_diagonal
    v = (np.arange(height, dtype=np.float64) + 0.5 - height / 2.0) / half_diagonal
    return u, v


def _residual(delta: float, xy: np.ndarray, z0: np.ndarray, uv: np.ndarray) -> tuple[float, float]:
    """(sum of squared reprojection errors, best focal) for the shift that puts the nearest sampled
    point at ``delta``; z0 = z - min(z) >= 0, so every depth z0 + delta is positive."""
    projected = xy / (z0 + delta)[:, None]
    focal = float(np.sum(projected * uv) / np.sum(projected * projected))
    return float(np.sum((focal * projected - uv) ** 2)), focal


def recover_shift_and_focal(points: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """The z shift t and focal length f (half image diagonals) of an affine point map.

    points: (H, W, 3) float, x right, y down, z forward. valid: (H, W) bool, pixels to fit.
    Minimises sum |f (x, y) / (z + t) - (u, v)|^2 over up to ``SOLVE_POINTS`` valid pixels: f in
    closed form for each t, t by a grid over log(min depth) refined by golden-section search.
    Raises PointMapError when no pixel is valid or no camera in front of the points fits.
    """
    height, width = valid.shape
    rows, cols = np.nonzero(valid)
    if rows.size < 2:
        raise PointMapError("the point map has fewer than two valid pixels")
    pick = np.linspace(0, rows.size - 1, min(rows.size, SOLVE_POINTS)).astype(np.int64)
    rows, cols = rows[pick], cols[pick]
    u, v = view_plane_uv(width, height)
    uv = np.stack([u[cols], v[rows]], axis=1)
    sampled = points[rows, cols].astype(np.float64)
    xy, z = sampled[:, :2], sampled[:, 2]
    z_min = float(z.min())
    z0 = z - z_min
    span = max(float(z0.max()), abs(z_min), 1e-12)
    logs = np.linspace(np.log(span) - SHIFT_DECADES * np.log(10), np.log(span) + SHIFT_DECADES * np.log(10), SHIFT_GRID)
    errors = [_residual(float(np.exp(s)), xy, z0, uv)[0] for s in logs]
    best = int(np.argmin(errors))
    low, high = logs[max(best - 1, 0)], logs[min(best + 1, SHIFT_GRID - 1)]
    for _ in range(GOLDEN_STEPS):
        a, b = high - _GOLDEN * (high - low), low + _GOLDEN * (high - low)
        if _residual(float(np.exp(a)), xy, z0, uv)[0] < _residual(float(np.exp(b)), xy, z0, uv)[0]:
            high = b
        else:
            low = a
    delta = float(np.exp((low + high) / 2))
    _, focal = _residual(delta, xy, z0, uv)
    if not (np.isfinite(focal) and focal > 0):
        raise PointMapError(f"no camera in front of the points fits the point map (focal {focal:g})")
    return delta - z_min, focal


def points_to_inverse_depth(
    points: np.ndarray, mask: np.ndarray | None = None, scale: float | None = None
) -> tuple[np.ndarray, float]:
    """An affine point map -> (inverse depth, focal length in pixels of the map).

    points: (H, W, 3) float, the network's map. mask: (H, W) float in [0, 1], > 0.5 where the
    network has a point (None: everywhere). scale: the network's metric scale s (None: 1, relative
    depth). Returns ((H, W) float32 1 / (s (z + t)), 1/m for a metric scale, 0 where the mask is off
    or the shifted depth is not positive, i.e. infinitely far, like the sky; f in pixels of this
    map). Raises PointMapError (no valid pixel, no fit, a scale that is not positive).
    """
    points = np.asarray(points)
    if points.ndim != 3 or points.shape[2] != 3:
        raise PointMapError(f"a point map is (H, W, 3), got shape {points.shape}")
    valid = np.isfinite(points).all(axis=2)
    if mask is not None:
        valid &= np.asarray(mask) > 0.5
    if scale is not None and not (np.isfinite(scale) and scale > 0):
        raise PointMapError(f"the metric scale must be positive, got {scale}")
    shift, focal = recover_shift_and_focal(points, valid)
    depth = (points[..., 2].astype(np.float64) + shift) * (1.0 if scale is None else float(scale))
    valid &= depth > 0
    inverse = np.zeros(depth.shape, np.float32)
    inverse[valid] = 1.0 / depth[valid]
    height, width = valid.shape
    return inverse, focal * float(np.hypot(width, height)) / 2.0
