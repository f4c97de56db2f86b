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

from mfsgen.common.settings import setting
from mfsgen.onnx.network import TensorRoles
from mfsgen.onnx.sizes import InpaintSize, check_side_limit
from mfsgen.onnx.tensors import (
    DTYPES,
    IMAGE_TYPES,
    Layout,
    ModelSpecError,
    NamedNormalisation,
    TensorSignature,
    axes,
    build_spec,
    channels,
    check_fixed_size,
    describe,
    dtype_of,
    image_dtype,
    layout_of,
    spatial,
    static,
    static_dims,
)

MaskMarks = Literal["hole", "known"]
OutputRange = Literal["0-1", "0-255", "-1-1"]


@dataclass(frozen=True)
class InpaintSpec:
    """How to feed an inpainting network. Names None: found in the graph by their channels (3 for
    the image, 1 for the mask; the output is the first). ``layout``/``size`` None: read from the
    graph when its input has a fixed size. ``output_range`` None: 0-255 for a uint8 output
    (a floating-point one must say). ``max_batch``: the most images one call may take (MI-GAN's
    pipeline crops around one image's holes: 1); None: as the graph allows."""

    normalisation: NamedNormalisation = setting(
        help="how RGB becomes the input: none (RGB/255), imagenet, half ([-1, 1]), raw255"
    )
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

    @property
    def roles(self) -> TensorRoles:
        """``image`` and ``mask`` in, ``fill`` out."""
        image, mask, output = self.names
        return TensorRoles({"image": image, "mask": mask}, {"fill": output})


def _layout(spec: InpaintSpec, image: TensorSignature) -> Layout:
    layout = spec.layout or layout_of(static_dims(image))
    if layout is not None:
        return layout
    dims = static_dims(image)
    if None not in (dims[1], dims[3]) and 3 not in (dims[1], dims[3]):  # no spec.layout helps: spec.image is wrong
        raise ModelSpecError(
            f"image input {describe(image)} has 3 channels on neither axis 1 nor 3: set spec.image to the graph's RGB input"
        )
    raise ModelSpecError(f"cannot tell the layout of image input {describe(image)}; set spec.layout to nchw or nhwc")


def _pick(name: str | None, tensors: Sequence[TensorSignature], key: str, what: str) -> TensorSignature | None:
    if name is None:
        return None
    for tensor in tensors:
        if tensor.name == name:
            return tensor
    raise ModelSpecError(f"spec.{key} {name!r} is not {what} of the graph; it has {[t.name for t in tensors]}")


def _by_channels(inputs: Sequence[TensorSignature], count: int, axis_options: tuple[int, ...]) -> TensorSignature | None:
    found = [t for t in inputs if len(t.shape) == 4 and any(static(t.shape[a]) == count for a in axis_options)]
    return found[0] if len(found) == 1 else None


def _image_and_mask(spec: InpaintSpec, inputs: Sequence[TensorSignature]) -> tuple[TensorSignature, TensorSignature]:
    """The image and mask inputs, by the spec's names or else by their channel counts."""
    names = ", ".join(describe(t) for t in inputs) or "none"
    if len(inputs) != 2:
        concatenated = len(inputs) == 1 and len(inputs[0].shape) == 4 and 4 in [static(d) for d in inputs[0].shape[1::2]]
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
    if (spec.image or spec.mask) and (image is None or mask is None or image is mask):  # not a stereo graph: the spec
        raise ModelSpecError(
            f"spec.image {spec.image!r} and spec.mask {spec.mask!r} leave no separate image and mask among {names}: "
            "name the RGB input spec.image and the 1-channel one spec.mask"
        )
    if image is None or mask is None or image is mask:
        raise ModelSpecError(
            f"cannot tell the image (3 channels) from the mask (1 channel) among the inputs {names}; "
            "a graph with two images is a stereo model, not an inpainting one (else set spec.image and spec.mask)"
        )
    return image, mask


def _check_tensor(tensor: TensorSignature, role: str, layout: Layout, count: int) -> None:
    if len(tensor.shape) != 4:
        raise ModelSpecError(f"{role} {describe(tensor)} has rank {len(tensor.shape)}; an inpainting model takes 4-D batches")
    dtype_of(tensor, IMAGE_TYPES, role)
    found = channels(tensor, layout)
    if found not in (None, count):
        what = "a one-channel map (depth, a mask), not an image" if found == 1 and count == 3 else f"{found} channels"
        raise ModelSpecError(
            f"{role} {describe(tensor)} is {what}; the layout {layout} needs {count} channels on axis {axes(layout)[0]}"
        )


def _bound_size(spec: InpaintSpec, tensors: Sequence[TensorSignature], layout: Layout) -> InpaintSize:
    """The size policy: the spec's, checked against every fixed width and height of the inputs.

    The output's declared size is not: torch's exporter writes the example's size for an output
    its dynamic axes do not name (MI-GAN's pipeline names ``output`` for its output ``result``),
    while the graph computes the input's; a policy ``multiple`` output is checked when it runs.
    """
    widths, heights = ({dims[axis] for dims in (spatial(t, layout) for t in tensors)} - {None} for axis in (0, 1))
    if len(widths) > 1 or len(heights) > 1:
        names = ", ".join(describe(t) for t in tensors)
        raise ModelSpecError(f"the image and mask inputs disagree on their size: {names}")
    width, height = next(iter(widths), None), next(iter(heights), None)
    size = spec.size
    if size is None:
        if width is None or height is None:
            raise ModelSpecError(f"the image input {describe(tensors[0])} has a free size; spec.size must say how to fit images")
        check_side_limit((width, height), f"the image input {describe(tensors[0])}")
        return InpaintSize("fixed", (width, height))
    check_fixed_size((width, height), size.size if size.policy == "fixed" else None, size.to_dict(), "the graph")
    return size


def _output_range(spec: InpaintSpec, output: TensorSignature) -> OutputRange:
    if output.type == "tensor(uint8)":
        if spec.output_range not in (None, "0-255"):
            raise ModelSpecError(f"output {describe(output)} is uint8, which is 0-255, not {spec.output_range}")
        return "0-255"
    if spec.output_range is None:
        raise ModelSpecError(f"output {describe(output)} is floating point: spec.output_range must say 0-1, 0-255 or -1-1")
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
        raise ModelSpecError(f"image input {describe(image)} has rank {len(image.shape)}; an inpainting model takes 4-D batches")
    layout = _layout(spec, image)
    _check_tensor(image, "image input", layout, 3)
    _check_tensor(mask, "mask input", layout, 1)
    image_dtype(image, spec.normalisation, "image input")
    if not outputs:
        raise ModelSpecError("the graph has no outputs")
    output = _pick(spec.output, outputs, "output", "an output") or outputs[0]
    _check_tensor(output, "output", layout, 3)
    size = _bound_size(spec, (image, mask), layout)
    batches = {batch for batch in (static(t.shape[0]) for t in (image, mask)) if batch is not None}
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
    return BoundInpaintSpec(bound, DTYPES[image.type], DTYPES[mask.type], DTYPES[output.type], min(limits) if limits else None)
