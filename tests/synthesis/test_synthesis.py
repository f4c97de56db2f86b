import json

import cv2
import numpy as np
import pytest
import skimage.data

import mfsgen
from mfsgen.synthesis.fill import reinhard_transfer, resize_to_canvas
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize
from mfsgen.synthesis.result import METRIC_STAT_KEYS, METRIC_TEXT_KEYS, STAT_KEYS, STATS_COLUMNS, SynthesisResult


@pytest.fixture(scope="module")
def scene():
    """A left image and a blurred, mono-like relative inverse depth with a near object."""
    image = cv2.resize(skimage.data.astronaut(), (160, 120), interpolation=cv2.INTER_AREA)
    inverse = np.tile(np.linspace(0.2, 0.5, 120, dtype=np.float32)[:, None], (1, 160))
    inverse[30:90, 60:110] = 1.0
    return image, cv2.GaussianBlur(inverse, (0, 0), 2.0)


@pytest.fixture(scope="module")
def background():
    return skimage.data.coffee()


def test_public_api_is_exported():
    assert mfsgen.synthesize is synthesize and mfsgen.SynthesisResult is SynthesisResult


def test_result_shapes_types_and_stats(scene, background):
    image, inverse = scene
    result = synthesize(image, inverse, background, rng=0, max_disparity=(20, 40))  # fits 160 px
    assert result.right.shape == image.shape and result.right.dtype == np.uint8
    assert result.disparity.shape == inverse.shape and result.disparity.dtype == np.float32
    assert result.covered.shape == inverse.shape and result.covered.dtype == np.bool_
    assert tuple(result.stats) == STAT_KEYS
    assert isinstance(result.stats["all_flying"], bool)
    assert all(type(result.stats[k]) is float for k in STATS_COLUMNS)
    assert result.stats["fill"] == "background" and result.stats["filled_fraction"] == result.stats["hole_fraction"]
    json.dumps(result.stats)
    stats = result.stats
    assert 20 <= stats["scale"] <= 40
    assert stats["disp_max"] == pytest.approx(stats["scale"], rel=1e-6)
    assert stats["disp_min"] == pytest.approx(result.disparity.min())
    assert stats["disp_mean"] == pytest.approx(result.disparity.mean(), rel=1e-6)
    assert stats["hole_fraction"] == pytest.approx(1 - result.covered.mean())
    assert 0 < stats["flying_fraction"] < 0.5 and 0 < stats["hole_fraction"] < 0.9
    assert 0 < stats["collision_fraction"] < 0.5
    assert stats["all_flying"] is False


def test_deterministic_given_the_rng(scene, background):
    image, inverse = scene
    a = synthesize(image, inverse, background, rng=7)
    b = synthesize(image, inverse, background, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.right, b.right)
    np.testing.assert_array_equal(a.disparity, b.disparity)
    assert a.stats == b.stats
    assert synthesize(image, inverse, background, rng=8).stats["scale"] != a.stats["scale"]


def test_built_settings_give_the_same_sample_as_keyword_settings(scene, background):
    image, inverse = scene
    config = SynthesisSettings(max_disparity=(20, 40), sharpen_threshold=2.0)
    built = synthesize(image, inverse, background, rng=3, config=config)
    keywords = synthesize(image, inverse, background, rng=3, max_disparity=(20, 40), sharpen_threshold=2.0)
    np.testing.assert_array_equal(built.right, keywords.right)
    assert built.stats == keywords.stats
    with pytest.raises(ValueError, match="either config or settings"):
        synthesize(image, inverse, background, rng=3, config=config, sharpen=False)


def test_target_is_the_sharpened_map_used_for_warping(scene, background):
    image, inverse = scene
    plain = synthesize(image, inverse, background, rng=3, sharpen=False)
    sharp = synthesize(image, inverse, background, rng=3)
    assert plain.stats["scale"] == sharp.stats["scale"] and plain.stats["flying_fraction"] == 0.0
    # Sharpening turns the blurred object edge into a step: nothing left halfway up the edge.
    edge = plain.disparity[60, 40:70]
    low, high = edge.min(), edge.max()

    def halfway(row):
        return ((row > low + 0.1 * (high - low)) & (row < high - 0.1 * (high - low))).sum()

    assert halfway(edge) >= 3 and halfway(sharp.disparity[60, 40:70]) == 0


