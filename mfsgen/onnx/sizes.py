"""Size rules: how an image of any size becomes a network's input and its output comes back to
the image (pure array work). :class:`SizeRule` resizes (depth networks: ``fixed``, ``multiple``,
``pad``); :class:`InpaintSize` resizes (``fixed``) or keeps the resolution and pads (``multiple``),
for networks that must not resample the pixels they keep (inpainting)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np

from mfsgen.common.settings import setting
from mfsgen.onnx.tensors import ModelSpecError

SizePolicy = Literal["fixed", "multiple", "pad"]


InpaintPolicy = Literal["fixed", "multiple"]


# The longest inference side of any network mfsgen runs (depth, inpainting, stereo): 8192 x 8192
# RGB is 0.8 GB of float32 per image, far above what training images (long side 1280) or a
# benchmark's full resolution (Middlebury F: about 3000 x 2000) need; a larger size is a typo or a
# hostile graph that would end in an allocation failure.
MAX_INFERENCE_SIDE = 8192


def check_side_limit(size: tuple[int, int], what: str) -> None:
    """ModelSpecError when a graph's fixed input size (W, H) has a side above `MAX_INFERENCE_SIDE`.
    what: the input, for the message."""
    if max(size) > MAX_INFERENCE_SIDE:
        raise ModelSpecError(
            f"{what} is fixed at {size[0]}x{size[1]} (WxH), above {MAX_INFERENCE_SIDE} px a side: "
            "mfsgen refuses a network input that large (one image would take gigabytes)"
        )


# ImageNet mean colour in 0-255: what padding looks like to a network after normalisation (~0).
DEFAULT_PAD_VALUE = (124, 116, 104)


def interpolation(src: tuple[int, int], dst: tuple[int, int]) -> int:
    """The OpenCV interpolation that resizes (W, H) ``src`` to ``dst``: area averaging when
    shrinking avoids aliasing; linear when enlarging never overshoots."""
    return cv2.INTER_AREA if dst[0] <= src[0] and dst[1] <= src[1] else cv2.INTER_LINEAR


@dataclass(frozen=True)
class SizeRule:
    """How an image of any size becomes the network's input size.

    * ``fixed``: resize to ``size`` (W, H), ignoring the aspect ratio (MiDaS, DPT).
    * ``multiple``: keep the aspect ratio, shorter side ``short_side``, both sides rounded to a
      ``multiple`` (14 for DINOv2 patches, 32 for CNN strides).
    * ``pad``: keep the aspect ratio, fit inside ``size`` (W, H), pad the rest with ``pad_value``
      (RGB, 0-255) centred (Metric3D); the padding is cropped away from the output.
    """

    policy: SizePolicy = setting(help="fixed (resize to size), multiple (keep the aspect, round to a multiple) or pad")
    size: tuple[int, int] | None = setting(
        None, minimum=1, maximum=MAX_INFERENCE_SIDE, help="policies fixed and pad: the network input [width, height]"
    )
    short_side: int | None = setting(
        None, minimum=1, maximum=MAX_INFERENCE_SIDE, help="policy multiple: the shorter input side (px, before rounding)"
    )
    multiple: int = setting(
        1, minimum=1, maximum=MAX_INFERENCE_SIDE, help="policy multiple: both sides rounded to a multiple of this (14, 32)"
    )
    pad_value: tuple[float, float, float] = setting(
        DEFAULT_PAD_VALUE, minimum=0, maximum=255, help="policy pad: the padding's RGB colour, 0-255 (rounded)"
    )

    def __post_init__(self) -> None:
        if self.policy in ("fixed", "pad") and self.size is None:
            raise ModelSpecError(f"policy: {self.policy!r} needs size: [width, height]")
        if self.policy == "multiple" and self.short_side is None:
            raise ModelSpecError("policy: 'multiple' needs short_side (and usually multiple: 14 or 32)")
        red, green, blue = (int(round(v)) for v in self.pad_value)
        object.__setattr__(self, "pad_value", (red, green, blue))

    @property
    def canvas(self) -> tuple[int, int]:
        """The network input (W, H) of policies ``fixed`` and ``pad``."""
        if self.size is None:
            raise ModelSpecError(f"spec.size.policy {self.policy!r} has no size")
        return self.size

    @property
    def short(self) -> int:
        """The shorter input side (pixels, before rounding) of policy ``multiple``."""
        if self.short_side is None:
            raise ModelSpecError(f"spec.size.policy {self.policy!r} has no short_side")
        return self.short_side

    def to_dict(self) -> dict[str, Any]:
        """The fields the policy uses (the depth cache key hashes this)."""
        out: dict[str, Any] = {"policy": self.policy}
        if self.policy in ("fixed", "pad"):
            out["size"] = list(self.canvas)
        if self.policy == "multiple":
            out["short_side"] = self.short_side
            out["multiple"] = self.multiple
        if self.policy == "pad":
            out["pad_value"] = list(self.pad_value)
        return out


@dataclass(frozen=True)
class Placement:
    """Where an image goes in the network input: canvas (W, H) and the content box inside it."""

    canvas: tuple[int, int]
    box: tuple[int, int, int, int]  # x0, y0, width, height of the resized image on the canvas


def _round_to(value: float, multiple: int) -> int:
    return max(multiple, int(round(value / multiple)) * multiple)


def place(rule: SizeRule, width: int, height: int) -> Placement:
    """The inference canvas and content box for an image of ``width`` x ``height`` pixels."""
    if width < 1 or height < 1:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if rule.policy == "fixed":
        w, h = rule.canvas
        return Placement((w, h), (0, 0, w, h))
    if rule.policy == "multiple":
        scale = rule.short / min(width, height)
        w, h = _round_to(width * scale, rule.multiple), _round_to(height * scale, rule.multiple)
        return Placement((w, h), (0, 0, w, h))
    canvas_w, canvas_h = rule.canvas
    scale = min(canvas_w / width, canvas_h / height)
    w = min(canvas_w, max(1, int(round(width * scale))))
    h = min(canvas_h, max(1, int(round(height * scale))))
    return Placement((canvas_w, canvas_h), ((canvas_w - w) // 2, (canvas_h - h) // 2, w, h))


def fit_image(image: np.ndarray, placement: Placement, pad_value: tuple[float, float, float]) -> np.ndarray:
    """image: (H, W, 3) uint8 -> (canvas H, canvas W, 3) uint8, resized into the content box."""
    x0, y0, w, h = placement.box
    height, width = image.shape[:2]
    if (w, h) == (width, height):
        resized = image
    else:
        resized = cv2.resize(image, (w, h), interpolation=interpolation((width, height), (w, h)))
    canvas_w, canvas_h = placement.canvas
    if (w, h) == (canvas_w, canvas_h):
        return resized
    return cv2.copyMakeBorder(
        resized, y0, canvas_h - h - y0, x0, canvas_w - w - x0, cv2.BORDER_CONSTANT, value=tuple(map(int, pad_value))
    )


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


def canvas_size(rule: InpaintSize, width: int, height: int) -> tuple[int, int]:
    """The network input (W, H) for an image of ``width`` x ``height``."""
    if rule.policy == "fixed":
        return rule.canvas
    return -(-width // rule.multiple) * rule.multiple, -(-height // rule.multiple) * rule.multiple
