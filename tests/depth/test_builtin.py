"""The built-in weight-free depth model: shipped file, honesty, plausibility."""

from __future__ import annotations

import warnings

import numpy as np
import onnx
import pytest
from scipy.stats import spearmanr
from skimage.data import stereo_motorcycle

from mfsgen.depth import builtin, builtin_graph, zoo
from mfsgen.depth.inspect import inspect_model
from mfsgen.depth.onnx_model import DepthModel, load_depth_model


@pytest.fixture(scope="module")
def model() -> DepthModel:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", builtin.BuiltinModelWarning)
        return load_depth_model("builtin", threads=1)


def test_shipped_file_is_the_generated_graph() -> None:
    data = builtin.MODEL_PATH.read_bytes()
    assert data == builtin_graph.build_model().SerializeToString(), "run scripts/build_builtin_model.py"
    assert len(data) < 100_000
    largest = max(int(np.prod(t.dims)) for t in onnx.load(builtin.MODEL_PATH).graph.initializer)
    assert largest <= 15  # only tiny constant kernels (the 5-tap blur for 3 channels), no weights


def test_every_use_warns_and_the_file_hash_is_recorded() -> None:
    with pytest.warns(builtin.BuiltinModelWarning, match="not a learned depth network.*mfsgen models pull"):
        loaded = load_depth_model({"model": "builtin"})
    assert loaded.name == "builtin" and loaded.sha256 == zoo.sha256_file(builtin.MODEL_PATH)
    assert inspect_model(builtin.MODEL_PATH)["normalisation_baked"] is False


def ground_scene(width: int = 320, height: int = 240) -> np.ndarray:
    """Sky above a horizon, textured ground below, one box standing on the ground."""
    rng = np.random.default_rng(3)
    image = np.empty((height, width, 3), np.float32)
    image[: height // 3] = (150, 190, 235)
    image[height // 3 :] = (110, 100, 80)
    image[height // 3 :] += rng.normal(0, 4, (height - height // 3, width, 1))
    image[100:200, 120:200] = (200, 40, 40)
    return np.clip(image, 0, 255).astype(np.uint8)


def test_nearer_towards_the_bottom_with_jumps_at_edges(model) -> None:
    prediction = model.predict([ground_scene()])[0]
    inverse = prediction.depth
    assert prediction.error is None and inverse.shape == (240, 320) and prediction.inference_size == (168, 128)
    assert inverse[:80].mean() < inverse[80:160].mean() < inverse[160:].mean()
    column = inverse[:, 160]
    steps = np.abs(np.diff(column))
    # The box's top edge (row 100) is a discontinuity; inside the box the map changes slowly.
    assert steps[95:105].max() > 4 * np.median(steps[110:190])


def test_batch_members_do_not_influence_each_other(model) -> None:
    a, b = ground_scene(), ground_scene()[::-1].copy()
    together = model.predict([a, b])
    np.testing.assert_allclose(together[0].depth, model.predict([a])[0].depth, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(together[1].depth, model.predict([b])[0].depth, rtol=1e-5, atol=1e-6)


def test_orders_a_real_scene_better_than_a_vertical_ramp(model) -> None:
    left, _, disparity = stereo_motorcycle()
    valid = np.isfinite(disparity)
    inverse = model.predict([left])[0].depth
    ramp = np.broadcast_to(np.arange(left.shape[0], dtype=np.float32)[:, None], disparity.shape)
    ours = spearmanr(inverse[valid], disparity[valid]).statistic
    baseline = spearmanr(ramp[valid], disparity[valid]).statistic
    assert ours > baseline + 0.03 and ours > 0.7  # measured: 0.720 vs 0.666 (docs/depth.md)
