"""Isotropic resize so the training crop fits (paper §3.4)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from mfsgen.common.failures import SampleError

# Images narrower than this, after resizing, are too elongated to hold a training crop sensibly.
MAX_ASPECT_RATIO = 8.0


MIN_SIDE = 16


def fitted_size(width: int, height: int, min_size: tuple[int, int], max_long_side: int) -> tuple[tuple[int, int], float]:
    """Size after the isotropic resize (W, H) and its scale, before the bounds `target_size` adds.

    Large images shrink so their long side is `max_long_side`; then any image that no longer holds
    the training crop `min_size` (W, H) grows until it does. The crop wins when both apply.
    """
    if min(width, height) < MIN_SIDE:
        raise SampleError("resize.too_small", f"image too small ({width}x{height}; both sides must be >= {MIN_SIDE})")
    if max(width, height) / min(width, height) > MAX_ASPECT_RATIO:
        raise SampleError("resize.aspect_ratio", f"aspect ratio of {width}x{height} exceeds {MAX_ASPECT_RATIO:g}:1")
    scale = min(1.0, max_long_side / max(width, height))
    if width * scale < min_size[0] or height * scale < min_size[1]:
        scale = max(min_size[0] / width, min_size[1] / height)
    if scale == 1.0:
        return (width, height), scale
    # max() absorbs rounding below the crop when the crop set the scale
    return (max(min_size[0], round(width * scale)), max(min_size[1], round(height * scale))), scale


def target_size(
    width: int, height: int, min_size: tuple[int, int], max_long_side: int, max_upscale: float = math.inf
) -> tuple[int, int]:
    """`fitted_size`, refused (SampleError) when holding the crop puts its long side past
    `max_long_side` (``resize.aspect_ratio``: a 1024x134 banner would need 2445x320; a limit below
    the crop's longer side counts as that side: the crop wins), or when it grows the image more
    than `max_upscale` times per side (``resize.too_small``: a tiny image blown up to the crop is
    mostly interpolation)."""
    size, scale = fitted_size(width, height, min_size, max_long_side)
    crop = f"the {min_size[0]}x{min_size[1]} training crop (images.min_size)"
    limit = max(max_long_side, *min_size)
    if max(size) > limit:
        raise SampleError(
            "resize.aspect_ratio",
            f"{width}x{height} is too elongated: holding {crop} makes it {size[0]}x{size[1]}, past images.max_long_side {limit}",
        )
    if scale > max_upscale:
        raise SampleError(
            "resize.too_small",
            f"image too small: {width}x{height} would grow {scale:.2f}x to hold {crop}; images.max_upscale is {max_upscale:g}",
        )
    return size


# Below this shrink factor (per side) area averaging is needed against aliasing; above it, a box
# of at most 1.25 px is nearly bilinear, and OpenCV's area resize at a non-integer factor is 6x
# slower than bilinear (12 ms against 2 ms for 1282x1110 -> 1280x1108).
AREA_BELOW_FACTOR = 0.8


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (H, W, 3) uint8 to `size` (W, H): area averaging to shrink by more than 1/0.8,
    bilinear to shrink by less, bicubic to grow."""
    height, width = image.shape[:2]
    if (width, height) == tuple(size):
        return image
    factor = min(size[0] / width, size[1] / height)
    if factor < AREA_BELOW_FACTOR:
        interpolation = cv2.INTER_AREA
    elif size[0] * size[1] < width * height:
        interpolation = cv2.INTER_LINEAR
    else:
        interpolation = cv2.INTER_CUBIC
    return cv2.resize(image, tuple(size), interpolation=interpolation)
