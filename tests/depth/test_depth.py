"""The depth runner: specs bound to graphs, resizing, normalisation, output conversion, failures,
the depth cache, inspection and precomputed maps. Models come from tests/onnx_models.py."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pickle
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
import yaml

from mfsgen.common.codecs import decode_pfm, encode_exr, encode_png
from mfsgen.common.constants import IMAGENET_MEAN, IMAGENET_STD
from mfsgen.depth import zoo
from mfsgen.depth.cache import cache_path, load_cached, read_entry, store_cached
from mfsgen.depth.inspect import inspect_model, spec_yaml
from mfsgen.depth.onnx_model import DepthModel, load_depth_model
from mfsgen.depth.precomputed import (
    load_precomputed,
    match_image_size,
    read_depth_file,
    resolve_pattern,
)
from mfsgen.depth.preprocess import DepthError, output_to_image, validate_depth
from mfsgen.depth.spec import ModelSpec, ModelSpecError, SizeRule
from mfsgen.onnx.download import model_digest
from mfsgen.onnx.runtime import resolve_providers
from mfsgen.onnx.sizes import place
from mfsgen.onnx.tensors import INPUT_NORMALISATIONS, normalisation_coefficients
from tests.helpers import onnx_models as om
from tests.onnx.test_runtime import NOT_A_MODEL

WEIGHTS = np.array(om.CHANNEL_WEIGHTS, np.float32)


def smooth_image(width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 whose channels are linear ramps (survive resizing almost exactly)."""
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    r = 40 + 170 * x / (width - 1)
    g = 30 + 200 * y / (height - 1)
    b = 90 + 60 * (x + y) / (width + height - 2)
    return np.round(np.stack([r, g, b], -1)).astype(np.uint8)


