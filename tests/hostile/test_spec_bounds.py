"""Depth and inpainting network sizes are bounded like the stereo one (issue 31, item 9, round
two): a spec asking for an input above 8192 px a side, or a graph fixed at one, is refused with a
message naming the bound, before any allocation of gigabytes."""

from __future__ import annotations

import pytest

from mfsgen.depth.onnx_model import load_depth_model
from mfsgen.depth.spec import ModelSpec, ModelSpecError, TensorSignature, bind_spec
from mfsgen.onnx.sizes import MAX_INFERENCE_SIDE
from mfsgen.synthesis.inpaint_spec import InpaintSpec, bind_inpaint_spec
from tests.helpers.onnx_models import make_midas_v31_like

HUGE = MAX_INFERENCE_SIDE + 1


@pytest.mark.parametrize(
    "size",
    [
        {"policy": "fixed", "size": [100000, 384]},
        {"policy": "pad", "size": [512, HUGE]},
        {"policy": "multiple", "short_side": 100000, "multiple": 14},
        {"policy": "multiple", "short_side": 518, "multiple": 100000},
    ],
)
def test_depth_spec_sizes_above_the_bound_are_refused(size):
    with pytest.raises(ModelSpecError, match=f"greater than the maximum of {MAX_INFERENCE_SIDE}"):
        ModelSpec.from_dict({"normalisation": "imagenet", "output_kind": "inverse_depth", "size": size})


@pytest.mark.parametrize("size", [{"policy": "fixed", "size": [HUGE, 512]}, {"policy": "multiple", "multiple": 100000}])
def test_inpaint_spec_sizes_above_the_bound_are_refused(size):
    with pytest.raises(ModelSpecError, match=f"greater than the maximum of {MAX_INFERENCE_SIDE}"):
        InpaintSpec.from_dict({"normalisation": "none", "size": size})


def test_sizes_at_the_bound_are_accepted():
    spec = ModelSpec.from_dict(
        {"normalisation": "imagenet", "output_kind": "inverse_depth", "size": {"policy": "fixed", "size": [8192, 8192]}}
    )
    assert spec.size is not None and spec.size.canvas == (8192, 8192)


def _image(name: str, channels: int, side: int) -> TensorSignature:
    return TensorSignature(name, "tensor(float)", (1, channels, side, side))


def test_a_depth_graph_fixed_above_the_bound_is_refused_by_name():
    spec = ModelSpec.from_dict({"normalisation": "imagenet", "output_kind": "inverse_depth"})
    graph = ([_image("image", 3, 100000)], [TensorSignature("depth", "tensor(float)", (1, 100000, 100000))])
    with pytest.raises(
        ModelSpecError, match=r"'image' \[1, 3, 100000, 100000\] is fixed at 100000x100000 \(WxH\), above 8192 px"
    ):
        bind_spec(spec, *graph)


def test_an_inpainting_graph_fixed_above_the_bound_is_refused_by_name():
    spec = InpaintSpec.from_dict({"normalisation": "none"})
    inputs = [_image("image", 3, 20000), _image("mask", 1, 20000)]
    with pytest.raises(ModelSpecError, match="is fixed at 20000x20000 \\(WxH\\), above 8192 px a side"):
        bind_inpaint_spec(spec, inputs, [_image("output", 3, 20000)])


def test_loading_a_depth_file_fixed_above_the_bound_fails_before_inference(tmp_path):
    model = make_midas_v31_like(tmp_path / "huge.onnx", HUGE)  # a few hundred bytes: the size is only declared
    section = {"model": str(model), "spec": {"normalisation": "none", "output_kind": "inverse_depth"}}
    with pytest.raises(ModelSpecError, match=f"is fixed at {HUGE}x{HUGE}"):
        load_depth_model(section, threads=1)
