import math

import cv2
import numpy as np
import pytest
import scipy.ndimage as ndi
import skimage.data

import mfsgen
from mfsgen.synthesis.warp import forward_warp, warp_with_zbuffer


def smooth_image(height=48, width=96, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.random((height, width, 3)).astype(np.float32) * 255
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 3) * 3 - 255, 0, 255).astype(np.uint8)


def textured_image(height=32, width=80, seed=1):
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def nearest_zbuffer_warp(image, disparity):
    """Reference baseline: each left pixel to round(x - d); the largest disparity wins."""
    height, width = disparity.shape
    ys, xs = np.indices((height, width))
    target = np.rint(xs - disparity).astype(np.int64)
    inside = (target >= 0) & (target < width)
    key = (ys * width + target)[inside]
    depth = disparity[inside]
    source = np.flatnonzero(inside)
    order = np.lexsort((depth, key))  # by target, then disparity ascending
    key, depth, source = key[order], depth[order], source[order]
    winner = np.r_[key[1:] != key[:-1], True]
    right = np.zeros((height * width, 3), np.uint8)
    covered = np.zeros(height * width, bool)
    right_disparity = np.zeros(height * width, np.float32)
    right[key[winner]] = image.reshape(-1, 3)[source[winner]]
    covered[key[winner]] = True
    right_disparity[key[winner]] = depth[winner]
    return right.reshape(height, width, 3), covered.reshape(height, width), right_disparity.reshape(height, width)


def reference_warp_row(pixels, row, discontinuity):
    """Brute force of the documented semantics for one row: every right pixel on a closed segment
    between adjacent joined samples gets the linear interpolation; isolated samples hit only an
    exact pixel; the largest interpolated disparity wins."""
    width = len(row)
    best = [(-math.inf, None)] * width
    candidates = []
    for x in range(width):
        d0 = float(row[x])
        joined_right = x + 1 < width and abs(float(row[x + 1]) - d0) <= discontinuity
        joined_left = x > 0 and abs(float(row[x - 1]) - d0) <= discontinuity
        if joined_right:
            d1 = float(row[x + 1])
            p0, p1 = x - d0, x + 1 - d1
            for t in range(width):
                if p0 <= t <= p1:
                    w = (t - p0) / (p1 - p0) if p1 > p0 else 1.0
                    candidates.append((t, d0 + w * (d1 - d0), pixels[x] * (1 - w) + pixels[x + 1] * w))
        elif not joined_left and float(x - d0).is_integer() and 0 <= x - d0 < width:
            candidates.append((int(x - d0), d0, pixels[x].astype(float)))
    for t, z, colour in candidates:
        if z > best[t][0]:
            best[t] = (z, colour)

    # Footprints: the end sample of a run of forward-facing segments (image borders excepted) covers
    # already reached pixels within half a pixel beyond its centre, on its open side, if nearer.
    def forward(x):
        return (
            0 <= x < width - 1
            and abs(float(row[x + 1]) - float(row[x])) <= discontinuity
            and float(row[x + 1]) - float(row[x]) < 1
        )

    for x in range(1, width - 1):
        d0 = float(row[x])
        if forward(x) == forward(x - 1):
            continue
        side = -1 if forward(x) else 1
        for t in range(width):
            beyond = side * (t - (x - d0))
            if 0 < beyond <= 0.5 and best[t][1] is not None and d0 > best[t][0]:
                best[t] = (d0, pixels[x].astype(float))
    return best


def test_public_api_is_exported():
    assert mfsgen.forward_warp is forward_warp


def test_integer_constant_shift_is_exact():
    image = textured_image()
    shift = 7
    right, covered = forward_warp(image, np.full(image.shape[:2], shift, np.float32))
    width = image.shape[1]
    np.testing.assert_array_equal(right[:, : width - shift], image[:, shift:])
    assert covered[:, : width - shift].all() and not covered[:, width - shift :].any()
    assert (right[:, width - shift :] == 0).all()