def test_holes_are_filled_with_the_transferred_background(scene, background):
    image, inverse = scene
    result = synthesize(image, inverse, background, rng=1)
    expected = reinhard_transfer(resize_to_canvas(background, *image.shape[:2]), image)
    holes = ~result.covered
    assert holes.sum() > 100
    np.testing.assert_array_equal(result.right[holes], expected[holes])


def test_black_fill_leaves_holes_black_and_needs_no_background(scene):
    image, inverse = scene
    result = synthesize(image, inverse, None, rng=1, fill="black")
    assert (result.right[~result.covered] == 0).all()
    assert result.right[result.covered].any()


def test_background_fill_without_background_raises(scene):
    image, inverse = scene
    with pytest.raises(ValueError, match="background"):
        synthesize(image, inverse, rng=0)


def test_disparity_depth_kind_is_used_as_pixels(scene):
    image, _ = scene
    disparity = np.full(image.shape[:2], 12.0, np.float32)
    disparity[:, :40] = 20.0
    result = synthesize(image, disparity, None, rng=0, depth_kind="disparity", fill="black", sharpen=False)
    np.testing.assert_array_equal(result.disparity, disparity)
    assert result.stats["scale"] == 20.0
    assert not result.covered[:, -12:].any() and result.covered[:, 100:140].all()


def test_metric_depth_is_inverted(scene):
    image, inverse = scene
    as_depth = synthesize(image, 1.0 / inverse, None, rng=2, depth_kind="depth", fill="black")
    as_inverse = synthesize(image, inverse, None, rng=2, fill="black")
    np.testing.assert_allclose(as_depth.disparity, as_inverse.disparity, rtol=1e-4, atol=1e-3)


def _metric_scene() -> tuple[np.ndarray, np.ndarray]:
    """A wall 6 m away with a box 2 m away and a window onto the sky (+inf), in metres."""
    image = cv2.resize(skimage.data.astronaut(), (160, 120), interpolation=cv2.INTER_AREA)
    depth = np.full((120, 160), 6.0, np.float32)
    depth[40:80, 50:100] = 2.0
    depth[5:20, 120:150] = np.inf
    return image, depth


def test_metric_rule_disparity_is_focal_times_baseline_over_depth():
    image, depth = _metric_scene()
    settings = {"rule": "metric", "depth_kind": "metric_depth", "baseline": (0.1, 0.3), "fill": "black", "sharpen": False}
    result = synthesize(image, depth, None, rng=3, focal_px=200.0, **settings)
    baseline = result.stats["baseline"]
    assert 0.1 <= baseline <= 0.3 and result.stats["focal_px"] == 200.0
    assert tuple(result.stats) == (*STAT_KEYS, *METRIC_STAT_KEYS, *METRIC_TEXT_KEYS)
    assert result.stats["focal_source"] == "model"
    np.testing.assert_allclose(result.disparity, 200.0 * baseline / depth, rtol=1e-6)
    assert result.disparity[10, 130] == 0.0  # the sky does not move
    assert result.stats["scale"] == pytest.approx(200.0 * baseline / 2.0, rel=1e-6)
    # The same seed draws the same baseline; without a focal from the model the fov setting gives f.
    fallback = synthesize(image, depth, None, rng=3, fov=90.0, **settings)
    assert fallback.stats["baseline"] == baseline and fallback.stats["focal_px"] == pytest.approx(80.0)
    assert fallback.stats["focal_source"] == "fov"
    np.testing.assert_allclose(fallback.disparity, 80.0 * baseline / depth, rtol=1e-6)