def weighted(image: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    return ((image.astype(np.float32) * scale + offset) * WEIGHTS).sum(-1)


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("models")
    return {
        "midas_small": om.make_midas_small_like(folder / "midas_small.onnx"),
        "midas_large": om.make_midas_large_like(folder / "midas_large.onnx"),
        "da_dynamic": om.make_depth_anything_like(folder / "da_dynamic.onnx"),
        "da_static": om.make_depth_anything_like(folder / "da_static.onnx", dynamic=False),
        "metric": om.make_metric_like(folder / "metric.onnx"),
        "metric_fp16": om.make_metric_like(folder / "metric_fp16.onnx", fp16=True),
        "nhwc": om.make_nhwc_like(folder / "nhwc.onnx"),
        "nan": om.make_nan_on_black_model(folder / "nan.onnx"),
        "two_inputs": om.make_two_input_model(folder / "two_inputs.onnx"),
        "rank3": om.make_rank3_input_model(folder / "rank3.onnx"),
        "multichannel": om.make_multichannel_output_model(folder / "multichannel.onnx"),
    }


def load(path: Path, spec: dict, **config) -> DepthModel:
    return load_depth_model({"model": str(path), "spec": spec, **config}, threads=1)


MIDAS_SPEC = {"normalisation": "none", "output_kind": "inverse_depth"}
DA_SPEC = {
    "normalisation": "imagenet",
    "output_kind": "inverse_depth",
    "size": {"policy": "multiple", "short_side": 518, "multiple": 14},
}
METRIC_SPEC = {
    "normalisation": "raw255",
    "output_kind": "depth",
    "input": "pixel_values",
    "output": "predicted_depth",
    "size": {"policy": "pad", "size": [1064, 616]},
}


class SpySession:
    """Wraps a session and records the shape of every batch it runs."""

    def __init__(self, session, fail: bool = False) -> None:
        self.session, self.fail, self.batches = session, fail, []

    def run(self, outputs, feeds):
        assert not self.fail, "inference ran although every map was cached"
        self.batches.extend(v.shape for v in feeds.values())
        return self.session.run(outputs, feeds)

    def get_providers(self):
        return self.session.get_providers()


# --- specs -------------------------------------------------------------------------------------


def test_spec_round_trip_and_errors() -> None:
    spec = ModelSpec.from_dict(DA_SPEC | {"input": "image", "layout": "nchw"})
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    for data, message in [
        (MIDAS_SPEC | {"colour": "rgb"}, "spec: unknown key 'colour' (allowed: channels, extra_inputs, "),
        ({"output_kind": "depth"}, "spec: 'normalisation' is a required property"),
        ({"normalisation": "zscore", "output_kind": "depth"}, "spec.normalisation: 'zscore' is not one of"),
        (MIDAS_SPEC | {"size": {"policy": "fixed"}}, "spec.size.policy: 'fixed' needs size: [width, height]"),
        (MIDAS_SPEC | {"size": {"policy": "multiple", "multiple": 14}}, "spec.size.policy: 'multiple' needs short_side"),
        (MIDAS_SPEC | {"size": {"policy": "pad", "size": [616]}}, "spec.size.size: [616] is too short"),
        (MIDAS_SPEC | {"size": {"policy": "pad", "size": [8, 8], "pad_value": [0, 0, 256]}}, "spec.size.pad_value[2]: 256 is"),
        (MIDAS_SPEC | {"size": {"policy": "multiple", "short_side": 8, "multiple": 0}}, "spec.size.multiple: 0 is less than"),
        (MIDAS_SPEC | {"extra_inputs": {"n": "a"}}, "spec.extra_inputs.n: 'a' is not of type 'number'"),
        (MIDAS_SPEC | {"extra_inputs": {"n": float("inf")}}, "spec.extra_inputs.n: must be a finite number"),
        (MIDAS_SPEC | {"input": 3}, "spec.input: 3 is not of type 'string'"),
        ([MIDAS_SPEC], "spec: must be a mapping"),
    ]:
        with pytest.raises(ModelSpecError) as error:
            ModelSpec.from_dict(data)
        assert str(error.value).startswith(message), str(error.value)
    # the padding colour is rounded to whole RGB values, as the padding is drawn
    pad = ModelSpec.from_dict(MIDAS_SPEC | {"size": {"policy": "pad", "size": [8, 8], "pad_value": [0.4, 127.6, 255]}})
    assert pad.size == SizeRule("pad", (8, 8), pad_value=(0, 128, 255))


def test_placement_per_policy() -> None:
    fixed = place(SizeRule("fixed", (256, 256)), 640, 480)
    assert fixed.canvas == (256, 256) and fixed.box == (0, 0, 256, 256)
    multiple = place(SizeRule("multiple", short_side=518, multiple=14), 640, 480)
    assert multiple.canvas == (686, 518) and all(side % 14 == 0 for side in multiple.canvas)
    portrait = place(SizeRule("multiple", short_side=518, multiple=14), 480, 640)
    assert portrait.canvas == (518, 686)
    pad = place(SizeRule("pad", (1064, 616)), 741, 500)
    assert pad.canvas == (1064, 616) and pad.box == (75, 0, 913, 616)


def test_normalisation_coefficients() -> None:
    values = np.array([0.0, 127.5, 255.0], np.float32)[:, None]
    scale, offset = normalisation_coefficients("imagenet")
    expected = (values / 255 - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)
    np.testing.assert_allclose(values * scale + offset, expected, rtol=1e-6)
    scale, offset = normalisation_coefficients("half")
    np.testing.assert_allclose((values * scale + offset)[:, 0], [-1, 0, 1], atol=1e-7)
    scale, offset = normalisation_coefficients("raw255")
    np.testing.assert_array_equal((values * scale + offset)[:, 0], values[:, 0])


# --- MiDaS-small-like: fixed 256x256 ------------------------------------------------------------


# mean_std's own mean and std (of value / 255, per input channel): a CLIP-style network's
MEAN_STD = {"mean": [0.481, 0.458, 0.408], "std": [0.269, 0.261, 0.276]}


@pytest.mark.parametrize("channels", ["rgb", "bgr"])
@pytest.mark.parametrize("normalisation", INPUT_NORMALISATIONS)
def test_normalisation_and_channel_order_reach_the_graph(models, normalisation: str, channels: str) -> None:
    coding = MEAN_STD if normalisation == "mean_std" else {}
    model = load(models["midas_small"], MIDAS_SPEC | {"normalisation": normalisation, "channels": channels} | coding)
    image = smooth_image(256, 256)  # already the inference size: no resampling on either side
    prediction = model.predict([image])[0]
    assert prediction.error is None and prediction.inference_size == (256, 256)
    scale, offset = normalisation_coefficients(normalisation, coding.get("mean"), coding.get("std"))
    if channels == "bgr":  # the network sees B first; a named normalisation's coefficients turn with it
        image = image[..., ::-1]
        scale, offset = (scale, offset) if coding else (scale[::-1], offset[::-1])
    np.testing.assert_allclose(prediction.depth, weighted(image, scale, offset), rtol=1e-5, atol=1e-5)


def test_mean_std_takes_a_mean_and_a_std_and_nothing_else_does() -> None:
    spec = ModelSpec.from_dict({"normalisation": "mean_std", "output_kind": "depth", **MEAN_STD, "channels": "bgr"})
    assert spec.to_dict() == {"normalisation": "mean_std", "output_kind": "depth", "channels": "bgr", **MEAN_STD}
    assert "channels" not in ModelSpec.from_dict({"normalisation": "imagenet", "output_kind": "depth"}).to_dict()
    for wrong in ({"normalisation": "mean_std"}, {"normalisation": "imagenet", "mean": MEAN_STD["mean"]}):
        with pytest.raises(ModelSpecError, match="mean_std takes the spec's mean and std"):
            ModelSpec.from_dict({"output_kind": "depth", **wrong})


def test_fixed_size_is_resized_back(models) -> None:
    model = load(models["midas_small"], MIDAS_SPEC)
    assert model.spec.size == SizeRule("fixed", (256, 256))  # taken from the graph
    image = smooth_image(640, 480)
    prediction = model.predict([image])[0]
    assert prediction.depth.shape == (480, 640) and prediction.depth.dtype == np.float32
    expected = weighted(image, *normalisation_coefficients("none"))
    inner = (slice(8, -8), slice(8, -8))  # resampling borders differ by a fraction of a pixel
    np.testing.assert_allclose(prediction.depth[inner], expected[inner], atol=0.01)
    assert model.bound.max_batch == 1


def test_fixed_batch_graph_runs_one_image_at_a_time(models) -> None:
    model = load(models["midas_small"], MIDAS_SPEC, batch_size=8)
    model._session = spy = SpySession(model.session)
    model.predict([smooth_image(300, 200)] * 3)
    assert spy.batches == [(1, 3, 256, 256)] * 3


# --- Depth-Anything-like: dynamic, multiples of 14 ----------------------------------------------


def test_dynamic_multiple_of_14_batches_equal_sizes(models) -> None:
    model = load(models["da_dynamic"], DA_SPEC, batch_size=2)
    model._session = spy = SpySession(model.session)
    landscape, portrait = smooth_image(640, 480), smooth_image(480, 640)
    predictions = model.predict([landscape, portrait, landscape, landscape])
    # The graph itself fails on sides that are not multiples of 14; grouping by size: 2 + 1 + 1.
    assert sorted(spy.batches) == sorted([(2, 3, 518, 686), (1, 3, 518, 686), (1, 3, 686, 518)])
    assert [p.inference_size for p in predictions] == [(686, 518), (518, 686), (686, 518), (686, 518)]
    for prediction, image in zip(predictions, [landscape, portrait, landscape, landscape], strict=False):
        assert prediction.error is None and prediction.depth.shape == image.shape[:2]
        expected = weighted(image, *normalisation_coefficients("imagenet"))
        np.testing.assert_allclose(prediction.depth[8:-8, 8:-8], expected[8:-8, 8:-8], atol=0.02)


def test_static_depth_anything_uses_its_fixed_size(models) -> None:
    model = load(models["da_static"], DA_SPEC | {"size": {"policy": "fixed", "size": [518, 518]}})
    prediction = model.predict([smooth_image(640, 480)])[0]
    assert prediction.inference_size == (518, 518) and prediction.depth.shape == (480, 640)


def test_disparity_output_scales_with_width(models) -> None:
    spec = DA_SPEC | {"normalisation": "raw255", "output_kind": "disparity"}
    spec["size"] = {"policy": "multiple", "short_side": 70, "multiple": 14}
    model = load(models["da_dynamic"], spec)
    image = np.full((140, 280, 3), 100, np.uint8)
    image[:, :, 0] = np.linspace(60, 120, 280)  # horizontal ramp: not constant, smooth
    prediction = model.predict([image])[0]
    assert prediction.kind == "disparity" and prediction.inference_size == (140, 70)
    # Disparity in inference pixels, doubled at twice the width.
    expected = 2 * weighted(image, np.ones(3, np.float32), np.zeros(3, np.float32))
    np.testing.assert_allclose(prediction.depth[:, 4:-4], expected[:, 4:-4], rtol=0.01)


# --- Metric-like: padded canvas, raw 0-255, metric depth at another resolution -------------------


@pytest.mark.parametrize("name", ["metric", "metric_fp16"])
def test_metric_model_padding_and_inverse_depth(models, name: str) -> None:
    model = load(models[name], METRIC_SPEC)
    image = smooth_image(741, 500)
    prediction = model.predict([image])[0]
    assert prediction.error is None and prediction.kind == "inverse_depth"
    assert prediction.inference_size == (1064, 616) and prediction.depth.shape == (500, 741)
    expected = 1 + image.astype(np.float32).mean(-1) / 255  # 1 / depth
    tolerance = 0.01 if name == "metric_fp16" else 0.004
    # Border columns included: a padding leak would show the pad colour's value there.
    np.testing.assert_allclose(prediction.depth[2:-2, 2:-2], expected[2:-2, 2:-2], atol=tolerance)


def test_metric_depth_kind_keeps_metres_and_the_canonical_focal(models) -> None:
    spec = METRIC_SPEC | {"output_kind": "metric_depth", "focal_px": 1000}
    model = load(models["metric"], spec)
    image = smooth_image(741, 500)
    (prediction,) = model.predict([image])
    assert prediction.error is None and prediction.kind == "metric_depth" and model.kind == "metric_depth"
    expected = 1 / (1 + image.astype(np.float32).mean(-1) / 255)  # the graph's depth, metres
    np.testing.assert_allclose(prediction.depth[2:-2, 2:-2], expected[2:-2, 2:-2], rtol=0.004)
    # 1000 px at the canvas' scale; the image fills 616 rows there, so 913 of its 1064 columns.
    assert prediction.focal_px == pytest.approx(1000 * 741 / round(741 * 616 / 500))


def test_focal_output_is_read_scaled_and_cached(tmp_path: Path) -> None:
    path = om.make_focal_output_like(tmp_path / "depth_pro_like.onnx", size=56, focal=50.0)
    spec = om.FOCAL_OUTPUT_SPEC
    model = load(path, spec, batch_size=2, cache=True, cache_dir=str(tmp_path / "cache"))
    images = [smooth_image(112, 84), smooth_image(168, 84), smooth_image(112, 84)]
    predictions = model.predict(images)
    assert [p.focal_px for p in predictions] == pytest.approx([100.0, 150.0, 100.0])  # 50 px x W / 56
    assert all(p.error is None and p.kind == "metric_depth" and p.depth.min() >= 1 for p in predictions)
    model._session = SpySession(model.session, fail=True)
    cached = model.predict(images)
    assert [p.focal_px for p in cached] == pytest.approx([100.0, 150.0, 100.0])
    with pytest.raises(ModelSpecError, match="focal_output 'fov' is not an output"):
        load(path, spec | {"focal_output": "fov"})
    with pytest.raises(ModelSpecError, match="not one floating-point value per image"):
        load(path, spec | {"focal_output": "predicted_depth"})
    with pytest.raises(ModelSpecError, match="describe metric depth"):
        ModelSpec.from_dict(spec | {"output_kind": "depth"})
    with pytest.raises(ModelSpecError, match="both focal_output and focal_px"):
        ModelSpec.from_dict(spec | {"focal_px": 1000})


def test_nhwc_layout_is_inferred_and_checked(models) -> None:
    spec = MIDAS_SPEC | {"size": {"policy": "multiple", "short_side": 64, "multiple": 8}}
    model = load(models["nhwc"], spec)
    assert model.spec.layout == "nhwc"
    image = smooth_image(128, 64)
    np.testing.assert_allclose(model.predict([image])[0].depth, weighted(image, *normalisation_coefficients("none")), atol=1e-5)
    with pytest.raises(ModelSpecError, match="spec.layout 'nchw' puts channels on axis 1"):
        load(models["nhwc"], spec | {"layout": "nchw"})


# --- bad input at start-up ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "spec", "message"),
    [
        ("two_inputs", MIDAS_SPEC, "exactly one image input; this graph has 2: 'image'"),
        ("rank3", MIDAS_SPEC, "has rank 3; a depth model takes a 4-D image batch"),
        ("multichannel", MIDAS_SPEC, "several channels"),
        ("midas_small", MIDAS_SPEC | {"output": "disp"}, "spec.output 'disp' is not an output.*\\['depth'\\]"),
        ("midas_small", MIDAS_SPEC | {"input": "image"}, "spec.input is 'image' but the graph's input is '0'"),
        ("midas_small", MIDAS_SPEC | {"size": {"policy": "fixed", "size": [384, 384]}}, "fixed at 256x256 \\(WxH\\)"),
        ("midas_small", DA_SPEC, "fixed at 256x256"),
        ("da_dynamic", MIDAS_SPEC, "free height/width; spec.size must say how to resize"),
        ("metric_fp16", METRIC_SPEC | {"normalisation": "bogus"}, "depth.spec.normalisation: .bogus. is not one of"),
    ],
)
def test_mismatches_fail_at_start_up(models, name: str, spec: dict, message: str) -> None:
    with pytest.raises(ModelSpecError, match=message):
        load(models[name], spec)