def test_fractional_constant_shift_matches_bilinear_resampling():
    image = smooth_image()
    height, width = image.shape[:2]
    shift = 10.37
    result = warp_with_zbuffer(image, np.full((height, width), shift, np.float32))
    xs = np.arange(width) + shift
    expected = np.stack(
        [np.stack([np.interp(xs, np.arange(width), image[y, :, c]) for c in range(3)], -1) for y in range(height)]
    )
    covered = result.covered
    # Sampling x + 10.37 needs columns up to x + 11: the last 11 columns are the border hole.
    assert covered[:, : width - 11].all() and not covered[:, width - 11 :].any()
    assert np.abs(result.right[covered].astype(float) - expected[covered]).max() <= 1.0
    np.testing.assert_allclose(result.right_disparity[covered], shift, rtol=1e-6)


@pytest.mark.parametrize("shift", [0.0, 0.25, 0.5, 3.999, 10.37, 31.5])
def test_constant_image_stays_exactly_constant(shift):
    image = np.full((16, 64, 3), (200, 17, 93), np.uint8)
    right, covered = forward_warp(image, np.full((16, 64), shift, np.float32))
    assert covered.any()
    assert (right[covered] == (200, 17, 93)).all()


def test_constant_image_under_smooth_disparity_has_no_bias():
    image = np.full((32, 96, 3), 128, np.uint8)
    xs = np.linspace(0, 6 * np.pi, 96)
    disparity = np.tile((20 + 8 * np.sin(xs)).astype(np.float32), (32, 1))
    right, covered = forward_warp(image, disparity)
    assert (right[covered] == 128).all()


@pytest.mark.parametrize(("near", "far"), [(30.0, 10.0), (23.4, 8.7)])
def test_foreground_plane_occludes_with_hole_where_geometry_says(near, far):
    height, width, start, stop = 20, 120, 50, 80  # foreground columns [start, stop) in rows 5..14
    image = textured_image(height, width)
    disparity = np.full((height, width), far, np.float32)
    disparity[5:15, start:stop] = near
    result = warp_with_zbuffer(image, disparity)
    t = np.arange(width)
    # Foreground samples span [start - near, stop - 1 - near]; background resumes at stop - far;
    # the right border is reached up to width - 1 - far.
    disoccluded = (t > stop - 1 - near) & (t < stop - far)
    border = t > width - 1 - far
    np.testing.assert_array_equal(result.covered[5:15], np.tile(~(disoccluded | border), (10, 1)))
    np.testing.assert_array_equal(result.covered[:5], np.tile(~border, (5, 1)))
    on_foreground = (t >= start - near) & (t <= stop - 1 - near)
    np.testing.assert_allclose(result.right_disparity[5:15][:, on_foreground], near, rtol=1e-6)
    if float(near).is_integer() and float(far).is_integer():
        np.testing.assert_array_equal(result.right[5:15][:, on_foreground], image[5:15, start:stop][:, : on_foreground.sum()])
        # The background columns [start - (near - far), start) are hidden behind the foreground.
        assert result.collisions == 10 * int(near - far)


def test_adjacent_column_collision_nearer_wins():
    image = textured_image(4, 40)
    disparity = np.full((4, 40), 5.0, np.float32)
    disparity[:, 20:] = 6.0  # columns 19 (d = 5) and 20 (d = 6) both land on column 14
    right, covered = forward_warp(image, disparity)
    np.testing.assert_array_equal(right[:, 14], image[:, 20])
    np.testing.assert_array_equal(right[:, 13], image[:, 18])
    np.testing.assert_array_equal(right[:, 15], image[:, 21])
    assert covered[:, :34].all()


@pytest.mark.parametrize("seed", range(6))
def test_kernel_matches_brute_force_reference(seed):
    rng = np.random.default_rng(seed)
    width = 40
    # Piecewise surfaces with slopes, steps and exact integer landings.
    row = np.repeat(rng.integers(0, 12, 8), 5).astype(np.float32) + rng.choice([0.0, 0.5, 0.37], width).astype(np.float32)
    row += np.linspace(0, rng.uniform(-4, 4), width).astype(np.float32)
    image = textured_image(1, width, seed)
    result = warp_with_zbuffer(image, row[None, :], discontinuity=1.5)
    reference = reference_warp_row(image[0].astype(float), row, 1.5)
    for t, (z, colour) in enumerate(reference):
        assert result.covered[0, t] == (colour is not None)
        if colour is not None:
            assert result.right_disparity[0, t] == pytest.approx(z, abs=1e-4)
            assert np.abs(result.right[0, t] - colour).max() <= 0.53 + 1e-9


