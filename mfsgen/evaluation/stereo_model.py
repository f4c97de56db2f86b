"""An ONNX stereo network as a predictor: two image inputs (left, right), or one of 6 channels
(left's 3, then right's: DispNet's), and one disparity output.

The spec says how to feed it, as for depth models (docs/depth.md): ``normalisation`` (``imagenet``
by default, the PSMNet convention the paper trains with; ``none`` = RGB/255, ``half``,
``raw255``), ``layout`` (read from the graph when it can be), ``left``/``right``/``output``
tensor names (default: the inputs whose names say left and right, else the graph's inputs in
order, and its only output: a graph with several, a coarse-to-fine list or a confidence beside
the disparity, needs ``output``), ``sign`` (``negative`` for a flow-style output, −disparity, as
RAFT-Stereo's ``flow_up``) and ``size``, the inference size (W, H). Without ``size`` a graph
with a fixed input size runs at that size, any other at the benchmark's size from the paper
(KITTI 1280×384, Middlebury 1280×768, ETH3D 768×448). Both images are resized (stretched) to
it; the output, in pixels of the network's output width, is resized back to the image with its
values scaled by the width ratio.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from mfsgen.common.settings import setting
from mfsgen.common.yamlio import YamlError, load_yaml, read_text
from mfsgen.depth.preprocess import split_maps
from mfsgen.evaluation.metrics import resize_disparity
from mfsgen.onnx import tensors
from mfsgen.onnx.download import model_digest
from mfsgen.onnx.network import OnnxNetwork, TensorRoles
from mfsgen.onnx.runtime import create_session, provider_order
from mfsgen.onnx.sizes import MAX_INFERENCE_SIDE
from mfsgen.onnx.tensors import (
    FLOAT_IMAGE_TYPES,
    Layout,
    ModelSpecError,
    NamedNormalisation,
    TensorSignature,
    channels,
    dtype_of,
    image_batch,
    image_layout,
    signature,
    spatial,
)


@dataclass(frozen=True)
class StereoSpec:
    """How to feed a stereo network; None fields are read from the graph (see the module doc)."""

    normalisation: NamedNormalisation = setting(
        "imagenet", help="how RGB becomes the inputs: imagenet (PSMNet's), none (RGB/255), half ([-1, 1]), raw255"
    )
    layout: Layout | None = setting(None, help="nchw or nhwc (none: read from the graph)")
    left: str | None = setting(None, help="the left image input's name (none: the first input)")
    right: str | None = setting(None, help="the right image input's name (none: the other input)")
    output: str | None = setting(None, help="the disparity output's name (none: the only output)")
    sign: Literal["positive", "negative"] = setting(
        "positive", help="positive (disparity) or negative (the left view's horizontal flow, -disparity: RAFT-Stereo's flow_up)"
    )
    size: tuple[int, int] | None = setting(
        None, minimum=1, maximum=MAX_INFERENCE_SIDE, help="the inference size [width, height] (none: see the module doc)"
    )

    @classmethod
    def from_dict(cls, data: Any, where: str = "spec") -> StereoSpec:
        """The spec of a mapping (``mfsgen eval --spec`` file, ``mfsgen curate --spec``); see `tensors.build_spec`."""
        return tensors.build_spec(cls, data, where)

    @classmethod
    def read(cls, path: Path | None) -> dict[str, Any]:
        """A ``--spec`` file (YAML or JSON) as written, checked to be a spec; {} for no file.
        Raises ModelSpecError naming the file."""
        if path is None:
            return {}
        try:  # a manifest's checks: its size, duplicate keys, alias bombs, nesting, bytes that are not UTF-8
            with open(path, "rb") as handle:
                loaded = load_yaml(read_text(handle, str(path)), str(path)) or {}
        except YamlError as error:
            raise ModelSpecError(str(error)) from error
        except OSError as error:
            raise ModelSpecError(f"cannot read spec {path}: {error.strerror or error}") from error
        try:
            cls.from_dict(loaded)
        except ModelSpecError as error:
            raise ModelSpecError(f"{path}: {error}") from error
        return loaded


@dataclass(frozen=True)
class BoundStereoSpec:
    """A stereo spec resolved against a graph: every name and the layout known, the inputs'
    dtype, and the graph's fixed input size (W, H; None when it is free)."""

    spec: StereoSpec
    dtype: type
    fixed_size: tuple[int, int] | None
    stacked: bool = False  # one input holds both images (`STACKED_CHANNELS`): spec.left and spec.right name it

    @property
    def roles(self) -> TensorRoles:
        """``left`` and ``right`` in (``pair`` for a stacked input), ``disparity`` out."""
        spec = self.spec
        assert spec.left is not None and spec.right is not None and spec.output is not None, "bind_stereo_spec names them"
        inputs = {"pair": spec.left} if self.stacked else {"left": spec.left, "right": spec.right}
        return TensorRoles(inputs, {"disparity": spec.output})


