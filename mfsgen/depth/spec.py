"""Depth model specs: how to feed a network and read its output, checked against the graph."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np

from mfsgen.common.settings import setting, to_dict
from mfsgen.depth.kinds import DepthKind
from mfsgen.onnx.network import TensorRoles
from mfsgen.onnx.sizes import SizeRule, check_side_limit
from mfsgen.onnx.tensors import (
    DTYPES,
    FLOAT_TYPES,
    NUMBER_TYPES,
    ChannelOrder,
    Layout,
    ModelSpecError,
    Normalisation,
    TensorSignature,
    build_spec,
    check_fixed_size,
    describe,
    image_dtype,
    image_layout,
    several_channels,
    spatial,
    static,
    static_dims,
)

_Choice = TypeVar("_Choice", bound=str)


def _choice(value: Any, choices: tuple[_Choice, ...], what: str) -> _Choice:
    """``value`` as the choice it equals (typed as the choices' Literal); ModelSpecError otherwise."""
    if value not in choices:
        raise ModelSpecError(f"{what} must be one of {', '.join(choices)}; got {value!r}")
    return choices[choices.index(value)]


@dataclass(frozen=True)
class PointMap:
    """An output that is an affine point map (N, H, W, 3), not a depth map (MoGe-2).

    Depth is its z after the shift that makes the points project onto their pixels, which also
    gives the focal length (``mfsgen.depth.points``). mask: the output with each pixel's validity
    (N, H, W) in [0, 1] (None: every pixel). scale: the output with one metric scale per image
    (None: relative depth).
    """

    mask: str | None = setting(None, help="the output with each pixel's validity in [0, 1] (none: every pixel is valid)")
    scale: str | None = setting(None, help="the output with one metric scale per image (none: relative depth)")

    def to_dict(self) -> dict[str, str]:
        return {key: value for key, value in to_dict(self).items() if value is not None}


@dataclass(frozen=True)
class ModelSpec:
    """How to feed a depth network and read its output.

    ``input``/``output`` None: the graph's only input / first output. ``layout``/``size`` None:
    taken from the graph when it has a fixed-size input (see :func:`bind_spec`). For
    ``output_kind`` ``metric_depth`` only, the camera the depth is metric for: ``focal_output``
    names an output giving the focal length (pixels at the network input's scale, one value per
    image: Depth Pro's ``focallength_px``); ``focal_px`` is a fixed one (Metric3D's canonical
    1000 px). Without either, synthesis takes the image's EXIF focal length or its ``fov`` setting.
    ``extra_inputs``: graph inputs other than the image, each fed a constant (MoGe-2's
    ``num_tokens``). ``points``: the output is an affine point map (:class:`PointMap`); then
    ``output_kind`` is ``metric_depth`` with a scale output, ``depth`` without, and the focal
    length comes from the point map.
    """

    normalisation: Normalisation = setting(
        help="how RGB becomes the input: none (RGB/255), imagenet, half ([-1, 1]), raw255, mean_std (the spec's mean and std)"
    )
    output_kind: DepthKind = setting(help="the output: inverse_depth, depth, metric_depth (metres) or disparity (pixels)")
    channels: ChannelOrder = setting("rgb", help="the input's channel order: rgb, or bgr (Caffe- and OpenCV-made networks)")
    mean: tuple[float, float, float] | None = setting(
        None, help="normalisation mean_std: the mean of value / 255, per input channel"
    )
    std: tuple[float, float, float] | None = setting(
        None, exclusiveMinimum=0, help="normalisation mean_std: the standard deviation of value / 255, per input channel"
    )
    size: SizeRule | None = setting(None, help="how an image becomes the input size (none: the graph's fixed size)")
    layout: Layout | None = setting(None, help="nchw or nhwc (none: read from the graph)")
    input: str | None = setting(None, help="the image input's name (none: the graph's only image input)")
    output: str | None = setting(None, help="the depth output's name (none: the first output)")
    focal_output: str | None = setting(None, help="metric_depth: the output giving the focal length (px), one per image")
    focal_px: float | None = setting(None, exclusiveMinimum=0, help="metric_depth: the fixed focal length (px) the depth is for")
    extra_inputs: Mapping[str, int | float] = setting({}, hash=False, help="other graph inputs, each fed a constant number")
    points: PointMap | None = setting(None, help="the output is an affine point map (MoGe-2): its mask and scale outputs")

    def __post_init__(self) -> None:
        given = (self.mean is not None) + (self.std is not None)
        if (self.normalisation == "mean_std") != (given == 2) or given == 1:
            raise ModelSpecError(
                "normalisation: mean_std takes the spec's mean and std (both, 3 values each, of RGB / 255), "
                f"and only it does; got normalisation {self.normalisation!r} with{'out' if not given else ''} "
                f"{' and '.join(k for k in ('mean', 'std') if getattr(self, k) is not None) or 'them'}"
            )
        if self.focal_px is not None or self.focal_output is not None:
            key = "focal_px" if self.focal_px is not None else "focal_output"
            if self.output_kind != "metric_depth":
                raise ModelSpecError(f"{key}: focal_output / focal_px describe metric depth; output_kind is {self.output_kind!r}")
            if self.focal_px is not None and self.focal_output is not None:
                raise ModelSpecError("focal_px: the spec has both focal_output and focal_px; give one")
            if self.points is not None:
                raise ModelSpecError(f"{key}: points gives the focal length itself: drop focal_output / focal_px")
        if self.points is not None:
            wanted = "metric_depth" if self.points.scale is not None else "depth"
            if self.output_kind != wanted:
                raise ModelSpecError(
                    f"points: {'with' if self.points.scale else 'without'} a scale output is {wanted}; "
                    f"output_kind is {self.output_kind!r}"
                )
            if self.size is not None and self.size.policy == "pad":
                raise ModelSpecError(
                    "points: a point map's camera is centred on the whole input, so padding would move it; "
                    "use size policy fixed or multiple"
                )

    @classmethod
    def from_dict(cls, data: Any, where: str = "spec") -> ModelSpec:
        """A full spec (a zoo entry's with the manifest's overrides merged on); see :func:`build_spec`."""
        return build_spec(cls, data, where)

    def to_dict(self) -> dict[str, Any]:
        """The fields that are set (the depth cache key and the provenance record this)."""
        out: dict[str, Any] = {"normalisation": self.normalisation, "output_kind": self.output_kind}
        if self.size is not None:
            out["size"] = self.size.to_dict()
        for key in ("layout", "input", "output", "focal_output", "focal_px"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        if self.channels != "rgb":  # a default left out: the cache keys of earlier specs stay
            out["channels"] = self.channels
        if self.mean is not None and self.std is not None:
            out["mean"], out["std"] = list(self.mean), list(self.std)
        if self.extra_inputs:
            out["extra_inputs"] = dict(self.extra_inputs)
        if self.points is not None:
            out["points"] = self.points.to_dict()
        return out


@dataclass(frozen=True)
class BoundSpec:
    """A spec resolved against a graph: every field known, plus what the graph allows."""

    spec: ModelSpec
    input_dtype: type
    max_batch: int | None  # 1 for a graph with a fixed batch of 1, None when batches are free
    extra_feeds: Mapping[str, np.ndarray] = field(default_factory=dict, compare=False)  # spec.extra_inputs, typed

    @property
    def size(self) -> SizeRule:
        assert self.spec.size is not None
        return self.spec.size

    @property
    def roles(self) -> TensorRoles:
        """``image`` in; ``depth`` out, with ``focal`` (focal_output) or a point map's ``mask`` and ``scale``."""
        spec, points = self.spec, self.spec.points
        assert spec.input is not None and spec.output is not None, "bind_spec names the image input and the output"
        extras = {"mask": points.mask, "scale": points.scale} if points is not None else {"focal": spec.focal_output}
        outputs = {"depth": spec.output, **{role: name for role, name in extras.items() if name is not None}}
        return TensorRoles({"image": spec.input}, outputs, self.extra_feeds)


def image_like(tensor: TensorSignature) -> bool:
    """A 4-D input with 3 (or a free number of) channels first or last: an image batch. One
    channel first ([B, 1, H, W], an inpainting network's mask) is not, even with a free width."""
    if len(tensor.shape) != 4 or static(tensor.shape[1]) == 1:
        return False
    return any(static(tensor.shape[axis]) in (None, 3) for axis in (1, 3))


def stereo_message(inputs: Sequence[TensorSignature]) -> str | None:
    """Why a graph with two or more image inputs is not a depth model, or None."""
    images = [t for t in inputs if image_like(t)]
    if len(images) < 2:
        return None
    names = ", ".join(describe(t) for t in images)
    return (
        f"the graph takes {len(images)} image inputs ({names}): it looks like a stereo matching model "
        "(left and right views), not a monocular depth model; mfsgen's depth stage needs a network "
        "that predicts depth from one image"
    )


def bind_spec(spec: ModelSpec, inputs: Sequence[TensorSignature], outputs: Sequence[TensorSignature]) -> BoundSpec:
    """Check ``spec`` against a graph's signature and fill what the graph determines.

    Raises ModelSpecError naming the mismatch: not exactly one input besides ``extra_inputs``, an
    input that is not a 4-D image batch, a layout or fixed size that contradicts the graph, an
    unknown output, an output that is not one map (or, with ``points``, one point map) per image.
    """
    stereo = stereo_message(inputs)
    if stereo is not None:
        raise ModelSpecError(stereo)
    extra_feeds = _bind_extra_inputs(spec, inputs)
    tensor = _image_input(spec, [t for t in inputs if t.name not in extra_feeds])
    layout = image_layout(spec.layout, tensor)
    size = _bind_size(spec.size, tensor, layout)
    batch = static(tensor.shape[0])
    if batch not in (None, 1):
        raise ModelSpecError(f"input {describe(tensor)} has a fixed batch of {batch}; only 1 or a free batch is supported")
    out = _bind_output(spec, outputs, batch)
    bound = replace(spec, size=size, layout=layout, input=tensor.name, output=out.name)
    return BoundSpec(bound, DTYPES[tensor.type], 1 if batch == 1 else None, extra_feeds)


def _image_input(spec: ModelSpec, images: Sequence[TensorSignature]) -> TensorSignature:
    """The one image input among ``images`` (the graph's inputs but the extra ones), checked to
    be a 4-D batch of a type the spec's normalisation can feed."""
    if len(images) != 1:
        names = ", ".join(describe(t) for t in images) or "none"
        raise ModelSpecError(
            f"a depth model must take exactly one image input; this graph has {len(images)}: {names} "
            "(feed other inputs a constant with spec.extra_inputs)"
        )
    tensor = images[0]
    if spec.input is not None and spec.input != tensor.name:
        raise ModelSpecError(f"spec.input is {spec.input!r} but the graph's input is {describe(tensor)}")
    if len(tensor.shape) != 4:
        raise ModelSpecError(
            f"input {describe(tensor)} has rank {len(tensor.shape)}; a depth model takes a 4-D image batch "
            "(N, 3, H, W) or (N, H, W, 3)"
        )
    image_dtype(tensor, spec.normalisation)
    return tensor


def _bind_size(size: SizeRule | None, tensor: TensorSignature, layout: Layout) -> SizeRule:
    """The spec's size rule, or ``fixed`` at the input's fixed size; checked against that size."""
    width, height = spatial(tensor, layout)
    if size is None:
        if width is None or height is None:
            raise ModelSpecError(f"input {describe(tensor)} has a free height/width; spec.size must say how to resize")
        check_side_limit((width, height), f"input {describe(tensor)}")
        return SizeRule("fixed", (width, height))
    canvas = size.size if size.policy in ("fixed", "pad") else None
    check_fixed_size((width, height), canvas, size.to_dict(), f"input {describe(tensor)}")
    return size


def _bind_output(spec: ModelSpec, outputs: Sequence[TensorSignature], batch: int | None) -> TensorSignature:
    """The depth output (``spec.output`` or the first), checked to be one map (or point map) per
    image; the focal output checked too. batch: the input's fixed batch (None: free)."""
    names = [t.name for t in outputs]
    if spec.output is not None and spec.output not in names:
        raise ModelSpecError(f"spec.output {spec.output!r} is not an output of the graph; outputs: {names}")
    if not outputs:
        raise ModelSpecError("the graph has no outputs")
    out = outputs[names.index(spec.output)] if spec.output is not None else outputs[0]
    if out.type not in FLOAT_TYPES:
        raise ModelSpecError(f"output {describe(out)} has type {out.type}; a depth map must be floating point")
    out_dims = static_dims(out)
    rank = len(out_dims)
    if rank not in (2, 3, 4):
        raise ModelSpecError(f"output {describe(out)} has rank {rank}; expected (N, H, W), (N, 1, H, W) or (H, W)")
    if rank == 2 and batch != 1:
        raise ModelSpecError(f"output {describe(out)} has no batch axis, which needs an input with a fixed batch of 1")
    if spec.points is not None:
        _bind_points(spec.points, out, outputs)
    elif several_channels(out):
        raise ModelSpecError(
            f"output {describe(out)} has several channels; a depth model outputs one map per image "
            f"(set spec.output to the depth output of {names}; an (N, H, W, 3) point map needs spec.points)"
        )
    if spec.focal_output is not None:
        _per_image_value(spec.focal_output, outputs, "spec.focal_output", "focal output")
    return out


def _output(name: str, outputs: Sequence[TensorSignature], key: str) -> TensorSignature:
    names = [t.name for t in outputs]
    if name not in names:
        raise ModelSpecError(f"{key} {name!r} is not an output of the graph; outputs: {names}")
    return outputs[names.index(name)]


def _per_image_value(name: str, outputs: Sequence[TensorSignature], key: str, what: str) -> None:
    tensor = _output(name, outputs, key)
    dims = static_dims(tensor)
    if tensor.type not in FLOAT_TYPES or len(dims) > 2 or any(d not in (None, 1) for d in dims[1:]):
        raise ModelSpecError(f"{what} {describe(tensor)} ({tensor.type}) is not one floating-point value per image")


def _bind_points(points: PointMap, out: TensorSignature, outputs: Sequence[TensorSignature]) -> None:
    """Check that ``out`` is an (N, H, W, 3) point map and the mask and scale outputs fit it."""
    dims = static_dims(out)
    if len(dims) != 4 or dims[3] not in (None, 3):
        raise ModelSpecError(f"output {describe(out)} is not a point map (N, H, W, 3), as spec.points says")
    if points.mask is not None:
        mask = _output(points.mask, outputs, "spec.points.mask")
        if mask.type not in FLOAT_TYPES or len(mask.shape) != 3:
            raise ModelSpecError(f"mask output {describe(mask)} ({mask.type}) is not one floating-point map per image")
    if points.scale is not None:
        _per_image_value(points.scale, outputs, "spec.points.scale", "scale output")


def _bind_extra_inputs(spec: ModelSpec, inputs: Sequence[TensorSignature]) -> dict[str, np.ndarray]:
    """spec.extra_inputs as arrays of each input's type and (all-ones) shape."""
    by_name = {t.name: t for t in inputs}
    feeds: dict[str, np.ndarray] = {}
    for name, value in spec.extra_inputs.items():
        if name not in by_name:
            raise ModelSpecError(f"spec.extra_inputs names {name!r}, which is not an input of the graph; inputs: {list(by_name)}")
        tensor = by_name[name]
        dims = static_dims(tensor)
        if tensor.type not in NUMBER_TYPES or any(d not in (None, 1) for d in dims):
            raise ModelSpecError(
                f"input {describe(tensor)} ({tensor.type}) is not a single number that spec.extra_inputs can feed"
            )
        dtype = DTYPES[tensor.type]
        if np.issubdtype(dtype, np.integer) and value != int(value):
            raise ModelSpecError(f"spec.extra_inputs.{name} is {value!r}, but input {describe(tensor)} takes an integer")
        feeds[name] = np.full([1] * len(dims), value, dtype)
    return feeds
