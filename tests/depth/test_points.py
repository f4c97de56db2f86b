"""Affine point maps: the z shift and focal length that make them a camera's points."""

from __future__ import annotations

import numpy as np
import pytest

from mfsgen.depth.points import PointMapError, points_to_inverse_depth, recover_shift_and_focal, view_plane_uv


def camera_points(depth: np.ndarray, focal: float) -> np.ndarray:
    """(H, W, 3) points that a pinhole camera of ``focal`` half diagonals sees at ``depth``."""
    height, width = depth.shape
    u, v = view_plane_uv(width, height)
    return np.stack([u[None, :] * depth / focal, v[:, None] * depth / focal, depth], axis=2)


def scene(height: int = 90, width: int = 120) -> np.ndarray:
    """A slanted floor and a box in front of it, metres."""
    depth = np.repeat(np.linspace(8.0, 2.0, height)[:, None], width, axis=1)
    depth[30:60, 40:80] = 1.5
    return depth


def test_view_plane_coordinates_span_half_diagonals():
    u, v = view_plane_uv(4, 3)
    np.testing.assert_allclose(u, [-0.6, -0.2, 0.2, 0.6])  # (i + 0.5 - 2) / 2.5
    np.testing.assert_allclose(v, [-0.4, 0.0, 0.4])
    # The image's corner, half a pixel (0.2) beyond the last centre, is one half diagonal out.
    assert np.hypot(u[-1] + 0.2, v[-1] + 0.2) == pytest.approx(1.0)


@pytest.mark.parametrize(("shift", "focal"), [(0.0, 1.0), (-1.2, 0.6), (3.0, 2.5), (-7.9, 1.4)])
def test_shift_and_focal_are_recovered(shift, focal):
    depth = scene()
    points = camera_points(depth, focal)
    points[..., 2] -= shift  # what the network gives: z without the shift
    found_shift, found_focal = recover_shift_and_focal(points, np.ones(depth.shape, bool))
    assert found_shift == pytest.approx(shift, abs=1e-6) and found_focal == pytest.approx(focal, rel=1e-6)


def test_inverse_depth_is_metric_and_masked_pixels_are_infinitely_far():
    depth = scene()
    points = camera_points(depth, 1.1)
    points[..., 2] -= 0.7
    points[:10] = np.nan  # what a network may put where it has no point
    mask = np.ones(depth.shape, np.float32)
    mask[:, :5] = 0.2
    inverse, focal_px = points_to_inverse_depth(points, mask, scale=2.0)
    valid = np.isfinite(points).all(axis=2) & (mask > 0.5)
    np.testing.assert_allclose(inverse[valid], 1 / (2.0 * depth[valid]), rtol=1e-5)
    assert (inverse[~valid] == 0).all() and inverse.dtype == np.float32
    assert focal_px == pytest.approx(1.1 * np.hypot(120, 90) / 2, rel=1e-5)


@pytest.mark.parametrize(
    ("mask", "scale", "message"),
    [
        (np.zeros((90, 120)), None, "fewer than two valid pixels"),
        (None, 0.0, "metric scale must be positive"),
        (None, float("nan"), "metric scale must be positive"),
    ],
)
def test_unusable_point_maps_raise(mask, scale, message):
    with pytest.raises(PointMapError, match=message):
        points_to_inverse_depth(camera_points(scene(), 1.0), mask, scale)


def test_points_behind_every_camera_raise():
    points = camera_points(scene(), 1.0)
    points[..., :2] *= -1  # mirrored: no camera in front of them projects them onto their pixels
    with pytest.raises(PointMapError, match="no camera in front"):
        recover_shift_and_focal(points, np.ones((90, 120), bool))