def test_config_errors(models, tmp_path: Path) -> None:
    with pytest.raises(ModelSpecError, match="depth.spec is required"):
        load_depth_model(str(models["midas_small"]))
    with pytest.raises(ModelSpecError, match="^depth.model: file not found: nope.onnx$"):
        load_depth_model("nope.onnx")
    with pytest.raises(ModelSpecError, match="has no network"):
        load_depth_model("precomputed")
    with pytest.raises(ModelSpecError, match="depth: unknown key 'batch'"):
        load_depth_model({"model": "builtin", "batch": 4})
    with pytest.raises(ModelSpecError, match="not offered by this onnxruntime"):
        load(models["midas_small"], MIDAS_SPEC, providers=["NoSuchExecutionProvider"])
    with pytest.raises(ModelSpecError, match="no cache_dir"):
        load(models["midas_small"], MIDAS_SPEC, cache=True)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a protobuf")
    with pytest.raises(ModelSpecError, match=f"^{garbage} is not a readable ONNX model \\(onnxruntime cannot parse it\\)$"):
        load(garbage, MIDAS_SPEC)  # not ONNX Runtime's "[ONNXRuntimeError] : 7 : INVALID_PROTOBUF : ..."


def test_provider_resolution() -> None:
    available = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
    assert resolve_providers("auto", available, fixed_size=True) == available
    assert resolve_providers(None, available, fixed_size=False) == available[1:]
    assert resolve_providers("auto", ["AzureExecutionProvider", available[2]], True) == available[2:]
    assert resolve_providers(["CPUExecutionProvider"], available, True) == ["CPUExecutionProvider"]
    with pytest.raises(ModelSpecError, match="'auto' or a non-empty list"):
        resolve_providers("cuda", available, True)