@pytest.mark.parametrize(
    ("rule", "model", "exif", "focal", "source"),
    [
        ("auto", 200.0, 150.0, 200.0, "model"),  # a metric model's depth goes with its own focal
        ("auto", None, 150.0, 150.0, "exif"),
        ("auto", None, None, 80.0, "fov"),
        ("exif", 200.0, 150.0, 150.0, "exif"),
        ("exif", 200.0, None, 80.0, "fov"),
        ("fov", 200.0, 150.0, 80.0, "fov"),
    ],
)
def test_metric_rule_focal_precedence(rule, model, exif, focal, source):
    image, depth = _metric_scene()
    settings = {"rule": "metric", "depth_kind": "metric_depth", "fill": "black", "sharpen": False, "fov": 90.0}
    result = synthesize(image, depth, None, rng=3, focal_px=model, exif_focal_px=exif, focal=rule, **settings)
    assert result.stats["focal_px"] == pytest.approx(focal) and result.stats["focal_source"] == source
    np.testing.assert_allclose(result.disparity, focal * result.stats["baseline"] / depth, rtol=1e-6)


def test_metric_rule_is_bounded_by_max_disparity():
    image, depth = _metric_scene()
    settings = {"rule": "metric", "depth_kind": "metric_depth", "fill": "black", "sharpen": False}
    # f B / Z_min = 1000 * >= 0.05 / 2 >= 25 px, capped at 10: the rig becomes narrower.
    capped = synthesize(image, depth, None, rng=0, focal_px=1000.0, max_disparity=(1, 10), **settings)
    assert capped.stats["disp_max"] == pytest.approx(10.0, rel=1e-6)
    assert capped.stats["baseline"] == pytest.approx(10.0 * 2.0 / 1000.0, rel=1e-6)
    np.testing.assert_allclose(capped.disparity, 1000.0 * capped.stats["baseline"] / depth, rtol=1e-5)
    # A far scene below the lower bound gets a wider rig instead.
    widened = synthesize(image, depth * 100, None, rng=0, focal_px=100.0, max_disparity=(5, 50), **settings)
    assert widened.stats["disp_max"] == pytest.approx(5.0, rel=1e-6)


def test_metric_rule_needs_metric_depth(scene):
    image, inverse = scene
    with pytest.raises(ValueError, match="rule 'metric' needs metric depth"):
        synthesize(image, inverse, None, rng=0, rule="metric", fill="black")


def test_metric_depth_with_a_scale_rule_is_inverse_depth(scene):
    image, inverse = scene
    as_metric = synthesize(image, 1.0 / inverse, None, rng=2, depth_kind="metric_depth", fill="black")
    as_depth = synthesize(image, 1.0 / inverse, None, rng=2, depth_kind="depth", fill="black")
    np.testing.assert_array_equal(as_metric.disparity, as_depth.disparity)
    assert tuple(as_metric.stats) == STAT_KEYS


def test_width_rule_and_minmax(scene):
    image, inverse = scene
    result = synthesize(image, inverse, None, rng=4, fill="black", rule="width", normalise="minmax", sharpen=False)
    assert 0.025 * 160 <= result.stats["scale"] <= 0.225 * 160
    assert result.stats["disp_min"] == 0.0
    assert result.stats["disp_max"] == pytest.approx(result.stats["scale"], rel=1e-6)


def test_all_flying_is_reported_and_map_left_unchanged():
    image = np.full((20, 50, 3), 90, np.uint8)
    ys, xs = np.indices((20, 50))
    disparity = (10.0 * (xs + ys) / 2).astype(np.float32)  # slope 5 px/px: every pixel flying
    result = synthesize(image, disparity, None, rng=0, depth_kind="disparity", fill="black")
    assert result.stats["all_flying"] is True and result.stats["flying_fraction"] == 1.0
    np.testing.assert_array_equal(result.disparity, disparity)


def test_non_finite_depth_never_becomes_nan(scene, background):
    image, inverse = scene
    broken = inverse.copy()
    broken[:10, :10] = np.nan
    broken[50, 50] = np.inf
    broken[60, :] = -5.0
    result = synthesize(image, broken, background, rng=0)
    assert np.isfinite(result.disparity).all()
    assert all(np.isfinite(v) for k, v in result.stats.items() if k != "fill")


