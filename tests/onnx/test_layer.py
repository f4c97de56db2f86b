"""The ONNX layer itself: one dtype table, layouts, the image batch, tensor roles and pickling,
shared by the depth, inpainting and stereo models."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from mfsgen.depth.spec import ModelSpec, bind_spec
from mfsgen.evaluation.stereo_model import StereoModel, StereoSpec
from mfsgen.onnx import runtime
from mfsgen.onnx.network import OnnxNetwork
from mfsgen.onnx.tensors import (
    DTYPES,
    FLOAT_TYPES,
    IMAGE_TYPES,
    NUMBER_TYPES,
    ModelSpecError,
    TensorSignature,
    check_fixed_size,
    image_batch,
    image_layout,
    normalisation_coefficients,
)
from mfsgen.synthesis.inpaint_spec import InpaintSpec, bind_inpaint_spec
from tests.evaluation.test_eval_cli import stereo_onnx


def test_every_role_reads_the_one_dtype_table() -> None:
    for accepted in (IMAGE_TYPES, FLOAT_TYPES, NUMBER_TYPES):
        assert set(accepted) <= set(DTYPES)
    assert DTYPES["tensor(float16)"] is np.float16 and DTYPES["tensor(uint8)"] is np.uint8


@pytest.mark.parametrize(
    ("shape", "requested", "expected"),
    [((1, 3, "h", "w"), None, "nchw"), ((1, "h", "w", 3), None, "nhwc"), (("n", "c", "h", "w"), "nhwc", "nhwc")],
)
def test_image_layout_from_the_graph_or_the_spec(shape, requested, expected) -> None:
    assert image_layout(requested, TensorSignature("x", "tensor(float)", shape)) == expected


def test_image_layout_refuses_what_contradicts_the_graph() -> None:
    with pytest.raises(ModelSpecError, match="cannot tell the layout of left input 'x'"):
        image_layout(None, TensorSignature("x", "tensor(float)", ("n", "c", "h", "w")), "left input")
    with pytest.raises(ModelSpecError, match="puts channels on axis 1, but input 'x' .* has its 3 channels on axis 3"):
        image_layout("nchw", TensorSignature("x", "tensor(float)", (1, 8, 8, 3)))
    with pytest.raises(ModelSpecError, match="has 4 channels; an RGB model needs 3"):
        image_layout("nchw", TensorSignature("x", "tensor(float)", (1, 4, 8, 8)))
    # an inpainting graph's mask (or a grey model) given as a stereo or depth network: no layout gives 3
    with pytest.raises(ModelSpecError, match=r"input 'mask' .* has 3 channels on neither axis 1 nor 3; an RGB model"):
        image_layout(None, TensorSignature("mask", "tensor(float)", ("b", 1, 512, 512)))


def test_fixed_sizes_are_checked_against_the_rule() -> None:
    check_fixed_size((None, None), None, "any", "input")
    check_fixed_size((64, None), (64, 32), "64x32", "input")
    with pytest.raises(ModelSpecError, match="input is fixed at 64x\\? \\(WxH\\) but spec.size is 32x32"):
        check_fixed_size((64, None), (32, 32), "32x32", "input")
    with pytest.raises(ModelSpecError, match="fixed at 8x8"):
        check_fixed_size((8, 8), None, "multiple", "input")


@pytest.mark.parametrize("normalisation", ["none", "imagenet", "half", "raw255"])
@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_image_batch_normalises_then_transposes(normalisation, dtype) -> None:
    pixels = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
    scale, offset = normalisation_coefficients(normalisation)
    expected = (pixels.astype(np.float32) * scale + offset).transpose(0, 3, 1, 2).astype(dtype)
    batch = image_batch(pixels, normalisation, "nchw", dtype)
    assert batch.flags.c_contiguous and batch.dtype == dtype
    np.testing.assert_array_equal(batch, expected)
    np.testing.assert_array_equal(image_batch(pixels, normalisation, "nhwc", dtype), expected.transpose(0, 2, 3, 1))


def test_a_uint8_input_takes_the_pixels_as_they_are() -> None:
    pixels = np.arange(2 * 4 * 4 * 3, dtype=np.uint8).reshape(2, 4, 4, 3)
    np.testing.assert_array_equal(image_batch(pixels, "raw255", "nhwc", np.uint8), pixels)


def test_each_bound_spec_declares_its_roles() -> None:
    image = TensorSignature("pixel_values", "tensor(float)", ("n", 3, "h", "w"))
    depth = bind_spec(
        ModelSpec.from_dict({"normalisation": "none", "output_kind": "depth", "size": {"policy": "fixed", "size": [8, 8]}}),
        [image],
        [TensorSignature("predicted_depth", "tensor(float)", ("n", "h", "w"))],
    )
    assert depth.roles.inputs == {"image": "pixel_values"} and depth.roles.outputs == {"depth": "predicted_depth"}
    inpaint = bind_inpaint_spec(
        InpaintSpec.from_dict({"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple"}}),
        [
            TensorSignature("img", "tensor(float)", ("n", 3, "h", "w")),
            TensorSignature("holes", "tensor(float)", ("n", 1, "h", "w")),
        ],
        [TensorSignature("out", "tensor(float)", ("n", 3, "h", "w"))],
    )
    assert inpaint.roles.inputs == {"image": "img", "mask": "holes"} and inpaint.roles.outputs == {"fill": "out"}


def test_a_stereo_model_is_an_onnx_network_pickled_without_its_session(tmp_path: Path) -> None:
    model = StereoModel(stereo_onnx(tmp_path / "s.onnx"), StereoSpec(normalisation="none"))
    assert isinstance(model, OnnxNetwork)
    assert model.bound.roles.inputs == {"left": "left", "right": "right"} and model.bound.spec.layout == "nchw"
    left, right = np.full((20, 40, 3), 51, np.uint8), np.full((20, 40, 3), 102, np.uint8)
    expected = model.predict(left, right, (40, 20))
    before = runtime.sessions_created()
    copy = pickle.loads(pickle.dumps(model))
    assert copy._session is None and runtime.sessions_created() == before
    np.testing.assert_array_equal(copy.predict(left, right, (40, 20)), expected)


def test_a_missing_stereo_model_is_a_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(ModelSpecError, match=f"^file not found: {tmp_path / 'none.onnx'}$"):
        StereoModel(tmp_path / "none.onnx")
