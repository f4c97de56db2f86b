"""Inpainting model specs: how to feed an image + hole mask network and read its image, checked
against the graph (docs/inpaint.md, "Model specs").

A spec names the image and mask inputs and the output, the image normalisation (the depth specs'
names: ``none`` = RGB/255, ``imagenet``, ``half`` = [-1, 1], ``raw255``), what the mask's ones mark
(``hole``: LaMa; ``known``: MI-GAN), the output's range and the size policy. Anything the graph
determines (layout, a fixed size, a fixed batch, the dtypes) is read from it by
:func:`bind_inpaint_spec`, which refuses a graph that is not image + mask -> image, naming the
mismatch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from mfsgen.common.settings import setting
from mfsgen.depth.spec import (
    MAX_INFERENCE_SIDE,
    Layout,
    ModelSpecError,
    Normalisation,
    TensorSignature,
    _describe,
    _static,
    build_spec,
    check_fixed_size,
    layout_of,
)

MaskMarks = Literal["hole", "known"]
OutputRange = Literal["0-1", "0-255", "-1-1"]
InpaintPolicy = Literal["fixed", "multiple"]

_FLOATS = {"tensor(float)": np.float32, "tensor(float16)": np.float16}
_TENSOR_DTYPES = {**_FLOATS, "tensor(uint8)": np.uint8}


@dataclass(frozen=True)
class InpaintSize:
    """How an image becomes the network's input.

    * ``fixed``: resized to ``size`` (W, H), aspect ignored (LaMa's 512x512 export); the output is
      resized back.
    * ``multiple``: kept at its resolution, padded (reflected) on the right and bottom to a
      ``multiple`` of pixels (1: any size, MI-GAN's pipeline); the padding is cropped away.
    """

    policy: InpaintPolicy = setting(help="fixed (resize to size) or multiple (keep the size, pad to a multiple)")
    size: tuple[int, int] | None = setting(
        None, minimum=1, maximum=MAX_INFERENCE_SIDE, help="policy fixed: the network input [width, height]"
    )
    multiple: int = setting(
        1, minimum=1, maximum=MAX_INFERENCE_SIDE, help="policy multiple: the image padded to a multiple of this (px)"
    )

    def __post_init__(self) -> None:
        if self.policy == "fixed" and self.size is None:
            raise ModelSpecError("policy: 'fixed' needs size: [width, height]")
        if self.policy != "fixed" and self.size is not None:
            raise ModelSpecError(f"size: only for policy 'fixed'; {self.policy!r} keeps the image's size")

    @property
    def canvas(self) -> tuple[int, int]:
        """The network input (W, H) of policy ``fixed``."""
        if self.size is None:
            raise ModelSpecError(f"spec.size.policy {self.policy!r} has no size")
        return self.size

    def to_dict(self) -> dict[str, Any]:
        if self.policy == "fixed":
            return {"policy": "fixed", "size": list(self.canvas)}
        return {"policy": "multiple", "multiple": self.multiple}


@dataclass(frozen=True)
class InpaintSpec:
    """How to feed an inpainting network. Names None: found in the graph by their channels (3 for
    the image, 1 for the mask; the output is the first). ``layout``/``size`` None: read from the
    graph when its input has a fixed size. ``output_range`` None: 0-255 for a uint8 output
    (a floating-point one must say). ``max_batch``: the most images one call may take (MI-GAN's
    pipeline crops around one image's holes: 1); None: as the graph allows."""

    normalisation: Normalisation = setting(help="how RGB becomes the input: none (RGB/255), imagenet, half ([-1, 1]), raw255")
    mask_marks: MaskMarks = setting("hole", help="what the mask's ones mark: hole (LaMa) or known (MI-GAN)")
    output_range: OutputRange | None = setting(None, help="the output's range: 0-1, 0-255 or -1-1 (none: 0-255 for uint8)")
    size: InpaintSize | None = setting(None, help="how an image becomes the input (none: the graph's fixed size)")
    layout: Layout | None = setting(None, help="nchw or nhwc (none: read from the graph)")
    image: str | None = setting(None, help="the image input's name (none: the input with 3 channels)")
    mask: str | None = setting(None, help="the mask input's name (none: the input with 1 channel)")
    output: str | None = setting(None, help="the output's name (none: the first output)")
    max_batch: int | None = setting(None, minimum=1, help="the most images one call may take (none: as the graph allows)")

    @classmethod
    def from_dict(cls, data: Any, where: str = "spec") -> InpaintSpec:
        """A full spec (a zoo entry's with the manifest's overrides merged on); see :func:`build_spec`."""
        return build_spec(cls, data, where)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"normalisation": self.normalisation, "mask_marks": self.mask_marks}
        if self.size is not None:
            out["size"] = self.size.to_dict()
        for key in ("output_range", "layout", "image", "mask", "output", "max_batch"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


@dataclass(frozen=True)
class BoundInpaintSpec:
    """A spec resolved against a graph: every field known, the tensors' dtypes, the batch limit."""

    spec: InpaintSpec
    image_dtype: type
    mask_dtype: type
    output_dtype: type
    max_batch: int | None  # None: as many images per call as batch_size says

    @property
    def size(self) -> InpaintSize:
        assert self.spec.size is not None
        return self.spec.size

    @property
    def names(self) -> tuple[str, str, str]:
        """The graph's image input, mask input and output (bind_inpaint_spec names all three)."""
        spec = self.spec
        assert spec.image is not None and spec.mask is not None and spec.output is not None
        return spec.image, spec.mask, spec.output

    @property
    def output_range(self) -> OutputRange:
        assert self.spec.output_range is not None  # bind_inpaint_spec resolves it
        return self.spec.output_range


def _channel_axis(layout: Layout) -> int:
    return 1 if layout == "nchw" else 3


def _spatial(tensor: TensorSignature, layout: Layout) -> tuple[int | None, int | None]:
    """(W, H) of a 4-D tensor, None where free."""
    dims = [_static(d) for d in tensor.shape]
    return (dims[3], dims[2]) if layout == "nchw" else (dims[2], dims[1])


def _channels(tensor: TensorSignature, layout: Layout) -> int | None:
    return _static(tensor.shape[_channel_axis(layout)])


def _layout(spec: InpaintSpec, image: TensorSignature) -> Layout:
    layout = spec.layout or layout_of([_static(d) for d in image.shape])
    if layout is not None:
        return layout
    raise ModelSpecError(f"cannot tell the layout of image input {_describe(image)}; set spec.layout to nchw or nhwc")


def _pick(name: str | None, tensors: Sequence[TensorSignature], key: str, what: str) -> TensorSignature | None:
    if name is None:
        return None
    for tensor in tensors:
        if tensor.name == name:
            return tensor
    raise ModelSpecError(f"spec.{key} {name!r} is not {what} of the graph; it has {[t.name for t in tensors]}")


def _by_channels(inputs: Sequence[TensorSignature], channels: int, axis_options: tuple[int, ...]) -> TensorSignature | None:
    found = [t for t in inputs if len(t.shape) == 4 and any(_static(t.shape[a]) == channels for a in axis_options)]
    return found[0] if len(found) == 1 else None


def _image_and_mask(spec: InpaintSpec, inputs: Sequence[TensorSignature]) -> tuple[TensorSignature, TensorSignature]:
    """The image and mask inputs, by the spec's names or else by their channel counts."""
    names = ", ".join(_describe(t) for t in inputs) or "none"
    if len(inputs) != 2:
        concatenated = len(inputs) == 1 and len(inputs[0].shape) == 4 and 4 in [_static(d) for d in inputs[0].shape[1::2]]
        detail = (
            "; one 4-channel input (image and mask concatenated) is not supported: use an export with separate inputs"
            if concatenated
            else ""
        )
        raise ModelSpecError(
            f"an inpainting model takes two inputs, an RGB image and its hole mask; this graph has {len(inputs)}: {names}{detail}"
        )
    image = _pick(spec.image, inputs, "image", "an input") or _by_channels(inputs, 3, (1, 3))
    mask = _pick(spec.mask, inputs, "mask", "an input") or _by_channels([t for t in inputs if t is not image], 1, (1, 3))
    if image is None or mask is None or image is mask:
        raise ModelSpecError(
            f"cannot tell the image (3 channels) from the mask (1 channel) among the inputs {names}; "
            "a graph with two images is a stereo model, not an inpainting one (else set spec.image and spec.mask)"
        )
    return image, mask


def _check_tensor(tensor: TensorSignature, role: str, layout: Layout, channels: int) -> None:
    if len(tensor.shape) != 4:
        raise ModelSpecError(f"{role} {_describe(tensor)} has rank {len(tensor.shape)}; an inpainting model takes 4-D batches")
    if tensor.type not in _TENSOR_DTYPES:
        raise ModelSpecError(f"{role} {_describe(tensor)} has type {tensor.type}; supported: {', '.join(_TENSOR_DTYPES)}")
    found = _channels(tensor, layout)
    if found not in (None, channels):
        what = "a one-channel map (depth, a mask), not an image" if found == 1 and channels == 3 else f"{found} channels"
        raise ModelSpecError(
            f"{role} {_describe(tensor)} is {what}; the layout {layout} needs {channels} channels on axis {_channel_axis(layout)}"
        )


def _bound_size(spec: InpaintSpec, tensors: Sequence[TensorSignature], layout: Layout) -> InpaintSize:
    """The size policy: the spec's, checked against every fixed width and height of the inputs.

    The output's declared size is not: torch's exporter writes the example's size for an output
    its dynamic axes do not name (MI-GAN's pipeline names ``output`` for its output ``result``),
    while the graph computes the input's; a policy ``multiple`` output is checked when it runs.
    """
    widths, heights = ({dims[axis] for dims in (_spatial(t, layout) for t in tensors)} - {None} for axis in (0, 1))
    if len(widths) > 1 or len(heights) > 1:
        names = ", ".join(_describe(t) for t in tensors)
        raise ModelSpecError(f"the image and mask inputs disagree on their size: {names}")
    width, height = next(iter(widths), None), next(iter(heights), None)
    size = spec.size
    if size is None:
        if width is None or height is None:
            raise ModelSpecError(f"the image input {_describe(tensors[0])} has a free size; spec.size must say how to fit images")
        check_fixed_size((width, height), f"the image input {_describe(tensors[0])}")
        return InpaintSize("fixed", (width, height))
    fixed = (width, height)
    canvas = size.size if size.policy == "fixed" else None
    if fixed != (None, None) and (canvas is None or any(f not in (None, c) for f, c in zip(fixed, canvas, strict=True))):
        wanted = "x".join("?" if f is None else str(f) for f in fixed)
        raise ModelSpecError(f"the graph is fixed at {wanted} (WxH) but spec.size is {size.to_dict()}")
    return size


def _output_range(spec: InpaintSpec, output: TensorSignature) -> OutputRange:
    if output.type == "tensor(uint8)":
        if spec.output_range not in (None, "0-255"):
            raise ModelSpecError(f"output {_describe(output)} is uint8, which is 0-255, not {spec.output_range}")
        return "0-255"
    if spec.output_range is None:
        raise ModelSpecError(f"output {_describe(output)} is floating point: spec.output_range must say 0-1, 0-255 or -1-1")
    return spec.output_range


def bind_inpaint_spec(
    spec: InpaintSpec, inputs: Sequence[TensorSignature], outputs: Sequence[TensorSignature]
) -> BoundInpaintSpec:
    """Check ``spec`` against a graph's signature and fill what the graph determines.

    Raises ModelSpecError naming the mismatch: not two inputs, no 3-channel image or 1-channel mask
    among them, a rank other than 4, an unsupported dtype (a uint8 image needs normalisation
    raw255), an output that is not a 3-channel image in the image's layout, input sizes that disagree
    with each other or the spec, a fixed batch above 1.
    """
    image, mask = _image_and_mask(spec, inputs)
    if len(image.shape) != 4:
        raise ModelSpecError(f"image input {_describe(image)} has rank {len(image.shape)}; an inpainting model takes 4-D batches")
    layout = _layout(spec, image)
    _check_tensor(image, "image input", layout, 3)
    _check_tensor(mask, "mask input", layout, 1)
    if image.type == "tensor(uint8)" and spec.normalisation != "raw255":
        raise ModelSpecError(f"image input {_describe(image)} is uint8, which only fits normalisation 'raw255'")
    if not outputs:
        raise ModelSpecError("the graph has no outputs")
    output = _pick(spec.output, outputs, "output", "an output") or outputs[0]
    _check_tensor(output, "output", layout, 3)
    size = _bound_size(spec, (image, mask), layout)
    batches = {batch for batch in (_static(t.shape[0]) for t in (image, mask)) if batch is not None}
    if batches - {1}:
        raise ModelSpecError(f"the inputs have a fixed batch of {sorted(batches)}; only 1 or a free batch is supported")
    limits = [b for b in (spec.max_batch, 1 if batches else None) if b is not None]
    bound = replace(
        spec,
        size=size,
        layout=layout,
        image=image.name,
        mask=mask.name,
        output=output.name,
        output_range=_output_range(spec, output),
    )
    return BoundInpaintSpec(
        bound, _TENSOR_DTYPES[image.type], _TENSOR_DTYPES[mask.type], _TENSOR_DTYPES[output.type], min(limits) if limits else None
    )