def test_black_pixels_are_preserved_and_not_holes():
    image = textured_image(10, 50)
    image[:, 20:30] = 0
    right, covered = forward_warp(image, np.full((10, 50), 4.0, np.float32))
    assert covered[:, 16:26].all()
    assert (right[:, 16:26] == 0).all()
    assert not covered[:, 46:].any()


def test_slanted_surface_is_stretched_without_cracks():
    image = smooth_image(8, 100)
    disparity = np.tile(np.linspace(60, 0, 100, dtype=np.float32), (8, 1))  # slope -0.6 px/px
    result = warp_with_zbuffer(image, disparity)
    assert result.covered.all()
    assert result.collisions == 0  # one surface: nothing hides behind anything


def test_surface_facing_away_is_hidden():
    image = textured_image(1, 40)
    disparity = np.zeros((1, 40), np.float32)
    disparity[0, 20:] = 1.5 * np.arange(20)  # lands right to left, 20 -> 10.5: seen from behind
    result = warp_with_zbuffer(image, disparity)
    np.testing.assert_array_equal(result.right[0, 11:20], image[0, 11:20])
    assert (result.right_disparity[0, 11:20] == 0).all()


def test_discontinuity_separates_surfaces():
    image = textured_image(1, 30)
    disparity = np.zeros((1, 30), np.float32)
    disparity[0, :15] = 3.0  # a 3 px step down at column 15: right pixels 12..14 lie between
    _, joined = forward_warp(image, disparity, discontinuity=3.0)
    _, separate = forward_warp(image, disparity, discontinuity=2.0)
    assert joined[0, 12:15].all()
    assert not separate[0, 12:15].any()


def research_style_warp(image, disparity):
    """The released code's warp as the paper's released code describe it (written from that text): a left pixel is
    occluded when a pixel to its right lands at or left of it; the others are splatted onto the two
    nearest right pixels with linear weights, and each right pixel is the weighted mean (rounded)."""
    height, width = disparity.shape
    target = np.arange(width)[None, :] - disparity.astype(np.float64)
    nearest_right = np.minimum.accumulate(target[:, ::-1], axis=1)[:, ::-1]
    visible = np.ones((height, width), bool)
    visible[:, :-1] = nearest_right[:, 1:] > target[:, :-1]
    rows = np.broadcast_to(np.arange(height)[:, None], (height, width))[visible]
    position, colours = target[visible], image[visible].astype(np.float64)
    low = np.floor(position).astype(np.int64)
    total = np.zeros((height * width, 3))
    weights = np.zeros(height * width)
    for column, weight in ((low, 1 - (position - low)), (low + 1, position - low)):
        inside = (column >= 0) & (column < width) & (weight > 0)
        key = rows[inside] * width + column[inside]
        weights += np.bincount(key, weight[inside], height * width)
        for c in range(3):
            total[:, c] += np.bincount(key, weight[inside] * colours[inside, c], height * width)
    covered = weights > 0
    right = np.zeros((height * width, 3), np.uint8)
    right[covered] = np.rint(total[covered] / weights[covered, None])
    return right.reshape(height, width, 3), covered.reshape(height, width)


def bias_corrected_mae(warped, real, mask):
    """Mean absolute error after removing the per-channel mean difference (the Motorcycle pair has an
    exposure offset: the real right view is ~1.4 grey levels darker)."""
    difference = warped.astype(np.float64)[mask] - real.astype(np.float64)[mask]
    return float(np.abs(difference - difference.mean(axis=0)).mean())


def test_motorcycle_real_pair_bias_corrected_error(capsys):
    """docs/synthesis.md, "Warp fidelity": the true disparity (holes filled from the nearest valid pixel), compared where all
    warps cover the right view and the ground truth is valid; research code 4.00 there."""
    left, right, ground_truth = skimage.data.stereo_motorcycle()
    valid = np.isfinite(ground_truth)
    rows, cols = ndi.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    disparity = ground_truth[rows, cols].astype(np.float32)
    ours = warp_with_zbuffer(left, disparity)
    nearest, nearest_covered, _ = nearest_zbuffer_warp(left, disparity)
    research, research_covered = research_style_warp(left, disparity)
    covisible = ours.covered & nearest_covered & research_covered & valid
    assert covisible.mean() > 0.75
    errors = {
        name: bias_corrected_mae(image, right, covisible)
        for name, image in (("mfsgen", ours.right), ("nearest z-buffer", nearest), ("research style", research))
    }
    with capsys.disabled():
        print("\nmotorcycle bias-corrected MAE on co-visible pixels: " + ", ".join(f"{k} {v:.3f}" for k, v in errors.items()))
    assert errors["mfsgen"] < errors["nearest z-buffer"]
    assert errors["mfsgen"] < errors["research style"]
    assert errors["mfsgen"] < 4.00


