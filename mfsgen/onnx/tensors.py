"""A graph's tensors as the model specs see them: signatures, the one dtype table, layouts, the
input normalisations and the image batch (pure array work; no session here)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, TypeVar, get_args

import numpy as np

from mfsgen.common.constants import IMAGENET_MEAN, IMAGENET_STD
from mfsgen.common.settings import SettingsError, build

Layout = Literal["nchw", "nhwc"]


# mean_std: (RGB / 255 - mean) / std with a spec's own mean and std, in the network's channel order
# (a depth spec's); the named ones are every spec's
Normalisation = Literal["none", "imagenet", "half", "raw255", "mean_std"]
NamedNormalisation = Literal["none", "imagenet", "half", "raw255"]
# The order of the colour channels a network takes: BGR for networks from Caffe or OpenCV pipelines
ChannelOrder = Literal["rgb", "bgr"]


INPUT_NORMALISATIONS: tuple[Normalisation, ...] = get_args(Normalisation)


# The ONNX tensor types mfsgen feeds or reads, as numpy dtypes; each role accepts a subset of them.
DTYPES: dict[str, type] = {
    "tensor(float)": np.float32,
    "tensor(float16)": np.float16,
    "tensor(double)": np.float64,
    "tensor(uint8)": np.uint8,
    "tensor(int64)": np.int64,
    "tensor(int32)": np.int32,
}
# An image input: floating point fed normalised pixels, uint8 fed raw 0-255 ones.
IMAGE_TYPES = ("tensor(float)", "tensor(float16)", "tensor(uint8)")
FLOAT_IMAGE_TYPES = ("tensor(float)", "tensor(float16)")
# A map or value read back (depth, focal length, point map).
FLOAT_TYPES = ("tensor(float)", "tensor(float16)", "tensor(double)")
# A constant input fed one number (MoGe-2's `num_tokens` is an int64 scalar).
NUMBER_TYPES = ("tensor(int64)", "tensor(int32)", "tensor(float)", "tensor(double)")


class ModelSpecError(ValueError):
    """A model spec is malformed or does not match the ONNX graph (raised at start-up)."""


_Spec = TypeVar("_Spec")


def build_spec(cls: type[_Spec], data: Any, where: str) -> _Spec:
    """Spec settings dataclass ``cls`` (depth, inpainting and stereo specs) from the mapping
    ``data``: its schema checks keys, types, choices and bounds, its ``__post_init__`` the rules
    between fields. Raises ModelSpecError naming the key (``depth.spec.size.policy: ...``)."""
    try:
        spec: _Spec = build(cls, data, where)
    except SettingsError as error:
        raise ModelSpecError(str(error)) from error
    return spec


@dataclass(frozen=True)
class TensorSignature:
    """One graph input or output: name, ONNX type string (``tensor(float)``), shape (int or symbol)."""

    name: str
    type: str
    shape: tuple[int | str | None, ...]


def signature(values: Sequence[Any]) -> list[TensorSignature]:
    """ONNX Runtime NodeArgs (``session.get_inputs()``) -> TensorSignatures."""
    return [TensorSignature(v.name, v.type, tuple(v.shape)) for v in values]


def static(dim: int | str | None) -> int | None:
    """A dimension's fixed size, None where the graph leaves it free (a symbol, 0 or -1)."""
    return dim if isinstance(dim, int) and dim > 0 else None


def static_dims(tensor: TensorSignature) -> list[int | None]:
    return [static(d) for d in tensor.shape]


def describe(tensor: TensorSignature) -> str:
    return f"{tensor.name!r} {list(tensor.shape)}"


def several_channels(tensor: TensorSignature) -> bool:
    """Whether an output holds several maps per image rather than one: a 4-D tensor with 3
    channels last (an (N, H, W, 3) point map), or with a fixed axis 1 other than 1 and an axis 3
    not fixed at 1 (a 2-channel flow, 3-channel normals; a free axis 3 there is a width, not one
    channel, as in [N, 2, H, W])."""
    dims = static_dims(tensor)
    return len(dims) == 4 and (dims[3] == 3 or (dims[1] not in (None, 1) and dims[3] != 1))


def dtype_of(tensor: TensorSignature, accepted: Sequence[str], role: str) -> type:
    """The numpy dtype of ``tensor``, which must be one of the ONNX types ``accepted``."""
    if tensor.type not in accepted:
        raise ModelSpecError(f"{role} {describe(tensor)} has type {tensor.type}; supported: {', '.join(accepted)}")
    return DTYPES[tensor.type]


def image_dtype(tensor: TensorSignature, normalisation: Normalisation, role: str = "input") -> type:
    """The dtype of an image input: floating point (fed normalised pixels) or uint8, which takes
    the raw 0-255 pixels and so only fits normalisation ``raw255``."""
    dtype = dtype_of(tensor, IMAGE_TYPES, role)
    if dtype is np.uint8 and normalisation != "raw255":
        raise ModelSpecError(f"{role} {describe(tensor)} is uint8, which only fits normalisation 'raw255'")
    return dtype


def layout_of(dims: Sequence[int | None]) -> Layout | None:
    """The layout of a 4-D image batch with static dimensions ``dims`` (None where free): the one
    with 3 channels on its channel axis and not on the other's; None when that does not tell."""
    if dims[1] == 3 and dims[3] != 3:
        return "nchw"
    if dims[3] == 3 and dims[1] != 3:
        return "nhwc"
    return None


