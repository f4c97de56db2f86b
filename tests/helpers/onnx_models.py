"""Tiny ONNX models with the exact signatures of the zoo's networks, built with the `onnx` package.

Each computes a known function of its input so that tests can check resizing, normalisation and
output conversion numerically:

* the "depth" is ``sum_c CHANNEL_WEIGHTS[c] * x[c]`` of the (normalised) input, same resolution;
* the metric model outputs depth ``1 / (1 + mean_c(rgb) / 255)`` at half resolution (so its
  inverse depth is ``1 + grey / 255``), with ImageNet normalisation baked in like Metric3D's.

Every function writes the model to ``path`` and returns ``path``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

CHANNEL_WEIGHTS = (1.0, 0.5, 0.25)
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def _save(path: Path, nodes, inputs, outputs, initializers, opset: int = 17, external_data: str | None = None) -> Path:
    """external_data: the file beside ``path`` that gets every initializer (as Depth Pro's
    ``model.onnx_data``), else None (one file)."""
    graph = helper.make_graph(nodes, Path(path).stem, inputs, outputs, initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="mfsgen-tests")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    if external_data is None:
        onnx.save(model, path)
    else:
        onnx.save(model, path, save_as_external_data=True, location=external_data, size_threshold=0)
    return Path(path)


def _weights(name: str = "weights", dtype=np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.array(CHANNEL_WEIGHTS, dtype).reshape(1, 3, 1, 1), name)


def _weighted_sum(x: str, out: str) -> list[onnx.NodeProto]:
    """(N, 3, H, W) -> (N, H, W): Conv with the 1x1 channel weights, then drop the channel axis."""
    return [
        helper.make_node("Conv", [x, "weights"], ["summed"]),
        helper.make_node("Squeeze", ["summed", "channel_axis"], [out]),
    ]


_CHANNEL_AXIS = numpy_helper.from_array(np.array([1], np.int64), "channel_axis")


def _image(name: str, shape, elem=TensorProto.FLOAT) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem, shape)


def make_midas_small_like(path: Path) -> Path:
    """MiDaS v2.1 small's signature: input ``0`` 1x3x256x256 (RGB/255), output 1x256x256."""
    return _save(
        path,
        _weighted_sum("0", "depth"),
        [_image("0", [1, 3, 256, 256])],
        [_image("depth", [1, 256, 256])],
        [_weights(), _CHANNEL_AXIS],
    )


def _save_midas_large(path: Path, nodes: list, constants: list) -> Path:
    """A graph of MiDaS v2.1 large's signature (``0`` 1x3x384x384 -> ``depth`` [1, 384, 384])
    whose ``nodes`` end in the weighted sum of the normalised input."""
    return _save(
        path,
        nodes,
        [_image("0", [1, 3, 384, 384])],
        [_image("depth", [1, 384, 384])],
        [_weights(), _CHANNEL_AXIS, *constants],
    )


def make_midas_large_like(path: Path) -> Path:
    """MiDaS v2.1 large's signature, 1x3x384x384, with ImageNet normalisation baked in (Sub, Div)."""
    nodes = [
        helper.make_node("Sub", ["0", "mean"], ["centred"]),
        helper.make_node("Div", ["centred", "std"], ["normalised"]),
        *_weighted_sum("normalised", "depth"),
    ]
    constants = [
        numpy_helper.from_array(IMAGENET_MEAN.reshape(1, 3, 1, 1), "mean"),
        numpy_helper.from_array(IMAGENET_STD.reshape(1, 3, 1, 1), "std"),
    ]
    return _save_midas_large(path, nodes, constants)


def make_unfolded_normalisation_like(path: Path) -> Path:
    """MiDaS v2.1 large's signature (``0`` 1x3x384x384, RGB/255, ImageNet normalisation inside)
    as an export without constant folding writes it: the mean a [3] Constant node unsqueezed to
    [1, 3, 1, 1], the std a float16 [3] initializer cast to float and reshaped; output ``depth``
    [1, 384, 384], the weighted sum of the normalised input."""
    mean = helper.make_tensor("mean_values", TensorProto.FLOAT, [3], IMAGENET_MEAN.tolist())
    nodes = [
        helper.make_node("Constant", [], ["mean_vector"], value=mean),
        helper.make_node("Unsqueeze", ["mean_vector", "spread_axes"], ["mean"]),
        helper.make_node("Cast", ["std_half"], ["std_vector"], to=TensorProto.FLOAT),
        helper.make_node("Reshape", ["std_vector", "per_channel"], ["std"]),
        helper.make_node("Sub", ["0", "mean"], ["centred"]),
        helper.make_node("Div", ["centred", "std"], ["normalised"]),
        *_weighted_sum("normalised", "depth"),
    ]
    constants = [
        numpy_helper.from_array(np.array([0, 2, 3], np.int64), "spread_axes"),
        numpy_helper.from_array(IMAGENET_STD.astype(np.float16), "std_half"),
        numpy_helper.from_array(np.array([1, 3, 1, 1], np.int64), "per_channel"),
    ]
    return _save_midas_large(path, nodes, constants)