@pytest.mark.parametrize(
    ("image", "disparity", "message"),
    [
        (np.zeros((4, 5), np.uint8), np.zeros((4, 5), np.float32), "image must be"),
        (np.zeros((4, 5, 3), np.float32), np.zeros((4, 5), np.float32), "image must be"),
        (np.zeros((4, 5, 3), np.uint8), np.zeros((4, 6), np.float32), "disparity must be"),
        (np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5), bool), "real numbers"),
    ],
)
def test_bad_input_raises(image, disparity, message):
    with pytest.raises(ValueError, match=message):
        forward_warp(image, disparity)


def test_bad_discontinuity_raises():
    with pytest.raises(ValueError, match="discontinuity"):
        forward_warp(np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2)), discontinuity=-1)


def test_a_one_pixel_wide_object_lands_on_its_nearest_pixel():
    image = np.zeros((4, 40, 3), np.uint8)
    image[:, 20] = (255, 0, 0)  # a thin red pole in front of a far black wall
    disparity = np.full((4, 40), 2.0, np.float32)
    disparity[:, 20] = 9.6  # 20 - 9.6 = 10.4: nearest pixel 10
    right, covered = forward_warp(image, disparity)
    assert covered[:, 10].all()
    assert (right[:, 10] == (255, 0, 0)).all()
    assert not (right[:, np.r_[0:10, 11:40]] == (255, 0, 0)).all(axis=-1).any()


def test_pixels_without_disparity_are_not_warped():
    image = np.full((3, 30, 3), 200, np.uint8)
    disparity = np.full((3, 30), 4.0, np.float32)
    disparity[:, 10:13] = np.nan  # invalid ground truth
    disparity[:, 20] = np.inf
    right, covered = forward_warp(image, disparity)
    assert covered[:, :5].all() and covered[:, 10:15].all()
    assert not covered[:, 6:9].any()  # where the NaN columns would have landed
    assert (right[covered] == 200).all()


def test_motorcycle_ground_truth_warps_as_given():
    left, right, ground_truth = skimage.data.stereo_motorcycle()  # NaN / inf where invalid
    result = warp_with_zbuffer(left, ground_truth)
    assert 0.7 < result.covered.mean() < 1.0  # invalid pixels are not warped
    reached = result.covered & (result.right_disparity >= 1)
    error = np.abs(result.right.astype(float) - right)[reached].mean()
    unwarped = np.abs(left.astype(float) - right)[reached].mean()
    assert error < 0.5 * unwarped


def test_left_occlusion_marks_hidden_and_out_of_frame_pixels():
    from mfsgen.synthesis.warp import left_occlusion

    # one row: background at 1 px, a near block (columns 10-13) at 5 px
    disparity = np.full((1, 20), 1.0, np.float32)
    disparity[0, 10:14] = 5.0
    image = np.full((1, 20, 3), 128, np.uint8)
    warp = warp_with_zbuffer(image, disparity)
    occluded = left_occlusion(disparity, warp.right_disparity, warp.covered)
    # the block lands on right columns 5-8 and hides the background pixels that land there
    # (left columns 6-9); column 0 lands outside the right view
    assert occluded[0].nonzero()[0].tolist() == [0, 6, 7, 8, 9]


@pytest.mark.parametrize("baseline", [1.0, -1.5])
def test_a_warp_that_does_not_count_collisions_warps_the_same(baseline):
    image = textured_image(20, 120)
    disparity = np.full((20, 120), 10.0, np.float32)
    disparity[5:15, 50:80] = 30.0  # a nearer plane: the background behind it collides
    counted = warp_with_zbuffer(image, disparity, baseline=baseline)
    uncounted = warp_with_zbuffer(image, disparity, baseline=baseline, count_collisions=False)
    assert counted.collisions > 0 and uncounted.collisions == 0
    for field in ("right", "covered", "right_disparity"):
        np.testing.assert_array_equal(getattr(uncounted, field), getattr(counted, field))