# --- per-image failures ---------------------------------------------------------------------------


def test_nan_and_constant_outputs_become_per_image_errors(models) -> None:
    model = load(models["nan"], DA_SPEC | {"normalisation": "raw255"}, batch_size=4)
    good, black, grey = smooth_image(280, 140), np.zeros((140, 280, 3), np.uint8), np.full((140, 280, 3), 90, np.uint8)
    predictions = model.predict([good, black, grey, good])  # one batch: failures must not spread
    assert [p.error for p in predictions] == [
        None,
        "depth model returned NaN",
        "depth model returned a constant map (1.75)",
        None,
    ]
    np.testing.assert_array_equal(predictions[0].depth, predictions[3].depth)


def test_metric_output_without_positive_depth() -> None:
    placement = place(SizeRule("fixed", (4, 3)), 8, 6)
    negative = -np.arange(1, 13, dtype=np.float32).reshape(3, 4)
    with pytest.raises(DepthError, match="depth model returned no positive depth"):
        output_to_image(negative, placement, (8, 6), "depth")
    inverse = output_to_image(-negative, placement, (8, 6), "depth")
    assert inverse.shape == (6, 8) and inverse[0, 0] == pytest.approx(1.0) and inverse[-1, -1] == pytest.approx(1 / 12)


def test_validate_depth() -> None:
    ramp = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    validate_depth(ramp)
    with pytest.raises(DepthError, match="returned NaN"):
        validate_depth(np.where(ramp > 0.5, np.nan, ramp))
    with pytest.raises(DepthError, match="returned inf"):
        validate_depth(np.where(ramp > 0.5, np.inf, ramp))
    with pytest.raises(DepthError, match="constant"):
        validate_depth(np.full((3, 4), 7.0, np.float32))
    assert issubclass(DepthError, ValueError)


def test_images_must_be_uint8_rgb(models) -> None:
    model = load(models["midas_small"], MIDAS_SPEC)
    with pytest.raises(
        ValueError, match=r"images\[1\] must be a non-empty \(H, W, 3\) uint8 RGB image, got shape \(64, 64, 3\) dtype float32"
    ):
        model.predict([smooth_image(64, 64), smooth_image(64, 64).astype(np.float32)])


# --- processes and provenance ---------------------------------------------------------------------


def test_model_pickles_without_its_session(models) -> None:
    model = load(models["da_dynamic"], DA_SPEC)
    image = smooth_image(200, 150)
    before = model.predict([image])[0].depth
    clone = pickle.loads(pickle.dumps(model))
    assert clone._session is None
    np.testing.assert_array_equal(clone.predict([image])[0].depth, before)
    assert clone.providers == ["CPUExecutionProvider"]
    assert model.sha256 == zoo.sha256_file(models["da_dynamic"])


# --- depth cache ----------------------------------------------------------------------------------


def test_cache_skips_inference_and_depends_on_spec(models, tmp_path: Path) -> None:
    images = [smooth_image(200, 150), smooth_image(150, 200)]
    on = {"cache": True, "cache_dir": str(tmp_path / "cache")}
    model = load(models["da_dynamic"], DA_SPEC, **on)
    first = model.predict(images)
    paths = [Path(p.cache_path) for p in first]
    assert all(p.is_file() and p.parent.parent == tmp_path / "cache" and p.parent.name == p.name[:2] for p in paths)
    model._session = SpySession(model.session, fail=True)
    second = model.predict(images)
    for a, b in zip(first, second, strict=False):
        np.testing.assert_array_equal(a.depth, b.depth)
        assert a.inference_size == b.inference_size and a.cache_path == b.cache_path
    other = load(models["da_dynamic"], DA_SPEC | {"normalisation": "half"}, **on)
    assert other.predict(images[:1])[0].cache_path != first[0].cache_path


def test_a_cache_entry_is_read_only_as_far_as_a_map_of_its_images_size(tmp_path: Path) -> None:
    """A run read a shared cache's (or a handed-over folder's) entry whole and decoded what its
    header stated: a sparse file of gigabytes, a small map stating another size, each recomputed now."""
    path = tmp_path / "ab" / f"ab{'0' * 62}.exr"
    values = np.linspace(-1, 3, 20, dtype=np.float32).reshape(4, 5)
    store_cached(path, values)
    np.testing.assert_array_equal(load_cached(path, shape=(4, 5)), values)
    assert load_cached(path, shape=(5, 4)) is None  # its header states 4 x 5
    with open(path, "r+b") as handle:
        handle.truncate(600 * 2**20)  # sparse: no disk, but read whole it took 600 MiB
    assert read_entry(path, (4, 5)) is None and load_cached(path, shape=(4, 5)) is None
    png = tmp_path / "view.png"
    png.write_bytes(encode_png(np.zeros((4, 5, 3), np.uint8)))
    assert read_entry(png, (4, 5)) == png.read_bytes() and read_entry(png, (40, 50)) is None


def test_cache_files(tmp_path: Path) -> None:
    key = "ab" + "0" * 62
    path = Path(cache_path(tmp_path, key))
    assert path == tmp_path / "ab" / f"{key}.exr"
    values = np.linspace(-1, 3, 20, dtype=np.float32).reshape(4, 5)
    store_cached(path, values)
    np.testing.assert_array_equal(load_cached(path), values)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind
    path.write_bytes(b"truncated")
    assert load_cached(path) is None
    assert load_cached(tmp_path / "missing.exr") is None
    with pytest.raises(ValueError, match="64 hex digits"):
        cache_path(tmp_path, "../escape")


# --- inspection -----------------------------------------------------------------------------------