def test_settings_round_trip_through_json():
    settings = SynthesisSettings(rule="released", max_disparity=(40, 180), fill="black", dilate=True)
    restored = SynthesisSettings.from_dict(json.loads(json.dumps(settings.to_dict())))
    assert restored == settings
    assert restored.max_disparity == (40.0, 180.0)
    assert SynthesisSettings.from_dict({}) == SynthesisSettings()


def test_unknown_setting_is_named():
    with pytest.raises(ValueError, match="'sharpness'"):
        SynthesisSettings.from_dict({"sharpness": 3})
    with pytest.raises(ValueError, match="'sharpness'"):
        synthesize(np.zeros((4, 4, 3), np.uint8), np.ones((4, 4)), fill="black", sharpness=3)


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"method": "affine"}, "method"),
        ({"rule": "random"}, "rule"),
        ({"normalise": "none"}, "normalise"),
        ({"fill": "smear"}, "fill"),
        ({"depth_kind": "metric"}, "depth_kind"),
        ({"sharpen": 1}, "sharpen"),
        ({"sharpen_threshold": -1}, "sharpen_threshold"),
        ({"discontinuity": float("nan")}, "discontinuity"),
        ({"max_disparity": [200, 100]}, "max_disparity"),
        ({"max_disparity": [1, 2, 3]}, "max_disparity"),
        ({"rule": "width", "max_disparity": [50, 100]}, "fractions"),
        ({"max_disparity": [0.05, 0.3]}, "no parallax"),
        ({"rule": "metric", "max_disparity": [0.1, 0.5]}, "no parallax"),
        ({"dilate": True, "sharpen": False}, "dilate"),
        ({"baseline": [0.5, 0.1]}, "baseline"),
        ({"baseline": [0, 0.1]}, "baseline"),
        ({"fov": 180}, "fov"),
    ],
)
def test_bad_settings_raise(values, message):
    with pytest.raises(ValueError, match=message):
        SynthesisSettings.from_dict(values)


@pytest.mark.parametrize(
    ("image", "depth", "rng", "message"),
    [
        (np.zeros((4, 4), np.uint8), np.ones((4, 4)), 0, "image must be"),
        (np.zeros((4, 4, 3), np.uint8), np.ones((4, 5)), 0, "depth must be"),
        (np.zeros((4, 4, 3), np.uint8), np.ones((4, 4)), "seed", "rng"),
    ],
)
def test_bad_inputs_raise(image, depth, rng, message):
    with pytest.raises(ValueError, match=message):
        synthesize(image, depth, rng=rng, fill="black")


def test_timings_are_reported_per_stage_without_changing_the_result():
    rng = np.random.default_rng(5)
    image = rng.integers(0, 255, (40, 64, 3), dtype=np.uint8)
    depth = rng.random((40, 64), dtype=np.float32) + 0.5
    timings: dict[str, float] = {}
    timed = synthesize(image, depth, image[::-1], rng=3, timings=timings)
    plain = synthesize(image, depth, image[::-1], rng=3)
    assert set(timings) == {"disparity", "sharpen", "warp", "fill"}
    assert all(seconds >= 0 for seconds in timings.values())
    assert np.array_equal(timed.right, plain.right) and np.array_equal(timed.disparity, plain.disparity)


def test_zerostereo_rule_scales_s_with_the_width(scene):
    image, inverse = scene  # 160 px wide: s in (0, 0.2) W = (0, 32) px
    scales = [
        synthesize(image, inverse, rng=seed, rule="zerostereo", normalise="minmax", fill="inpaint").stats["scale"]
        for seed in range(20)
    ]
    assert min(scales) >= 0 and max(scales) <= 0.2 * 160 and np.median(scales) > 0.05 * 160
    with pytest.raises(ValueError, match="fractions of the width"):
        SynthesisSettings.from_dict({"rule": "zerostereo", "max_disparity": [50, 225]})