# One input of 6 channels: the left image's 3, then the right's, as DispNet and its exports take them.
STACKED_CHANNELS = 6


def _stacked_layout(spec: StereoSpec, inputs: Sequence[TensorSignature]) -> Layout | None:
    """The layout of a graph's one image input of `STACKED_CHANNELS` channels (spec.layout, else
    the axis that has them), or None when the graph has not one such input."""
    if len(inputs) != 1 or len(inputs[0].shape) != 4:
        return None
    layouts: tuple[Layout, ...] = (spec.layout,) if spec.layout else ("nchw", "nhwc")
    return next((layout for layout in layouts if channels(inputs[0], layout) == STACKED_CHANNELS), None)


def _by_side(inputs: Sequence[TensorSignature]) -> dict[str, str] | None:
    """{"left": name, "right": name} when one input's name says left and the other's right
    (``left``, ``left_image``, ``img_right``), else None."""
    sides = {}
    for side, other in (("left", "right"), ("right", "left")):
        named = [t.name for t in inputs if side in t.name.lower() and other not in t.name.lower()]
        if len(named) != 1:
            return None
        sides[side] = named[0]
    return sides


def _pair(spec: StereoSpec, inputs: Sequence[TensorSignature]) -> tuple[TensorSignature, TensorSignature]:
    """The left and right inputs: by the spec's names, else by inputs named left and right (in
    either order), else the graph's first input is the left image (unless spec.right names it)."""
    if len(inputs) != 2:
        listed = ", ".join(tensors.describe(t) for t in inputs) or "none"
        raise ModelSpecError(
            f"a stereo model takes two image inputs (left, right), or one of {STACKED_CHANNELS} channels (left's "
            f"3, then right's); it has {listed}"
        )
    by_name = {t.name: t for t in inputs}
    for key in ("left", "right"):
        name = getattr(spec, key)
        if name is not None and name not in by_name:
            raise ModelSpecError(f"spec.{key} {name!r} is not an input; inputs: {list(by_name)}")
    sides = _by_side(inputs) if spec.left is None and spec.right is None else None
    if sides is not None:  # an export may list "right" first: the names are what the network was trained with
        return by_name[sides["left"]], by_name[sides["right"]]
    left_name = spec.left or next(t.name for t in inputs if t.name != spec.right)
    right_name = spec.right or next(t.name for t in inputs if t.name != left_name)
    if left_name == right_name:
        raise ModelSpecError(f"spec.left and spec.right both name {left_name!r}")
    return by_name[left_name], by_name[right_name]