def test_inspect_reports_signature_and_baked_normalisation(models) -> None:
    large = inspect_model(models["midas_large"])
    json.dumps(large)
    assert large["inputs"] == [{"name": "0", "type": "tensor(float)", "shape": [1, 3, 384, 384]}]
    assert large["outputs"] == [{"name": "depth", "type": "tensor(float)", "shape": [1, 384, 384]}]
    assert large["normalisation_baked"] and large["baked_normalisation"] == "imagenet"
    assert large["baked_input_range"] == "0-1" and large["suggested_normalisation"] == "none"
    metric = inspect_model(models["metric_fp16"])
    pixel_values = {"name": "pixel_values", "type": "tensor(float16)", "shape": [1, 3, "height", "width"]}
    assert metric["inputs"][0] == pixel_values
    assert [o["name"] for o in metric["outputs"]] == ["predicted_depth", "predicted_normal", "normal_confidence"]
    assert metric["baked_input_range"] == "0-255" and metric["suggested_normalisation"] == "raw255"
    small = inspect_model(models["midas_small"])
    assert not small["normalisation_baked"] and small["baked_normalisation"] is None
    assert small["sha256"] == zoo.sha256_file(models["midas_small"])


def test_inspect_says_the_layout_of_an_input_with_no_fixed_channels_is_a_guess(models, tmp_path: Path) -> None:
    """An input whose shape shows no 3 channels gets the default layout nchw with a note that it
    is a guess; one whose shape shows them gets no such note."""
    free = inspect_model(om.make_nhwc_like(tmp_path / "free.onnx", channels="c"))
    assert free["suggested_spec"]["layout"] == "nchw"
    assert "does not show where its 3 channels are, so the spec's layout nchw" in " ".join(free["notes"])
    shown = inspect_model(models["nhwc"])
    assert shown["suggested_spec"]["layout"] == "nhwc"
    assert "3 channels are" not in " ".join(shown["notes"])


@pytest.mark.parametrize(("content", "message"), NOT_A_MODEL)
def test_inspect_says_a_file_is_empty_or_a_git_lfs_pointer(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "model.onnx"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=re.escape(f"{path} {message}")):
        inspect_model(path)


def test_inspect_finds_a_normalisation_whose_constants_are_reshaped_or_cast(tmp_path: Path) -> None:
    """An export without constant folding (or a float16 conversion) feeds Sub/Div through
    Unsqueeze, Cast and Reshape: still ImageNet inside, so the spec feeds RGB/255 (none), not a
    second ImageNet normalisation."""
    description = inspect_model(om.make_unfolded_normalisation_like(tmp_path / "model.onnx"))
    assert [(e["op"], e["matches"]) for e in description["normalisation_evidence"]] == [
        ("Sub", "imagenet mean"),
        ("Div", "imagenet std"),
    ]
    assert description["baked_input_range"] == "0-1" and description["suggested_spec"]["normalisation"] == "none"
    model = load_depth_model({"model": str(tmp_path / "model.onnx"), "spec": description["suggested_spec"]}, threads=1)
    image = smooth_image(384, 384)
    (prediction,) = model.predict([image])
    imagenet = normalisation_coefficients("imagenet")
    np.testing.assert_allclose(prediction.depth, weighted(image, *imagenet), rtol=1e-3, atol=1e-3)


def test_inspect_names_what_a_point_map_graph_needs(tmp_path: Path) -> None:
    description = inspect_model(om.make_moge2_like(tmp_path / "moge.onnx"))
    assert description["suggested_spec"]["input"] == "image" and description["suggested_spec"]["output"] == "points"
    notes = " ".join(description["notes"])
    assert "extra_inputs: {num_tokens: VALUE}" in notes and "is a point map: the spec needs points" in notes
    assert "# extra_inputs: {num_tokens: VALUE}" in spec_yaml(description)
    with pytest.raises(ModelSpecError, match="exactly one image input"):  # the suggestion alone does not bind
        load_depth_model({"model": str(tmp_path / "moge.onnx"), "spec": description["suggested_spec"]}, threads=1)


@pytest.mark.parametrize(
    ("build", "output", "normalisation", "note"),
    [
        (om.make_uint8_nhwc_like, "depth", "raw255", "the input is uint8"),
        (om.make_normals_first_like, "predicted_depth", "imagenet", "'predicted_normal' [1, 3, 'height', 'width'] has several"),
    ],
)
def test_inspect_suggests_a_spec_that_binds_for_uint8_inputs_and_normals_first(
    tmp_path: Path, build, output: str, normalisation: str, note: str
) -> None:
    description = inspect_model(build(tmp_path / "model.onnx"))
    spec = description["suggested_spec"]
    assert (spec["output"], spec["normalisation"]) == (output, normalisation)
    assert note in " ".join(description["notes"])
    model = load_depth_model({"model": str(tmp_path / "model.onnx"), "spec": spec}, threads=1)
    prediction = model.predict([smooth_image(40, 30)])[0]
    assert prediction.error is None and prediction.depth.shape == (30, 40)


@pytest.mark.parametrize(
    ("names", "chosen", "reason"),
    [
        (("confidence", "depth"), "depth", "its name says depth"),
        (("depth_sigma", "out"), "out", "the first whose name says no confidence"),
        (("a", "b"), "a", "the first of them"),
    ],
)
def test_inspect_names_the_one_map_outputs_and_prefers_the_depth(
    tmp_path: Path, names: tuple[str, str], chosen: str, reason: str
) -> None:
    """A confidence exported before the depth is not read as the depth (its disparities would
    be wrong), and the note says which of the one-map outputs the spec reads."""
    description = inspect_model(om.make_two_maps_like(tmp_path / "model.onnx", names))
    assert description["suggested_spec"]["output"] == chosen
    note = f"outputs {names[0]!r}, {names[1]!r} are each one map per image: the spec reads {chosen!r} ({reason}"
    assert note in " ".join(description["notes"])


def test_inspect_names_the_focal_output_a_depth_pro_like_graph_needs(tmp_path: Path) -> None:
    description = inspect_model(om.make_focal_output_like(tmp_path / "pro.onnx"))
    note = "output 'focallength_px' ['batch_size'] is one value per image"
    assert description["suggested_spec"]["output"] == "predicted_depth" and note in " ".join(description["notes"])
    spec = {**description["suggested_spec"], "output_kind": "metric_depth", "focal_output": "focallength_px"}
    prediction = load_depth_model({"model": str(tmp_path / "pro.onnx"), "spec": spec}, threads=1).predict([smooth_image(56, 56)])[
        0
    ]
    assert prediction.focal_px == pytest.approx(50.0)


