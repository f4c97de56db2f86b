"""depth.flip_consistency: the mirrored prediction in the same batch, ZeroStereo's confidence on
normalised inverse depth, its cache file, and the conf.png member."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mfsgen.common.codecs import CONFIDENCE_SCALE, decode_confidence, encode_confidence
from mfsgen.depth.onnx_model import DepthModel, confidence_path, load_depth_model
from mfsgen.depth.step import DepthSettings, DepthStep
from mfsgen.shards.members import SampleViews, decode_member, encode_sample, member, produce_optional
from tests.helpers import onnx_models as om

WEIGHTS = np.array(om.CHANNEL_WEIGHTS, np.float64)


class CountingSession:
    """Wraps a session, records the batch of every call; ``fail``: no call may happen."""

    def __init__(self, session, fail: bool = False) -> None:
        self.session, self.fail, self.batches = session, fail, []

    def run(self, outputs, feeds):
        assert not self.fail, "inference ran although every map was cached"
        self.batches += [v.shape[0] for v in feeds.values()]
        return self.session.run(outputs, feeds)

    def get_providers(self):
        return self.session.get_providers()


def load(path: Path, spec: dict, **config) -> DepthModel:
    return load_depth_model({"model": str(path), "spec": spec, "flip_consistency": True, **config}, threads=1)


def image(seed: int, width: int, height: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def minmax(values: np.ndarray) -> np.ndarray:
    return (values - values.min()) / (values.max() - values.min())


def shifted_sum(rgb: np.ndarray) -> np.ndarray:
    """The shifted-sum graph in numpy: weighted sum of RGB/255 at x plus half of it at x + 1."""
    summed = (rgb.astype(np.float64) / 255 * WEIGHTS).sum(-1)
    out = summed.copy()
    out[:, :-1] += om.SHIFT_WEIGHT * summed[:, 1:]
    return out


@pytest.fixture(scope="module")
def graphs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("graphs")
    return {
        "equivariant": om.make_midas_small_like(folder / "midas_small.onnx"),
        "shifted": om.make_shifted_sum_like(folder / "shifted.onnx"),
    }


def native(width: int, height: int, kind: str) -> dict:
    """A spec that feeds a dynamic graph the image at its own size (no resampling)."""
    return {
        "normalisation": "none",
        "output_kind": kind,
        "size": {"policy": "multiple", "short_side": min(width, height), "multiple": 1},
    }


def test_a_flip_equivariant_graph_gives_confidence_one_everywhere(graphs):
    # a 1x1 convolution commutes with mirroring; the fixed 1x256x256 graph takes one input per call
    model = load(graphs["equivariant"], {"normalisation": "none", "output_kind": "inverse_depth"})
    model._session = spy = CountingSession(model.session)
    predictions = model.predict([image(0, 256, 256), image(1, 256, 256)])
    assert spy.batches == [1, 1, 1, 1]  # each image and its mirror, over calls of the graph's batch
    for prediction in predictions:
        assert prediction.error is None and prediction.confidence.dtype == np.float32
        np.testing.assert_array_equal(prediction.confidence, np.ones((256, 256), np.float32))


@pytest.mark.parametrize("kind", ["inverse_depth", "metric_depth"])
def test_a_graph_that_is_not_flip_equivariant_gives_the_formula(graphs, kind):
    width, height = 40, 24
    model = load(graphs["shifted"], native(width, height, kind), batch_size=4)
    model._session = spy = CountingSession(model.session)
    rgb = image(2, width, height)
    others = [image(3, width, height), image(4, width, height)]
    predictions = model.predict([rgb, *others])
    assert spy.batches == [4, 2]  # two images and their mirrors per call of batch_size 4
    direct = shifted_sum(rgb)
    unflipped = shifted_sum(rgb[:, ::-1])[:, ::-1]
    if kind == "metric_depth":  # metres: the rule applies to inverse depth
        direct, unflipped = 1 / direct, 1 / unflipped
    expected = 1 - np.abs(minmax(direct) - minmax(unflipped))
    assert expected.min() < 0.9  # the graph really disagrees with itself
    np.testing.assert_allclose(predictions[0].confidence, expected, atol=2e-6)
    for other, prediction in zip(others, predictions[1:], strict=True):
        d, u = shifted_sum(other), shifted_sum(other[:, ::-1])[:, ::-1]
        if kind == "metric_depth":
            d, u = 1 / d, 1 / u
        np.testing.assert_allclose(prediction.confidence, 1 - np.abs(minmax(d) - minmax(u)), atol=2e-6)


def test_the_cache_keeps_the_confidence_beside_the_map(graphs, tmp_path):
    width, height = 32, 20
    spec = native(width, height, "inverse_depth")
    rgb = image(5, width, height)
    plain = load_depth_model({"model": str(graphs["shifted"]), "spec": spec, "cache": True, "cache_dir": str(tmp_path)})
    [first] = plain.predict([rgb])
    assert first.confidence is None and not Path(confidence_path(first.cache_path)).exists()
    model = load(graphs["shifted"], spec, cache=True, cache_dir=str(tmp_path))
    model._session = CountingSession(model.session)
    [fresh] = model.predict([rgb])  # a map cached without its confidence is a miss
    assert model._session.batches == [2] and Path(confidence_path(fresh.cache_path)).is_file()
    model._session = CountingSession(model.session, fail=True)
    [cached] = model.predict([rgb])
    np.testing.assert_array_equal(cached.confidence, fresh.confidence)
    np.testing.assert_array_equal(cached.depth, fresh.depth)


def test_the_depth_step_gives_the_confidence_only_when_asked():
    on = DepthSettings(flip_consistency=True)
    assert "depth_confidence" in DepthStep.requirements(on)[1]
    assert "depth_confidence" not in DepthStep.requirements(DepthSettings())[1]
    with pytest.raises(ValueError, match="flip_consistency: needs a depth network"):
        DepthSettings(model="precomputed", precomputed={"pattern": "{stem}.png", "kind": "depth"}, flip_consistency=True)


def test_conf_png_round_trips_in_16_bits():
    rng = np.random.default_rng(7)
    confidence = rng.random((30, 50), dtype=np.float32)
    confidence[0, :3] = [0.0, 1.0, 0.5]
    decoded = decode_confidence(encode_confidence(confidence))
    assert decoded.dtype == np.float32 and decoded.shape == confidence.shape
    assert np.abs(decoded - confidence).max() <= 0.5 / CONFIDENCE_SCALE + 1e-7
    assert decoded[0, 0] == 0.0 and decoded[0, 1] == 1.0
    for bad in (confidence + 1, np.full((4, 4), np.nan, np.float32), confidence[None]):
        with pytest.raises(ValueError, match="confidence map"):
            encode_confidence(bad)


def test_the_member_is_the_left_view_confidence_with_zero_where_the_target_is_not_finite():
    rng = np.random.default_rng(8)
    left = rng.integers(0, 256, (10, 16, 3), dtype=np.uint8)
    disparity = np.full((10, 16), 3.0, np.float32)
    disparity[2, 5] = np.nan
    covered = np.ones((10, 16), bool)
    confidence = rng.random((10, 16), dtype=np.float32)
    with pytest.raises(ValueError, match="conf.png needs depth.flip_consistency"):
        produce_optional(["conf.png"], SampleViews(left, disparity, covered, None))
    values = produce_optional(["conf.png"], SampleViews(left, disparity, covered, None, {"depth_confidence": confidence}))
    members = encode_sample(left, left, np.nan_to_num(disparity), covered, {}, optional=values)
    assert list(members)[-2:] == ["conf.png", "json"] and member("conf.png").key == "confidence"
    stored = decode_member("conf.png", members["conf.png"])
    expected = confidence.copy()
    expected[2, 5] = 0.0
    np.testing.assert_allclose(stored, expected, atol=0.5 / CONFIDENCE_SCALE + 1e-7)