def bind_stereo_spec(spec: StereoSpec, inputs: Sequence[TensorSignature], outputs: Sequence[TensorSignature]) -> BoundStereoSpec:
    """Check ``spec`` against a graph's signature (two 4-D float image inputs of one layout and
    type, the output) and fill what the graph determines; ModelSpecError naming the mismatch."""
    left, right, layout = _image_inputs(spec, inputs)
    dtype = dtype_of(left, FLOAT_IMAGE_TYPES, "left input")
    if right.type != left.type:
        raise ModelSpecError(f"the inputs must have one type, got {left.type} and {right.type}")
    names = [t.name for t in outputs]
    if spec.output is not None and spec.output not in names:
        raise ModelSpecError(f"spec.output {spec.output!r} is not an output; outputs: {names}")
    if spec.output is None and len(names) > 1:
        # the first is no safe default: coarse-to-fine lists (PSMNet, RAFT-Stereo) end with the finest map
        raise ModelSpecError(f"the graph has several outputs, {names}; set spec.output to the disparity (the finest map)")
    _check_output(outputs[names.index(spec.output or names[0])], names)
    width, height = spatial(left, layout)
    if spec.size is not None:
        tensors.check_fixed_size((width, height), spec.size, "x".join(map(str, spec.size)), "the graph's input")
    fixed = None if width is None or height is None else (width, height)
    if fixed and max(fixed) > MAX_INFERENCE_SIDE:
        raise ModelSpecError(f"the graph's input is fixed at {width}x{height}, above {MAX_INFERENCE_SIDE} px a side")
    bound = replace(spec, layout=layout, left=left.name, right=right.name, output=spec.output or names[0])
    return BoundStereoSpec(bound, dtype, fixed, stacked=left is right)


def _image_inputs(spec: StereoSpec, inputs: Sequence[TensorSignature]) -> tuple[TensorSignature, TensorSignature, Layout]:
    """(the left input, the right input, their layout): one stacked input is both."""
    stacked = _stacked_layout(spec, inputs)
    if stacked is not None:
        named = {spec.left, spec.right} - {None, inputs[0].name}
        if named:
            raise ModelSpecError(f"spec names {sorted(map(str, named))}, but the graph's one input is {inputs[0].name!r}")
        return inputs[0], inputs[0], stacked
    left, right = _pair(spec, inputs)
    for tensor in (left, right):
        if len(tensor.shape) != 4:
            raise ModelSpecError(f"input {tensors.describe(tensor)} is not a 4-D image batch")
    layouts = {image_layout(spec.layout, t) for t in (left, right)}
    if len(layouts) != 1:
        raise ModelSpecError("the two inputs have different layouts")
    return left, right, layouts.pop()


def _check_output(output: TensorSignature, names: list[str]) -> None:
    """Refuse, before any image is run, an output that is not one floating-point disparity map
    per image (a 2-channel flow, as some RAFT-Stereo and CREStereo exports give, or an integer map)."""
    if output.type not in tensors.FLOAT_TYPES or len(output.shape) not in (2, 3, 4) or tensors.several_channels(output):
        raise ModelSpecError(
            f"output {tensors.describe(output)} ({output.type}) is not one floating-point disparity map per image; "
            f"set spec.output to the disparity output of {names} (a flow output needs exporting its horizontal "
            "channel alone, read with spec.sign negative)"
        )