def make_depth_anything_like(path: Path, dynamic: bool = True) -> Path:
    """Depth Anything V2's signature: ``image`` [B, 3, H, W] -> ``depth`` [B, H, W].

    Like the real ViT it only accepts heights and widths that are multiples of 14 (a
    SpaceToDepth/DepthToSpace patch round trip fails otherwise). ``dynamic=False``: 1x3x518x518.
    """
    shape_in = ["batch_size", 3, "height", "width"] if dynamic else [1, 3, 518, 518]
    shape_out = ["batch_size", "height", "width"] if dynamic else [1, 518, 518]
    nodes = [
        helper.make_node("SpaceToDepth", ["image"], ["patches"], blocksize=14),
        helper.make_node("DepthToSpace", ["patches"], ["unpatched"], blocksize=14, mode="DCR"),
        *_weighted_sum("unpatched", "depth"),
    ]
    return _save(path, nodes, [_image("image", shape_in)], [_image("depth", shape_out)], [_weights(), _CHANNEL_AXIS])


def make_metric_like(path: Path, fp16: bool = False) -> Path:
    """Metric3D v2 (onnx-community export) signature: ``pixel_values`` [1, 3, H, W] raw 0-255,
    ImageNet normalisation inside the graph, outputs ``predicted_depth`` [1, H/2, W/2] (metric
    depth ``1 / (1 + mean_c(rgb) / 255)``), ``predicted_normal`` and ``normal_confidence``.
    ``fp16``: float16 input and outputs, as in ``model_fp16.onnx``.
    """
    dtype = np.float16 if fp16 else np.float32
    elem = TensorProto.FLOAT16 if fp16 else TensorProto.FLOAT
    mean, std = (IMAGENET_MEAN * 255).reshape(1, 3, 1, 1), (IMAGENET_STD * 255).reshape(1, 3, 1, 1)
    nodes = [
        helper.make_node("Sub", ["pixel_values", "mean"], ["centred"]),
        helper.make_node("Div", ["centred", "std"], ["normalised"]),
        # Undo the normalisation to compute a known function of the raw pixels.
        helper.make_node("Mul", ["normalised", "std"], ["rescaled"]),
        helper.make_node("Add", ["rescaled", "mean"], ["raw"]),
        helper.make_node("AveragePool", ["raw"], ["pooled"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("ReduceMean", ["pooled"], ["grey"], axes=[1], keepdims=0),
        helper.make_node("Div", ["grey", "full_scale"], ["brightness"]),
        helper.make_node("Add", ["brightness", "one"], ["inverse"]),
        helper.make_node("Reciprocal", ["inverse"], ["predicted_depth"]),
        helper.make_node("AveragePool", ["normalised"], ["predicted_normal"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("Sigmoid", ["brightness"], ["normal_confidence"]),
    ]
    constants = [
        numpy_helper.from_array(mean.astype(dtype), "mean"),
        numpy_helper.from_array(std.astype(dtype), "std"),
        numpy_helper.from_array(np.array(255, dtype), "full_scale"),
        numpy_helper.from_array(np.array(1, dtype), "one"),
    ]
    return _save(
        path,
        nodes,
        [_image("pixel_values", [1, 3, "height", "width"], elem)],
        [
            _image("predicted_depth", [1, "out_height", "out_width"], elem),
            _image("predicted_normal", [1, 3, "out_height", "out_width"], elem),
            _image("normal_confidence", [1, "out_height", "out_width"], elem),
        ],
        constants,
    )


def make_nhwc_like(path: Path, channels: int | str = 3) -> Path:
    """A channels-last model: ``input`` [B, H, W, 3] -> ``depth`` [B, H, W] (the weighted sum).
    channels: its last dimension ("c": free, so its shape does not show the layout)."""
    nodes = [
        helper.make_node("Transpose", ["input"], ["nchw"], perm=[0, 3, 1, 2]),
        *_weighted_sum("nchw", "depth"),
    ]
    inputs, outputs = [_image("input", ["b", "h", "w", channels])], [_image("depth", ["b", "h", "w"])]
    return _save(path, nodes, inputs, outputs, [_weights(), _CHANNEL_AXIS])


def make_uint8_nhwc_like(path: Path) -> Path:
    """An export with the preprocessing inside: ``image`` uint8 [1, H, W, 3] (raw RGB) -> ``depth``
    [1, H, W], the weighted sum of the pixels."""
    nodes = [
        helper.make_node("Cast", ["image"], ["pixels"], to=TensorProto.FLOAT),
        helper.make_node("Transpose", ["pixels"], ["nchw"], perm=[0, 3, 1, 2]),
        *_weighted_sum("nchw", "depth"),
    ]
    inputs = [_image("image", [1, "h", "w", 3], TensorProto.UINT8)]
    return _save(path, nodes, inputs, [_image("depth", [1, "h", "w"])], [_weights(), _CHANNEL_AXIS])


def make_normals_first_like(path: Path) -> Path:
    """Depth with normals exported first: ``pixel_values`` [1, 3, H, W] -> ``predicted_normal``
    [1, 3, H, W] (the input), then ``predicted_depth`` [1, H, W] (the weighted sum)."""
    nodes = [
        helper.make_node("Identity", ["pixel_values"], ["predicted_normal"]),
        *_weighted_sum("pixel_values", "predicted_depth"),
    ]
    outputs = [_image("predicted_normal", [1, 3, "height", "width"]), _image("predicted_depth", [1, "height", "width"])]
    return _save(path, nodes, [_image("pixel_values", [1, 3, "height", "width"])], outputs, [_weights(), _CHANNEL_AXIS])


def make_two_maps_like(path: Path, names: tuple[str, str] = ("confidence", "depth")) -> Path:
    """Two outputs of one map per image, as UniDepth- and Metric3D-style exports with a confidence
    beside the depth: ``image`` [B, 3, H, W] -> ``names[0]`` (the input's first channel) then
    ``names[1]`` [B, H, W] (the weighted sum)."""
    nodes = [
        helper.make_node("Slice", ["image", "zero", "one", "channel_axis"], ["first"]),
        helper.make_node("Squeeze", ["first", "channel_axis"], [names[0]]),
        *_weighted_sum("image", names[1]),
    ]
    shape = ["b", "h", "w"]
    ends = [numpy_helper.from_array(np.array([value], np.int64), name) for name, value in (("zero", 0), ("one", 1))]
    outputs = [_image(names[0], shape), _image(names[1], shape)]
    return _save(path, nodes, [_image("image", ["b", 3, "h", "w"])], outputs, [_weights(), _CHANNEL_AXIS, *ends])


def make_flow_stereo_like(path: Path) -> Path:
    """A stereo network that outputs 2-channel flow, as some RAFT-Stereo and CREStereo exports do:
    ``left``, ``right`` [1, 3, H, W] -> ``flow`` [1, 2, H, W] (the first two channels of left − right)."""
    nodes = [
        helper.make_node("Sub", ["left", "right"], ["difference"]),
        helper.make_node("Slice", ["difference", "start", "end", "channel_axis"], ["flow"]),
    ]
    bounds = [numpy_helper.from_array(np.array([v], np.int64), n) for n, v in (("start", 0), ("end", 2))]
    inputs = [_image("left", [1, 3, "h", "w"]), _image("right", [1, 3, "h", "w"])]
    return _save(path, nodes, inputs, [_image("flow", [1, 2, "h", "w"])], [*bounds, _CHANNEL_AXIS])


def make_nan_on_black_model(path: Path) -> Path:
    """Dynamic ``image`` -> ``depth``: the weighted sum divided by the image's maximum, so an
    all-black image gives 0/0 = NaN and a uniform image a constant map."""
    nodes = [
        *_weighted_sum("image", "summed_map"),
        helper.make_node("ReduceMax", ["image"], ["peak"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Unsqueeze", ["peak", "hw_axes"], ["peak_hw"]),
        helper.make_node("Div", ["summed_map", "peak_hw"], ["depth"]),
    ]
    hw_axes = numpy_helper.from_array(np.array([1, 2], np.int64), "hw_axes")
    return _save(
        path,
        nodes,
        [_image("image", ["batch", 3, "height", "width"])],
        [_image("depth", ["batch", "height", "width"])],
        [_weights(), _CHANNEL_AXIS, hw_axes],
    )


def make_two_input_model(path: Path) -> Path:
    """A wrong signature for a depth model: two inputs."""
    nodes = [helper.make_node("Add", ["image", "focal"], ["sum"]), *_weighted_sum("sum", "depth")]
    return _save(
        path,
        nodes,
        [_image("image", [1, 3, 64, 64]), _image("focal", [1, 1, 1, 1])],
        [_image("depth", [1, 64, 64])],
        [_weights(), _CHANNEL_AXIS],
    )


def make_stereo_like(path: Path) -> Path:
    """A stereo matching network's signature: ``left`` and ``right`` [B, 3, H, W] -> ``disparity``."""
    nodes = [helper.make_node("Sub", ["left", "right"], ["difference"]), *_weighted_sum("difference", "disparity")]
    return _save(
        path,
        nodes,
        [_image("left", ["b", 3, "h", "w"]), _image("right", ["b", 3, "h", "w"])],
        [_image("disparity", ["b", "h", "w"])],
        [_weights(), _CHANNEL_AXIS],
    )


def make_rank3_input_model(path: Path) -> Path:
    """A wrong signature for a depth model: an unbatched (3, H, W) input."""
    nodes = [helper.make_node("ReduceMean", ["image"], ["depth"], axes=[0], keepdims=0)]
    return _save(path, nodes, [_image("image", [3, 64, 64])], [_image("depth", [64, 64])], [])


def make_multichannel_output_model(path: Path) -> Path:
    """A wrong signature for a depth model: it outputs 3 channels (an image, not a map)."""
    nodes = [helper.make_node("Identity", ["image"], ["depth"])]
    return _save(path, nodes, [_image("image", [1, 3, 64, 64])], [_image("depth", [1, 3, 64, 64])], [])


def make_patch14_like(
    path: Path,
    input_name: str,
    output_name: str,
    input_shape: list,
    output_shape: list,
) -> Path:
    """A ViT-style depth graph (Depth Anything V1/V2 and their exports): the weighted sum of the
    normalised input at the same resolution, accepting only sides that are multiples of 14.

    ``output_shape`` of rank 3 ([B, H, W]) or 4 ([B, 1, H, W], as Depth Anything V1 writes it).
    """
    nodes = [
        helper.make_node("SpaceToDepth", [input_name], ["patches"], blocksize=14),
        helper.make_node("DepthToSpace", ["patches"], ["unpatched"], blocksize=14, mode="DCR"),
    ]
    if len(output_shape) == 4:
        nodes.append(helper.make_node("Conv", ["unpatched", "weights"], [output_name]))
    else:
        nodes += _weighted_sum("unpatched", output_name)
    return _save(
        path,
        nodes,
        [_image(input_name, input_shape)],
        [_image(output_name, output_shape)],
        [_weights(), _CHANNEL_AXIS],
    )


def make_midas_v31_like(path: Path, size: int) -> Path:
    """julienkay's MiDaS v3.1 / DPT exports: ``input_image`` 1x3xSxS (RGB/255), the (x - 0.5) / 0.5
    normalisation inside, ``output_depth`` 1xSxS."""
    nodes = [
        helper.make_node("Sub", ["input_image", "half"], ["centred"]),
        helper.make_node("Div", ["centred", "half"], ["normalised"]),
        *_weighted_sum("normalised", "output_depth"),
    ]
    half = numpy_helper.from_array(np.full((1, 3, 1, 1), 0.5, np.float32), "half")
    return _save(
        path,
        nodes,
        [_image("input_image", [1, 3, size, size])],
        [_image("output_depth", [1, size, size])],
        [_weights(), _CHANNEL_AXIS, half],
    )


def make_torch_default_names_like(path: Path, size: int = 384) -> Path:
    """A graph exported without input/output names (parkchamchi's DPT hybrid): ``input.1`` and a
    numbered output, 1x3xSxS -> 1xSxS."""
    return _save(
        path,
        _weighted_sum("input.1", "3195"),
        [_image("input.1", [1, 3, size, size])],
        [_image("3195", [1, size, size])],
        [_weights(), _CHANNEL_AXIS],
    )


def make_focal_output_like(path: Path, size: int = 56, focal: float = 50.0, external_data: str | None = None) -> Path:
    """Depth Pro's (onnx-community) signature at a small size: ``pixel_values`` [B, 3, S, S] ->
    ``predicted_depth`` [B, S, S] (metric depth ``1 + |weighted sum|``, > 0) and ``focallength_px``
    [B], here the constant ``focal`` (pixels at the input's scale). external_data: the file
    beside ``path`` holding its weights (``model.onnx_data``), as that export's; None: one file."""
    nodes = [
        helper.make_node("Conv", ["pixel_values", "weights"], ["summed"]),
        # its one channel dropped by an axes attribute: an int64 axes input would sit in the
        # external file too, where ONNX Runtime's shape inference cannot read it
        helper.make_node("ReduceMean", ["summed"], ["weighted_map"], axes=[1], keepdims=0),
        helper.make_node("Abs", ["weighted_map"], ["magnitude"]),
        helper.make_node("Add", ["magnitude", "one"], ["predicted_depth"]),
        helper.make_node("ReduceMean", ["pixel_values"], ["mean"], axes=[1, 2, 3], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["nothing", "focal"], ["focallength_px"]),
    ]
    constants = [
        numpy_helper.from_array(np.array(1, np.float32), "one"),
        numpy_helper.from_array(np.array(0, np.float32), "zero"),
        numpy_helper.from_array(np.array(focal, np.float32), "focal"),
    ]
    return _save(
        path,
        nodes,
        [_image("pixel_values", ["batch_size", 3, size, size])],
        [_image("predicted_depth", ["batch_size", size, size]), _image("focallength_px", ["batch_size"])],
        [_weights(), *constants],
        external_data=external_data,
    )


# The camera and geometry of the MoGe-2-like graph: focal length in half image diagonals, the z
# shift its affine points leave out, the brightness above which it masks pixels (its "sky").
MOGE_FOCAL, MOGE_SHIFT, MOGE_SKY = 1.2, 1.5, 0.9


def _scalar(name: str, value: float, dtype=np.float32) -> onnx.TensorProto:
    return numpy_helper.from_array(np.array(value, dtype), name)


def make_moge2_like(path: Path) -> Path:
    """MoGe-2's ONNX export (microsoft/MoGe docs/onnx.md, dynamic shapes): inputs ``image``
    [batch_size, 3, height, width] in 0-1 and ``num_tokens`` an int64 scalar; outputs ``points``
    [B, H, W, 3], ``normal`` [B, H, W, 3], ``mask`` [B, H, W] and ``metric_scale`` [B].

    The camera-space depth is Z = 1 + mean_c(image); ``points`` are those of a pinhole camera with
    focal ``MOGE_FOCAL`` (half diagonals, principal point at the centre), z lowered by
    ``MOGE_SHIFT``; ``mask`` is off where mean_c(image) > ``MOGE_SKY``; ``metric_scale`` is
    num_tokens / 1000, so the metric depth is Z num_tokens / 1000.
    """
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["grey"], axes=[1], keepdims=0),  # (B, H, W)
        helper.make_node("Add", ["grey", "one"], ["depth"]),
        helper.make_node("Shape", ["image"], ["shape"]),
        helper.make_node("Gather", ["shape", "axis_h"], ["height_i"]),
        helper.make_node("Gather", ["shape", "axis_w"], ["width_i"]),
        helper.make_node("Cast", ["height_i"], ["height"], to=TensorProto.FLOAT),
        helper.make_node("Cast", ["width_i"], ["width"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["height", "height"], ["h2"]),
        helper.make_node("Mul", ["width", "width"], ["w2"]),
        helper.make_node("Add", ["h2", "w2"], ["d2"]),
        helper.make_node("Sqrt", ["d2"], ["diagonal"]),
        helper.make_node("Mul", ["diagonal", "half"], ["half_diagonal"]),
        # pixel centres from the image centre, in half diagonals: (i + 0.5 - n / 2) / (d / 2)
        helper.make_node("Range", ["zero", "width", "one"], ["cols"]),
        helper.make_node("Range", ["zero", "height", "one"], ["rows"]),
        helper.make_node("Mul", ["width", "half"], ["cx"]),
        helper.make_node("Mul", ["height", "half"], ["cy"]),
        helper.make_node("Add", ["cols", "half"], ["cols_c"]),
        helper.make_node("Add", ["rows", "half"], ["rows_c"]),
        helper.make_node("Sub", ["cols_c", "cx"], ["du"]),
        helper.make_node("Sub", ["rows_c", "cy"], ["dv"]),
        helper.make_node("Div", ["du", "half_diagonal"], ["u"]),  # (W,)
        helper.make_node("Div", ["dv", "half_diagonal"], ["v_row"]),
        helper.make_node("Unsqueeze", ["v_row", "last_axis"], ["v"]),  # (H, 1)
        helper.make_node("Div", ["depth", "focal"], ["depth_over_f"]),
        helper.make_node("Mul", ["depth_over_f", "u"], ["x"]),
        helper.make_node("Mul", ["depth_over_f", "v"], ["y"]),
        helper.make_node("Sub", ["depth", "shift"], ["z"]),
        helper.make_node("Unsqueeze", ["x", "last_axis"], ["x1"]),
        helper.make_node("Unsqueeze", ["y", "last_axis"], ["y1"]),
        helper.make_node("Unsqueeze", ["z", "last_axis"], ["z1"]),
        helper.make_node("Concat", ["x1", "y1", "z1"], ["points"], axis=-1),
        helper.make_node("Div", ["points", "depth_norm"], ["normal"]),
        helper.make_node("Sub", ["sky", "grey"], ["below_sky"]),
        helper.make_node("Mul", ["below_sky", "steep"], ["logit"]),
        helper.make_node("Sigmoid", ["logit"], ["mask"]),
        helper.make_node("ReduceMean", ["grey"], ["per_image"], axes=[1, 2], keepdims=0),  # (B,)
        helper.make_node("Mul", ["per_image", "zero"], ["zeros"]),
        helper.make_node("Cast", ["num_tokens"], ["tokens"], to=TensorProto.FLOAT),
        helper.make_node("Div", ["tokens", "thousand"], ["tokens_scale"]),
        helper.make_node("Add", ["zeros", "tokens_scale"], ["metric_scale"]),
    ]
    constants = [
        _scalar("one", 1.0),
        _scalar("zero", 0.0),
        _scalar("half", 0.5),
        _scalar("focal", MOGE_FOCAL),
        _scalar("shift", MOGE_SHIFT),
        _scalar("sky", MOGE_SKY),
        _scalar("steep", 1000.0),
        _scalar("thousand", 1000.0),
        _scalar("depth_norm", 10.0),
        _scalar("axis_h", 2, np.int64),
        _scalar("axis_w", 3, np.int64),
        numpy_helper.from_array(np.array([-1], np.int64), "last_axis"),
    ]
    return _save(
        path,
        nodes,
        [
            _image("image", ["batch_size", 3, "height", "width"]),
            helper.make_tensor_value_info("num_tokens", TensorProto.INT64, []),
        ],
        [
            _image("points", ["batch_size", "height", "width", 3]),
            _image("normal", ["batch_size", "height", "width", 3]),
            _image("mask", ["batch_size", "height", "width"]),
            _image("metric_scale", ["batch_size"]),
        ],
        constants,
    )


# The specs that read models above as a manifest would (runner and depth-pass tests).
NAN_ON_BLACK_SPEC = {
    "input": "image",
    "output": "depth",
    "normalisation": "raw255",
    "output_kind": "inverse_depth",
    "size": {"policy": "multiple", "short_side": 140, "multiple": 14},
}
FOCAL_OUTPUT_SPEC = {
    "normalisation": "half",
    "output": "predicted_depth",
    "output_kind": "metric_depth",
    "focal_output": "focallength_px",
    "size": {"policy": "fixed", "size": [56, 56]},
}
# The Metric3D-like graph read as a metric model that gives no focal length (Depth Anything V2
# metric's case), at a small dynamic size.
METRIC_WITHOUT_FOCAL_SPEC = {
    "input": "pixel_values",
    "output": "predicted_depth",
    "normalisation": "raw255",
    "output_kind": "metric_depth",
    "size": {"policy": "multiple", "short_side": 100, "multiple": 2},
}


# --- inpainting graphs (synthesis.fill: inpaint_model) --------------------------------------------

# What the inpainting graphs below put into the holes: RGB in 0-1.
INPAINT_FILL = (0.25, 0.5, 0.75)


def _fill_colour(name: str, shape: tuple[int, ...], scale: float) -> onnx.TensorProto:
    return numpy_helper.from_array((np.array(INPAINT_FILL, np.float32) * scale).reshape(shape), name)


def make_lama_like(path: Path, batch: str | int = "batch") -> Path:
    """Carve/LaMa-ONNX ``lama_fp32.onnx``'s signature (its ExportLama wrapper): ``image``
    [B, 3, 512, 512] float 0-1 and ``mask`` [B, 1, 512, 512] float, 1 = hole, -> ``output``
    [B, 3, 512, 512] = clamp(255 (mask * FILL + (1 - mask) * image), 0, 255)."""
    nodes = [
        helper.make_node("Sub", ["one", "mask"], ["known"]),
        helper.make_node("Mul", ["image", "known"], ["kept"]),
        helper.make_node("Mul", ["mask", "fill"], ["invented"]),
        helper.make_node("Add", ["kept", "invented"], ["inpainted"]),
        helper.make_node("Mul", ["inpainted", "full_scale"], ["scaled"]),
        helper.make_node("Clip", ["scaled", "zero", "full_scale"], ["output"]),
    ]
    constants = [
        _scalar("one", 1.0),
        _scalar("zero", 0.0),
        _scalar("full_scale", 255.0),
        _fill_colour("fill", (1, 3, 1, 1), 1.0),
    ]
    return _save(
        path,
        nodes,
        [_image("image", [batch, 3, 512, 512]), _image("mask", [batch, 1, 512, 512])],
        [_image("output", [batch, 3, 512, 512])],
        constants,
    )


def make_migan_pipeline_like(path: Path) -> Path:
    """MI-GAN's ONNX pipeline (scripts/create_onnx_pipeline.py): uint8 ``image`` [batch_size, 3,
    height, width] and uint8 ``mask`` [batch_size, 1, height, width], 255 = known, -> uint8
    ``result`` (declared [1, 3, 256, 256], the export example's size), the image where the mask is
    255 and FILL (in 0-255) elsewhere, at the input's size."""
    nodes = [
        helper.make_node("Cast", ["image"], ["pixels"], to=TensorProto.FLOAT),
        helper.make_node("Cast", ["mask"], ["mask_f"], to=TensorProto.FLOAT),
        helper.make_node("Div", ["mask_f", "full_scale"], ["known"]),
        helper.make_node("Sub", ["one", "known"], ["hole"]),
        helper.make_node("Mul", ["pixels", "known"], ["kept"]),
        helper.make_node("Mul", ["hole", "fill"], ["invented"]),
        helper.make_node("Add", ["kept", "invented"], ["blended"]),
        helper.make_node("Round", ["blended"], ["rounded"]),
        helper.make_node("Cast", ["rounded"], ["result"], to=TensorProto.UINT8),
    ]
    constants = [_scalar("one", 1.0), _scalar("full_scale", 255.0), _fill_colour("fill", (1, 3, 1, 1), 255.0)]
    dims = ["batch_size", "height", "width"]
    return _save(
        path,
        nodes,
        [
            _image("image", [dims[0], 3, *dims[1:]], TensorProto.UINT8),
            _image("mask", [dims[0], 1, *dims[1:]], TensorProto.UINT8),
        ],
        # its dynamic axes name `output`, not `result`: torch's exporter writes the example's shape
        [_image("result", [1, 3, 256, 256], TensorProto.UINT8)],
        constants,
    )


def make_concatenated_inpaint_like(path: Path) -> Path:
    """MI-GAN's bare generator (scripts/export_inference_model.py): one ``input`` [1, 4, 512, 512]
    (mask - 0.5 and the masked image, concatenated) -> ``output`` [1, 3, 512, 512]."""
    nodes = [helper.make_node("Slice", ["input", "starts", "ends", "axes"], ["output"])]
    constants = [numpy_helper.from_array(np.array([v], np.int64), n) for n, v in (("starts", 1), ("ends", 4), ("axes", 1))]
    return _save(path, nodes, [_image("input", [1, 4, 512, 512])], [_image("output", [1, 3, 512, 512])], constants)


def make_inpaint_to_map_like(path: Path) -> Path:
    """Image + mask in, but one channel out (a map, not an image): ``image`` [B, 3, H, W],
    ``mask`` [B, 1, H, W] -> ``depth`` [B, 1, H, W]."""
    nodes = [
        helper.make_node("ReduceMean", ["image"], ["grey"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["grey", "mask"], ["depth"]),
    ]
    return _save(
        path,
        nodes,
        [_image("image", ["b", 3, "h", "w"]), _image("mask", ["b", 1, "h", "w"])],
        [_image("depth", ["b", 1, "h", "w"])],
        [],
    )


def make_conv_inpaint_like(path: Path, width: int = 32, seed: int = 0) -> Path:
    """A small random-weight convolutional inpainter with LaMa's signature but a free size:
    ``image`` [B, 3, H, W] 0-1 and ``mask`` [B, 1, H, W] 1 = hole -> ``output`` [B, 3, H, W] 0-1
    (concatenate, two 3x3 convolutions with ReLU, a 3x3 convolution to RGB, sigmoid). Its sums run
    over many channels, so it shows whether ONNX Runtime's result depends on the thread count."""
    rng = np.random.default_rng(seed)
    shapes = {"w1": (width, 4, 3, 3), "w2": (width, width, 3, 3), "w3": (3, width, 3, 3)}
    weights = [numpy_helper.from_array(rng.normal(0, 0.3, s).astype(np.float32), n) for n, s in shapes.items()]
    nodes = [
        helper.make_node("Concat", ["image", "mask"], ["x0"], axis=1),
        helper.make_node("Conv", ["x0", "w1"], ["c1"], pads=[1] * 4),
        helper.make_node("Relu", ["c1"], ["x1"]),
        helper.make_node("Conv", ["x1", "w2"], ["c2"], pads=[1] * 4),
        helper.make_node("Relu", ["c2"], ["x2"]),
        helper.make_node("Conv", ["x2", "w3"], ["c3"], pads=[1] * 4),
        helper.make_node("Sigmoid", ["c3"], ["output"]),
    ]
    dims = ["batch", "height", "width"]
    return _save(
        path,
        nodes,
        [_image("image", [dims[0], 3, *dims[1:]]), _image("mask", [dims[0], 1, *dims[1:]])],
        [_image("output", [dims[0], 3, *dims[1:]])],
        weights,
    )


def make_conv_depth_like(path: Path, width: int = 16, seed: int = 0) -> Path:
    """A small random-weight convolutional depth network ending as real ones do (Depth Anything's
    and MiDaS-style heads): ``image`` [B, 3, H, W] -> two 3x3 convolutions with ReLU, a 1x1
    convolution to one channel, Softplus -> ``depth`` [B, H, W]. ONNX Runtime's Softplus rounds
    the last elements of each thread's block differently, so its output shows whether a run's
    thread count changed the floats."""
    rng = np.random.default_rng(seed)
    shapes = {"w1": (width, 3, 3, 3), "w2": (width, width, 3, 3), "w3": (1, width, 1, 1)}
    weights = [numpy_helper.from_array(rng.normal(0, 0.3, s).astype(np.float32), n) for n, s in shapes.items()]
    nodes = [
        helper.make_node("Conv", ["image", "w1"], ["c1"], pads=[1] * 4),
        helper.make_node("Relu", ["c1"], ["x1"]),
        helper.make_node("Conv", ["x1", "w2"], ["c2"], pads=[1] * 4),
        helper.make_node("Relu", ["c2"], ["x2"]),
        helper.make_node("Conv", ["x2", "w3"], ["c3"]),
        helper.make_node("Softplus", ["c3"], ["positive"]),
        helper.make_node("Squeeze", ["positive", "channel_axis"], ["depth"]),
    ]
    dims = ["batch", "height", "width"]
    return _save(
        path,
        nodes,
        [_image("image", [dims[0], 3, *dims[1:]])],
        [_image("depth", dims)],
        [*weights, _CHANNEL_AXIS],
    )


# The spec `make_conv_depth_like` is run with: the MiDaS-style CNN size rule at a photo's scale.
CONV_DEPTH_SPEC = {
    "normalisation": "imagenet",
    "output_kind": "inverse_depth",
    "size": {"policy": "multiple", "short_side": 256, "multiple": 32},
}

SHIFT_WEIGHT = 0.5


def make_shifted_sum_like(path: Path) -> Path:
    """Dynamic ``image`` [B, 3, H, W] -> ``depth`` [B, H, W] that is not flip-equivariant: the
    weighted sum at x plus SHIFT_WEIGHT times the weighted sum at x + 1 (0 beyond the right edge)."""
    taps = np.stack([np.array(CHANNEL_WEIGHTS, np.float32), SHIFT_WEIGHT * np.array(CHANNEL_WEIGHTS, np.float32)], -1)
    nodes = [
        helper.make_node("Conv", ["image", "taps"], ["summed"], pads=[0, 0, 0, 1]),
        helper.make_node("Squeeze", ["summed", "channel_axis"], ["depth"]),
    ]
    return _save(
        path,
        nodes,
        [_image("image", ["b", 3, "h", "w"])],
        [_image("depth", ["b", "h", "w"])],
        [numpy_helper.from_array(taps.reshape(1, 3, 1, 2), "taps"), _CHANNEL_AXIS],
    )