def axes(layout: Layout) -> tuple[int, int, int]:
    """The (channel, height, width) axes of a 4-D batch in ``layout``."""
    return (1, 2, 3) if layout == "nchw" else (3, 1, 2)


def spatial(tensor: TensorSignature, layout: Layout) -> tuple[int | None, int | None]:
    """(W, H) of a 4-D tensor in ``layout``, None where free."""
    dims = static_dims(tensor)
    _, height_axis, width_axis = axes(layout)
    return dims[width_axis], dims[height_axis]


def channels(tensor: TensorSignature, layout: Layout) -> int | None:
    return static(tensor.shape[axes(layout)[0]])


def image_layout(requested: Layout | None, tensor: TensorSignature, role: str = "input") -> Layout:
    """The spec's layout, or the one the 4-D image input's 3 channels show; checked against the
    input (its channels on the other axis, or a count other than 3, are refused)."""
    dims = static_dims(tensor)
    layout = requested or layout_of(dims)
    if layout is None and None not in (dims[1], dims[3]) and 3 not in (dims[1], dims[3]):
        # no spec.layout helps (a 1-channel mask, a grey image): saying to set one sent users to the next refusal
        raise ModelSpecError(f"{role} {describe(tensor)} has 3 channels on neither axis 1 nor 3; an RGB model needs 3")
    if layout is None:
        raise ModelSpecError(f"cannot tell the layout of {role} {describe(tensor)}; set spec.layout to nchw or nhwc")
    channel_axis = axes(layout)[0]
    other_axis = 4 - channel_axis  # where the other layout keeps its channels
    if dims[other_axis] == 3 and dims[channel_axis] != 3:
        raise ModelSpecError(
            f"spec.layout {layout!r} puts channels on axis {channel_axis}, but {role} {describe(tensor)} has its "
            f"3 channels on axis {other_axis}"
        )
    if dims[channel_axis] not in (None, 3):
        raise ModelSpecError(f"{role} {describe(tensor)} has {dims[channel_axis]} channels; an RGB model needs 3")
    return layout


def check_fixed_size(fixed: tuple[int | None, int | None], canvas: tuple[int, int] | None, rule: object, what: str) -> None:
    """Refuse a size rule whose canvas (W, H; None: it follows the image) contradicts the graph's
    ``fixed`` width and height (None where free). rule: the rule as the message shows it."""
    if fixed == (None, None):
        return
    if canvas is None or any(f is not None and f != c for f, c in zip(fixed, canvas, strict=True)):
        wanted = "x".join("?" if f is None else str(f) for f in fixed)
        raise ModelSpecError(f"{what} is fixed at {wanted} (WxH) but spec.size is {rule}")


def normalisation_coefficients(
    normalisation: Normalisation, mean: Sequence[float] | None = None, std: Sequence[float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (scale, offset) so that ``x * scale + offset`` normalises 0-255 RGB values;
    ``mean_std`` takes ``mean`` and ``std`` (3 values each, in units of the value / 255)."""
    if normalisation == "mean_std":
        if mean is None or std is None:
            raise ModelSpecError("normalisation 'mean_std' needs the spec's mean and std (3 values each, of RGB / 255)")
        given_mean, given_std = np.array(mean, np.float32), np.array(std, np.float32)
        return 1 / (255 * given_std), -given_mean / given_std
    if normalisation == "none":
        return np.full(3, 1 / 255, np.float32), np.zeros(3, np.float32)
    if normalisation == "imagenet":
        imagenet_std = np.array(IMAGENET_STD, np.float32)
        return 1 / (255 * imagenet_std), -np.array(IMAGENET_MEAN, np.float32) / imagenet_std
    if normalisation == "half":
        return np.full(3, 1 / 127.5, np.float32), np.full(3, -1.0, np.float32)
    if normalisation == "raw255":
        return np.ones(3, np.float32), np.zeros(3, np.float32)
    raise ModelSpecError(f"unknown normalisation {normalisation!r}; expected one of {INPUT_NORMALISATIONS}")


def image_batch(
    pixels: np.ndarray,
    normalisation: Normalisation,
    layout: Layout | None,
    dtype: type,
    channels: ChannelOrder = "rgb",
    mean_std: tuple[Sequence[float], Sequence[float]] | None = None,
) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> a network's image input: in the ``channels`` order, normalised (a
    uint8 input takes the pixels as they are; ``mean_std``: (mean, std) of ``mean_std``, in that
    order), in ``layout`` ((N, 3, H, W) for nchw) and ``dtype``, contiguous."""
    batch = pixels if channels == "rgb" else pixels[..., ::-1]
    if dtype is not np.uint8:
        scale, offset = normalisation_coefficients(normalisation, *(mean_std or (None, None)))
        if channels == "bgr" and normalisation != "mean_std":  # the named ones are RGB's (ImageNet's mean)
            scale, offset = scale[::-1], offset[::-1]
        batch = batch.astype(np.float32)
        batch *= scale
        batch += offset
    return to_layout(batch, layout, dtype)


def to_layout(batch: np.ndarray, layout: Layout | None, dtype: type) -> np.ndarray:
    """(N, H, W, C) -> the graph's layout and ``dtype``, contiguous."""
    if layout == "nchw":
        batch = batch.transpose(0, 3, 1, 2)
    return np.ascontiguousarray(batch, dtype=dtype)