class StereoModel(OnnxNetwork[BoundStereoSpec]):
    """A stereo ONNX network bound to its spec; call :meth:`predict` with an RGB pair."""

    def __init__(
        self,
        path: str | Path,
        spec: StereoSpec | None = None,
        *,
        providers: str | list[str] | None = "auto",
        threads: int | None = None,
    ) -> None:
        path = Path(path)
        if not path.is_file():
            raise ModelSpecError(f"file not found: {path}")
        # Bound on a CPU session first, so a wrong signature fails fast; the run's session opens on first use.
        probe = create_session(path, ["CPUExecutionProvider"], 1)
        try:
            bound = bind_stereo_spec(spec or StereoSpec(), signature(probe.get_inputs()), signature(probe.get_outputs()))
        except ModelSpecError as error:
            raise ModelSpecError(f"{path}: {error}") from error
        order = provider_order(providers, bound.fixed_size is not None)
        super().__init__(name=str(path), path=path, sha256=model_digest(path), bound=bound, provider_order=order, threads=threads)

    @property
    def spec(self) -> StereoSpec:
        return self.bound.spec

    def inference_size(self, default: tuple[int, int]) -> tuple[int, int]:
        """(W, H) the network runs at: the graph's fixed size, else spec.size, else ``default``."""
        return self.bound.fixed_size or self.spec.size or default

    def _tensor(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        resized = cv2.resize(image, size, interpolation=cv2.INTER_AREA if size[0] < image.shape[1] else cv2.INTER_LINEAR)
        return image_batch(resized[None], self.spec.normalisation, self.spec.layout, self.bound.dtype)

    def predict(self, left: np.ndarray, right: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """Disparity of the left view, (H, W) float32 pixels at the images' resolution.

        left, right: (H, W, 3) uint8 RGB of one size. size: the inference size (W, H) to use when
        neither the graph nor the spec fixes one (see :meth:`inference_size`).
        """
        if left.shape != right.shape or left.ndim != 3 or left.shape[2] != 3 or left.dtype != np.uint8:
            raise ValueError(f"left and right must be (H, W, 3) uint8 of one size, got {left.shape} and {right.shape}")
        canvas = self.inference_size(size)
        feeds = {"left": self._tensor(left, canvas), "right": self._tensor(right, canvas)}
        if self.bound.stacked:
            feeds = {"pair": np.concatenate([feeds["left"], feeds["right"]], axis=1 if self.spec.layout == "nchw" else 3)}
        try:
            output = self.run(feeds, ["disparity"])[0]
        except Exception as error:  # onnxruntime raises its own Fail/InvalidArgument types
            raise ValueError(f"{self.path} failed on a {canvas[0]}x{canvas[1]} input: {error}{_stride_hint(canvas)}") from error
        disparity = split_maps(output, 1)[0].astype(np.float32)
        if self.spec.sign == "negative":
            disparity = -disparity
        return resize_disparity(disparity, (left.shape[1], left.shape[0]))


# What the sides of most stereo networks' inputs must be multiples of: their features are at 1/4
# to 1/32 of the image (PSMNet, RAFT-Stereo, IGEV-Stereo), and a side that does not divide fails
# inside the graph, in one of ONNX Runtime's shape errors.
FEATURE_STRIDE = 32


def _stride_hint(size: tuple[int, int]) -> str:
    """For an inference size (W, H) whose sides are not multiples of `FEATURE_STRIDE`: a hint to
    add to the network's error, naming the spec size to try; else ""."""
    if all(side % FEATURE_STRIDE == 0 for side in size):
        return ""
    up = [-(-side // FEATURE_STRIDE) * FEATURE_STRIDE for side in size]
    return (
        f"; {size[0]}x{size[1]} is not a multiple of {FEATURE_STRIDE} a side, which most stereo networks need "
        f"(their features are strided): try the spec's size: [{up[0]}, {up[1]}]"
    )


def check_sign(disparity: np.ndarray, sign: str, where: str) -> None:
    """ValueError for a disparity map (px) whose finite values are mostly negative: a flow-style
    output read with the wrong ``spec.sign``, which the devkits would clip to 0 or call holes.
    (`mfsgen eval`'s check on real pairs; curation's stand-in networks may give either sign.)"""
    finite = disparity[np.isfinite(disparity)]
    if finite.size and float(np.median(finite)) < 0:
        other = "positive" if sign == "negative" else "negative"
        raise ValueError(
            f"{where}: the disparity read from the network (spec.sign {sign!r}) is mostly negative (median "
            f"{float(np.median(finite)):.3g} px), but a left view's disparity is positive: set spec.sign {other!r} "
            "(negative: the output is -disparity, a horizontal flow as RAFT-Stereo's flow_up)"
        )