@pytest.mark.parametrize(
    ("name", "build"),
    [
        ("midas_v21_small", om.make_midas_small_like),
        ("metric3d_v2_small", lambda p: om.make_metric_like(p, fp16=True)),
        ("moge2_vits", om.make_moge2_like),
    ],
)
def test_inspect_gives_the_zoo_spec_of_a_file_with_its_published_digest(
    name: str, build, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What a graph cannot say (Metric3D: metric depth at focal 1000 px, letterboxed into
    1064x616; MoGe-2: its num_tokens and point-map outputs) comes from the zoo entry the file's
    SHA-256 names; the pasted block binds and reads the output as the entry does."""
    path = build(tmp_path / "model.onnx")
    entry = zoo.ZOO[name]
    monkeypatch.setitem(zoo.ZOO, name, dataclasses.replace(entry, sha256=zoo.sha256_file(path)))
    description = inspect_model(path)
    assert description["zoo_entry"] == name and f"models pull {name}" in description["notes"][0]
    pasted = yaml.safe_load(spec_yaml(description))["depth"]
    assert pasted == {"model": str(path), "spec": description["suggested_spec"]}
    assert {k: v for k, v in pasted["spec"].items() if k in entry.spec} == entry.spec
    model = load_depth_model(pasted, threads=1)
    assert model.spec == load_depth_model({"model": str(path), "spec": entry.spec}, threads=1).spec
    image = smooth_image(160, 120)
    (prediction,) = model.predict([image])
    assert prediction.error is None and prediction.kind == model.kind
    if name == "metric3d_v2_small":  # metres, for the canonical camera of 1000 px at the input's scale
        grey = image.astype(np.float32).mean(-1)
        # the graph's output has half the canvas's resolution: its pixel on each side of the
        # image, half padding, is left out
        np.testing.assert_allclose(prediction.depth[:, 1:-1], 1 / (1 + grey[:, 1:-1] / 255), rtol=0.02)
        assert prediction.focal_px == pytest.approx(1000 * 160 / 821)  # the image is 821 px wide on the canvas


def test_inspect_reads_a_depth_pro_like_export_with_external_data(tmp_path: Path) -> None:
    """onnx-community's Depth Pro: weights in model.onnx_data beside the graph, a focal length
    output. The suggestion reads metric depth and the focal length; with the model card's
    normalisation (half, docs/depth.md) the run gives the graph's metres and focal length."""
    path = om.make_focal_output_like(tmp_path / "model.onnx", external_data="model.onnx_data")
    description = inspect_model(path)
    data = tmp_path / "model.onnx_data"
    assert description["external_data"] == [{"file": "model.onnx_data", "bytes": data.stat().st_size}]
    assert description["sha256"] == zoo.sha256_file(path)
    notes = " ".join(description["notes"])
    assert "'model.onnx_data'" in notes and "is the .onnx file's alone" in notes
    spec = description["suggested_spec"]
    assert (spec["output"], spec["output_kind"], spec["focal_output"]) == ("predicted_depth", "metric_depth", "focallength_px")
    model = load_depth_model({"model": str(path), "spec": {**spec, "normalisation": "half"}}, threads=1)
    image = smooth_image(112, 84)
    (prediction,) = model.predict([image])
    expected = 1 + np.abs(weighted(image, *normalisation_coefficients("half")))
    np.testing.assert_allclose(prediction.depth, expected, rtol=0.02)
    assert prediction.kind == "metric_depth" and prediction.focal_px == pytest.approx(50.0 * 112 / 56)


def test_a_model_with_external_data_is_recorded_with_its_weights(tmp_path: Path) -> None:
    """Depth Pro's export keeps its weights in model.onnx_data: the SHA-256 a run records (and
    the depth cache's key) covers that file, so other weights beside the same graph are another
    model, not the cached maps of the first."""
    (tmp_path / "pro").mkdir(), (tmp_path / "other").mkdir()
    path = om.make_focal_output_like(tmp_path / "pro" / "model.onnx", focal=50.0, external_data="model.onnx_data")
    other = om.make_focal_output_like(tmp_path / "other" / "model.onnx", focal=60.0, external_data="model.onnx_data")
    assert path.read_bytes() == other.read_bytes()  # the same graph: only the weights differ
    section = {"model": str(path), "spec": om.FOCAL_OUTPUT_SPEC}
    model = load_depth_model(section, threads=1)
    lines = f"{zoo.sha256_file(path)}  model.onnx\n{zoo.sha256_file(path.with_name('model.onnx_data'))}  model.onnx_data\n"
    assert model.sha256 == hashlib.sha256(lines.encode()).hexdigest() != zoo.sha256_file(path)
    image = smooth_image(56, 56)
    key = model.cache_file(image, tmp_path / "cache")
    shutil.copyfile(other.with_name("model.onnx_data"), path.with_name("model.onnx_data"))
    replaced = load_depth_model(section, threads=1)
    assert replaced.sha256 != model.sha256 and replaced.cache_file(image, tmp_path / "cache") != key
    assert replaced.predict([image])[0].focal_px == pytest.approx(60.0)
    path.with_name("model.onnx_data").unlink()
    with pytest.raises(ModelSpecError, match="its external data file 'model.onnx_data' is missing"):
        load_depth_model(section, threads=1)
    path.with_name("model.onnx_data").symlink_to(other.with_name("model.onnx_data"))  # leads out of its folder
    with pytest.raises(ModelSpecError, match="'model.onnx_data' is outside the model's folder"):
        load_depth_model(section, threads=1)


def test_a_several_channel_output_with_a_free_width_is_refused_at_load(tmp_path: Path) -> None:
    spec = {"normalisation": "imagenet", "output_kind": "inverse_depth", "size": {"policy": "multiple", "short_side": 64}}
    with pytest.raises(
        ModelSpecError, match=r"'predicted_normal' \[1, 3, 'height', 'width'\] has several channels.*set spec.output"
    ):
        load_depth_model({"model": str(om.make_normals_first_like(tmp_path / "n.onnx")), "spec": spec}, threads=1)


# --- precomputed depth ----------------------------------------------------------------------------


def encode_pfm(values: np.ndarray, little_endian: bool) -> bytes:
    height, width = values.shape
    header = f"Pf\n{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode()
    return header + np.ascontiguousarray(values[::-1], "<f4" if little_endian else ">f4").tobytes()


def test_precomputed_readers(tmp_path: Path) -> None:
    values = np.arange(12, dtype=np.float32).reshape(3, 4) * 100
    np.save(tmp_path / "a.npy", values)
    np.savez(tmp_path / "b.npz", values)
    np.savez(tmp_path / "c.npz", rgb=np.zeros(3), disparity=values)
    np.savez(tmp_path / "d.npz", x=values, y=values)
    cv2.imwrite(str(tmp_path / "e.png"), values.astype(np.uint16))
    (tmp_path / "f.exr").write_bytes(encode_exr(values))
    (tmp_path / "g.pfm").write_bytes(encode_pfm(values, little_endian=True))
    (tmp_path / "h.pfm").write_bytes(encode_pfm(values, little_endian=False))
    for name in ["a.npy", "b.npz", "c.npz", "e.png", "f.exr", "g.pfm", "h.pfm"]:
        read = read_depth_file(tmp_path / name)
        assert read.dtype == np.float32
        np.testing.assert_array_equal(read, values, err_msg=name)
    with pytest.raises(ValueError, match="holds arrays \\['x', 'y'\\]"):
        read_depth_file(tmp_path / "d.npz")
    cv2.imwrite(str(tmp_path / "eight.png"), values.astype(np.uint8))
    with pytest.raises(ValueError, match="must be 16-bit single-channel"):
        read_depth_file(tmp_path / "eight.png")
    with pytest.raises(ValueError, match="unsupported depth file x.tiff"):
        read_depth_file(tmp_path / "x.tiff")


def test_an_nchw_npy_map_is_read_as_its_last_two_axes(tmp_path: Path) -> None:
    # a network's (1, 1, H, W) output saved with np.save; a shape with another axis above 1 is no map
    values = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.save(tmp_path / "nchw.npy", values[None, None])
    np.testing.assert_array_equal(read_depth_file(tmp_path / "nchw.npy"), values)
    for shape in [(2, 1, 3, 4), (1, 3, 4, 1)]:
        np.save(tmp_path / "other.npy", np.zeros(shape, np.float32))
        with pytest.raises(ValueError, match=r"expected a 2-D real-valued array, got float32 with shape \(" + str(shape[0])):
            read_depth_file(tmp_path / "other.npy")


def test_start_up_reads_the_first_precomputed_map(tmp_path: Path) -> None:
    # an 8-bit or colour PNG (Depth Anything's run.py output) passed validate, then failed every
    # image as depth.unreadable; the first file the pattern gives is read at start-up
    from mfsgen.common.steps import StartUpError, StepResources
    from mfsgen.common.storage import DEFAULT
    from mfsgen.depth.settings import DepthSettings, PrecomputedSettings
    from mfsgen.depth.step import DepthStep
    from mfsgen.sources.listing import InputImage

    (tmp_path / "depth").mkdir()
    inputs = tuple(InputImage(i, str(tmp_path), f"img{i}.jpg", "d") for i in range(3))
    resources = StepResources(run_name="t", seed=0, threads=1, inputs=inputs, settings={}, cache_dirs={}, storage=DEFAULT)
    settings = DepthSettings(model="precomputed", precomputed=PrecomputedSettings("depth/{stem}.png", "inverse_depth"))
    grey = np.full((6, 8), 100, np.uint8)
    for name, image in [("eight", grey), ("colour", np.dstack([grey] * 3))]:
        cv2.imwrite(str(tmp_path / "depth" / "img1.png"), image)  # img0 has none: the first found is read
        with pytest.raises(StartUpError) as refused:
            DepthStep.start_up(settings, resources)
        shape = image.shape
        assert str(refused.value) == (
            f"depth.precomputed.pattern: the map of img1.jpg, {tmp_path / 'depth' / 'img1.png'}, is unreadable (the run "
            f"would fail it as depth.unreadable): img1.png is uint8 with shape {shape}; depth PNGs must be 16-bit "
            "single-channel"
        ), name
    cv2.imwrite(str(tmp_path / "depth" / "img1.png"), grey.astype(np.uint16))
    DepthStep.start_up(settings, resources)


def test_pfm_errors() -> None:
    with pytest.raises(ValueError, match="3 channels"):
        decode_pfm(b"PF\n2 2\n-1\n" + bytes(48))
    with pytest.raises(ValueError, match="truncated: 8 of 16"):
        decode_pfm(b"Pf\n2 2\n-1\n" + bytes(8))
    with pytest.raises(ValueError, match="not a PFM file"):
        decode_pfm(b"P6\n2 2\n255\n")


def test_pattern_placeholders(tmp_path: Path) -> None:
    root = tmp_path / "images"
    source = root / "city" / "frame_01.jpg"
    assert resolve_pattern("/d/{stem}.npy", source, root) == Path("/d/frame_01.npy")
    assert resolve_pattern("/d/{name}.npy", source, root) == Path("/d/frame_01.jpg.npy")
    assert resolve_pattern("depth/{relpath}.png", "city/frame_01.jpg", root) == root / "depth/city/frame_01.png"
    with pytest.raises(ValueError, match="unknown placeholders \\['index'\\]"):
        resolve_pattern("/d/{index}.npy", source, root)
    with pytest.raises(ValueError, match="not inside its input root"):
        resolve_pattern("/d/{relpath}.npy", tmp_path / "elsewhere.jpg", root)


def test_load_precomputed(tmp_path: Path) -> None:
    values = np.linspace(1, 2, 20, dtype=np.float32).reshape(4, 5)
    (tmp_path / "depth").mkdir()
    np.save(tmp_path / "depth" / "img.npy", values)
    loaded = load_precomputed("depth/{stem}.npy", "disparity", "img.jpg", tmp_path, scale=0.5)
    np.testing.assert_array_equal(loaded, values * 0.5)
    with pytest.raises(FileNotFoundError, match="precomputed depth not found: .*other.npy"):
        load_precomputed("depth/{stem}.npy", "depth", "other.jpg", tmp_path)
    with pytest.raises(ModelSpecError, match="precomputed kind must be one of"):
        load_precomputed("depth/{stem}.npy", "metres", "img.jpg", tmp_path)


def test_the_files_a_pattern_shares_are_found_once_per_process(tmp_path: Path, monkeypatch) -> None:
    # a shard's steps are built for each shard: the map over the whole input list must not be
    # made again each time (600,000 inputs took 15 s a shard)
    from mfsgen.common.steps import Sample, StepResources
    from mfsgen.common.storage import DEFAULT
    from mfsgen.depth import sources, step
    from mfsgen.depth.settings import DepthSettings, PrecomputedSettings
    from mfsgen.depth.step import DepthStep
    from mfsgen.sources.listing import InputImage

    (tmp_path / "depth").mkdir()
    np.save(tmp_path / "depth" / "img.npy", np.ones((4, 5), np.float32))
    inputs = (InputImage(0, str(tmp_path / "a"), "img.jpg", "d"), InputImage(1, str(tmp_path / "b"), "img.jpg", "d"))
    resources = StepResources(
        run_name="t", seed=0, threads=1, inputs=inputs, settings={}, cache_dirs={"depth": str(tmp_path)}, storage=DEFAULT
    )
    made = []
    monkeypatch.setattr(step, "shared_files", lambda *args: made.append(args) or sources.shared_files(*args))
    settings = DepthSettings(
        model="precomputed", precomputed=PrecomputedSettings(str(tmp_path / "depth/{stem}.npy"), "disparity")
    )
    for _ in range(3):  # three shards of one process
        samples = [Sample(i.index, f"{i.index:09d}", 0, i.root, i.source, i.dataset) for i in inputs]
        for sample in samples:
            sample.image = np.zeros((4, 5, 3), np.uint8)
        DepthStep.build(settings, resources)(samples)
        assert [s.failure.code for s in samples] == ["depth.ambiguous"] * 2
    assert len(made) == 1


def test_match_image_size() -> None:
    disparity = np.full((100, 200), 10.0, np.float32)
    disparity[:, 100:] = 30.0
    matched = match_image_size(disparity, (200, 400), "disparity")
    assert matched.shape == (200, 400) and matched.min() == 20.0 and matched.max() == 60.0  # pixels scale with width
    np.testing.assert_array_equal(match_image_size(disparity, (100, 200), "disparity"), disparity)
    sparse = np.full((100, 200), np.nan, np.float32)
    sparse[::10, ::10] = 5.0
    resized = match_image_size(sparse, (50, 100), "depth")
    assert set(np.unique(resized[np.isfinite(resized)])) == {5.0}  # nearest: no NaN bleeding into values
    with pytest.raises(ValueError, match=r"does not match the image's aspect \(200x200\)$"):
        match_image_size(disparity, (200, 200), "disparity")
    # a map of a portrait photo's stored pixels (EXIF orientation 6), which the images step turned upright
    with pytest.raises(ValueError) as turned:
        match_image_size(np.ones((480, 640), np.float32), (811, 608), "depth")
    assert str(turned.value) == (
        "precomputed depth is 640x480, which does not match the image's aspect (608x811); it does with width and height "
        "swapped: a map of the photo before its EXIF rotation? save maps of the upright image (EXIF orientation applied)"
    )
    with pytest.raises(ValueError, match="no valid pixel"):
        match_image_size(np.zeros((10, 20), np.float32), (10, 20), "depth")


def test_a_hugging_face_snapshot_of_a_model_with_external_data_is_recorded(tmp_path: Path) -> None:
    """A Hugging Face cache snapshot keeps every file as a link into ``blobs/`` (model.onnx and
    model.onnx_data alike), which ONNX Runtime reads: the data file is beside the model by its
    name, wherever the link leads. Only a location naming a path out of the folder is refused."""
    blobs, snapshot = tmp_path / "blobs", tmp_path / "snapshots" / "rev"
    blobs.mkdir(), snapshot.mkdir(parents=True)
    om.make_focal_output_like(blobs / "model.onnx", external_data="model.onnx_data")
    for name, blob in (("model.onnx", "graph-blob"), ("model.onnx_data", "data-blob")):
        (blobs / name).rename(blobs / blob)
        (snapshot / name).symlink_to(Path("../../blobs") / blob)
    path = snapshot / "model.onnx"
    lines = f"{zoo.sha256_file(path)}  model.onnx\n{zoo.sha256_file(blobs / 'data-blob')}  model.onnx_data\n"
    assert model_digest(path) == hashlib.sha256(lines.encode()).hexdigest()
    assert load_depth_model({"model": str(path), "spec": om.FOCAL_OUTPUT_SPEC}, threads=1).sha256 == model_digest(path)
    model = onnx.load(path, load_external_data=False)
    for tensor in model.graph.initializer:
        for entry in tensor.external_data:
            if entry.key == "location":
                entry.value = "../data-blob"  # a name that leads out of the folder
    (blobs / "data-blob").rename(snapshot.parent / "data-blob")
    outside = snapshot / "outside.onnx"
    onnx.save(model, outside)
    with pytest.raises(ModelSpecError, match="'../data-blob' is outside the model's folder"):
        model_digest(outside)


def test_external_data_of_a_subgraph_or_a_constant_node_is_recorded(tmp_path: Path) -> None:
    """onnx.save moves the initializers of If/Loop bodies outside too (and Constant nodes'
    values with convert_attribute): the digest covers those files as the graph's own."""
    weights = onnx.numpy_helper.from_array(np.full(256, 2.0, np.float32), "w")
    branch = onnx.helper.make_graph(
        [onnx.helper.make_node("Mul", ["x", "w"], ["branch_y"])],
        "branch",
        [],
        [onnx.helper.make_tensor_value_info("branch_y", onnx.TensorProto.FLOAT, [256])],
        [weights],
    )
    value = onnx.numpy_helper.from_array(np.full(256, 3.0, np.float32), "c")
    nodes = [
        onnx.helper.make_node("Constant", [], ["three"], value=value),
        onnx.helper.make_node("If", ["condition"], ["y"], then_branch=branch, else_branch=branch),
        onnx.helper.make_node("Mul", ["y", "three"], ["z"]),
    ]
    inputs = [
        onnx.helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [256]),
        onnx.helper.make_tensor_value_info("condition", onnx.TensorProto.BOOL, []),
    ]
    graph = onnx.helper.make_graph(nodes, "g", inputs, [onnx.helper.make_tensor_value_info("z", onnx.TensorProto.FLOAT, [256])])
    model = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", 17)])
    path = tmp_path / "model.onnx"
    onnx.save(model, path, save_as_external_data=True, location="w.bin", size_threshold=0, convert_attribute=True)
    assert model_digest(path) != zoo.sha256_file(path)
    before = model_digest(path)
    data = tmp_path / "w.bin"
    data.write_bytes(data.read_bytes()[::-1])
    assert model_digest(path) != before


def test_a_big_model_in_one_file_is_hashed_not_parsed(tmp_path: Path, monkeypatch) -> None:
    """A model whose weights are inside its file names no external data: it is hashed only
    (parsing a 1.3 GB graph held 2.5 GB in memory in every worker that loads it; one past 2 GB
    cannot be parsed)."""
    path = om.make_focal_output_like(tmp_path / "model.onnx")

    parsed, load = [], onnx.load
    monkeypatch.setattr(onnx, "load", lambda *args, **kwargs: parsed.append(args) or load(*args, **kwargs))
    assert model_digest(path) == zoo.sha256_file(path) and not parsed
