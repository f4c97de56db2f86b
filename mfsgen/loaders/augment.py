"""Training-time augmentations of stereo samples (numpy/OpenCV, pure functions).

The paper (§3.4, "Color Augmentation") augments only the synthesised right image, so that a network learns to
ignore the photometric differences real stereo pairs have: pixel noise σ = 0.05, brightness,
contrast and saturation ±0.2, hue ±0.01 and, with p = 0.5, a Gaussian blur with σ ~ U[0, 1]; then
ImageNet normalisation. Colour jitter follows torchvision's definitions on [0, 1] floats: factors
~ U[1 − x, 1 + x]; brightness scales, contrast blends with the mean grey level, saturation blends
with each pixel's grey level (ITU-R 601 luma); hue shifts the HSV hue by ~ U[−h, h] of the circle.

Two deliberate departures from torchvision, for speed (bench/bench_loader.py): the three linear
operations are composed into one colour matrix applied in one pass (clipped once, not after each
step), and the order is fixed (brightness, contrast, saturation, then hue) instead of random.
Without clipping the linear three commute, so only values that leave [0, 1] midway differ.

Spatial augmentation in the style of RAFT-Stereo and IGEV-Stereo (off by default, as the paper
trains without it): a random scale (2^U[lo, hi]), a stretch (independent extra x and y factors), a
small vertical shift of the right view's crop window and occluding "eraser" patches on the right
image. Scaling keeps the geometry exact: disparity is multiplied by the effective x scale (output
width / input width) and a resampled pixel stays valid only where every pixel it interpolates was.

Every random draw comes from the `np.random.Generator` passed in, and the drawn parameters are
returned so that runs are reproducible and testable.
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Literal

import cv2
import numpy as np

from mfsgen.common import constants as imagenet
from mfsgen.shards.members import Resample, View

IMAGENET_MEAN = np.array(imagenet.IMAGENET_MEAN, dtype=np.float32)
IMAGENET_STD = np.array(imagenet.IMAGENET_STD, dtype=np.float32)
# ITU-R 601 luma, as torchvision's rgb_to_grayscale
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float64)
# Gaussian noise is a lookup of uniform bytes in a table of 256 equiprobable normal quantiles
# (rescaled to unit variance; tails cut at 2.9 sigma): ~0.6 ms at 320x608x3 against ~5.5 ms for
# numpy's ziggurat, a difference that matters beside ~20 ms of PNG decoding per sample.
_NOISE_LEVELS = 256
# x → (x − mean) / std as a (3, 4) affine colour transform
_IMAGENET_AFFINE = np.hstack([np.diag(1 / IMAGENET_STD), (-IMAGENET_MEAN / IMAGENET_STD)[:, None]])

DisparityLimit = Literal["mask", "clamp"]


@dataclass(frozen=True)
class Jitter:
    """Colour-jitter ranges: factors ~ U[1 − x, 1 + x], hue shift ~ U[−hue, hue] (circle fraction)."""

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.01

    def __post_init__(self) -> None:
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"Jitter.{name} must lie in [0, 1], got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"Jitter.hue must lie in [0, 0.5], got {self.hue}")


@dataclass(frozen=True)
class JitterParams:
    """Drawn jitter: brightness, contrast and saturation factors and the hue shift (circle fraction)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float


@dataclass(frozen=True)
class AugmentSettings:
    """Every training-time augmentation, each a setting; the defaults are the paper's.

    crop: (height, width) of the random crop, None to keep the full sample.
    right_jitter: colour jitter of the right image only, None for none.
    noise_std: σ of Gaussian pixel noise on the right image, in [0, 1] intensity units.
    blur_probability, blur_sigma: chance of a Gaussian blur of the right image and its σ range, px.
    shared_jitter, shared_probability: one jitter applied to both images (the released code uses
    hue ±0.1 with p = 0.5), None for none.
    max_disparity, disparity_limit: pixels beyond it are masked out of `valid` or clamped to it.
    normalise: ImageNet mean/std normalisation, else images stay in [0, 1].

    Spatial augmentation (RAFT-Stereo / IGEV style; all off by default):
    scale: (lo, hi) of the log2 scale factor ~ U[lo, hi] applied to the whole sample before the
    crop (RAFT/IGEV: (-0.2, 0.4)); raised where it would make the sample smaller than the crop.
    stretch, stretch_probability: with that chance, x and y get independent extra factors
    2^U[-stretch, stretch] (RAFT/IGEV: 0.2 with p = 0.8); works with or without `scale`.
    y_jitter: the right view's crop window moves up or down by U{-j..j} px (RAFT/IGEV: 2); this
    deliberately breaks the rectification (right[y, x - d] is left[y + shift, x]); needs a crop.
    eraser_probability, eraser_count, eraser_size: with that chance, U{count} rectangles of side
    U{size} px (each side drawn separately, inclusive ranges) on the right image are filled with
    its mean colour (RAFT/IGEV: p = 0.5, 1-2 patches of 50-100 px).
    """

    crop: tuple[int, int] | None = (320, 608)
    right_jitter: Jitter | None = field(default_factory=Jitter)
    noise_std: float = 0.05
    blur_probability: float = 0.5
    blur_sigma: tuple[float, float] = (0.0, 1.0)
    shared_jitter: Jitter | None = None
    shared_probability: float = 0.5
    max_disparity: float | None = 192.0
    disparity_limit: DisparityLimit = "mask"
    normalise: bool = True
    scale: tuple[float, float] | None = None
    stretch: float = 0.0
    stretch_probability: float = 0.8
    y_jitter: int = 0
    eraser_probability: float = 0.0
    eraser_count: tuple[int, int] = (1, 2)
    eraser_size: tuple[int, int] = (50, 100)

    def __post_init__(self) -> None:
        if self.crop is not None and (len(self.crop) != 2 or min(self.crop) < 1):
            raise ValueError(f"crop must be (height, width) of positive ints, got {self.crop}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        for name in ("blur_probability", "shared_probability", "stretch_probability", "eraser_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        low, high = self.blur_sigma
        if not 0.0 <= low <= high:
            raise ValueError(f"blur_sigma must be (low, high) with 0 <= low <= high, got {self.blur_sigma}")
        if self.max_disparity is not None and self.max_disparity <= 0:
            raise ValueError(f"max_disparity must be > 0 or None, got {self.max_disparity}")
        if self.disparity_limit not in ("mask", "clamp"):
            raise ValueError(f"disparity_limit must be 'mask' or 'clamp', got {self.disparity_limit!r}")
        if self.scale is not None and (len(self.scale) != 2 or self.scale[0] > self.scale[1]):
            raise ValueError(f"scale must be (lo, hi) log2 factors with lo <= hi, got {self.scale}")
        if self.stretch < 0:
            raise ValueError(f"stretch must be >= 0 (a log2 factor), got {self.stretch}")
        if isinstance(self.y_jitter, bool) or not isinstance(self.y_jitter, int) or self.y_jitter < 0:
            raise ValueError(f"y_jitter must be a non-negative int (pixels), got {self.y_jitter!r}")
        if self.y_jitter and self.crop is None:
            raise ValueError("y_jitter moves the right view's crop window, so it needs a crop")
        for name in ("eraser_count", "eraser_size"):
            low, high = getattr(self, name)
            if not 1 <= low <= high:
                raise ValueError(f"{name} must be (low, high) with 1 <= low <= high, got {getattr(self, name)}")

    @property
    def spatial(self) -> bool:
        """Whether the sample is resampled (scale or stretch on)."""
        return self.scale is not None or self.stretch > 0


@dataclass(frozen=True)
class RightParams:
    """What the right-image augmentation drew: jitter (None if off), blur σ (0 = no blur), noise σ."""

    jitter: JitterParams | None
    blur_sigma: float
    noise_std: float


@dataclass(frozen=True)
class SpatialParams:
    """What the spatial augmentation drew.

    scale_x, scale_y: effective factors (output size / input size; disparity was multiplied by
    scale_x). y_shift: rows the right view's window lies below the left's (right_out[y] is the
    scaled right image's row top + y + y_shift). erased: (top, left, height, width) of each eraser
    patch in the output, clipped to it.
    """

    scale_x: float = 1.0
    scale_y: float = 1.0
    y_shift: int = 0
    erased: tuple[tuple[int, int, int, int], ...] = ()


@dataclass(frozen=True)
class AugmentedPair:
    """A training sample after `augment_pair`.

    left, right: (3, h, w) float32, ImageNet-normalised (or [0, 1] without normalisation); views
    of (h, w, 3) buffers (call `np.ascontiguousarray` if a contiguous array is needed).
    disparity: (h, w) float32, pixels, 0 where not finite. valid: (h, w) bool, the loss mask.
    crop: (top, left) of the left view's window in the (scaled) sample, px.
    right_params / shared_params / spatial: the draws.
    extras: the `Extra` arrays given to `augment_pair`, by name, each through its view's geometry
    (a disparity with 0 where it was not finite), e.g. ``occluded`` (h, w) bool and
    ``disparity_right`` (h, w) float32 px.
    """

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    crop: tuple[int, int]
    right_params: RightParams
    shared_params: JitterParams | None
    spatial: SpatialParams = field(default_factory=SpatialParams)
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True)
class Extra:
    """A further (H, W) array moved with the sample by `augment_pair` (an optional member).

    view: the view whose crop window (and y-jitter) it takes. resample: ``nearest`` (masks) or
    ``disparity`` (as the disparity: bilinear where valid, multiplied by the x scale), when the
    sample is scaled; ``linear`` for any other continuous value.
    """

    array: np.ndarray
    view: View
    resample: Resample


def _scale_extra(extra: Extra, size: tuple[int, int]) -> Extra:
    if extra.resample == "disparity":
        array = scale_disparity(extra.array, size)
    else:
        interpolation = cv2.INTER_NEAREST if extra.resample == "nearest" else cv2.INTER_LINEAR
        source = extra.array.view(np.uint8) if extra.array.dtype == bool else extra.array
        array = cv2.resize(source, size, interpolation=interpolation).astype(extra.array.dtype, copy=False)
    return Extra(array, extra.view, extra.resample)


def _crop_extra(extra: Extra, top: int, left: int, y_shift: int, crop: tuple[int, int]) -> np.ndarray:
    return crop_array(extra.array, top + (y_shift if extra.view == "right" else 0), left, crop)


def _finished_extra(extra: Extra, array: np.ndarray) -> np.ndarray:
    if extra.resample != "disparity":
        return array
    return np.where(np.isfinite(array), array, np.float32(0.0)).astype(np.float32, copy=False)


def crop_window(rng: np.random.Generator, shape: tuple[int, int], crop: tuple[int, int]) -> tuple[int, int]:
    """A uniform random (top, left) of a `crop` (h, w) window in an image of `shape` (H, W).

    An image smaller than the crop along an axis gets offset 0 there (`crop_array` pads it).
    """
    top = int(rng.integers(0, max(shape[0] - crop[0], 0) + 1))
    left = int(rng.integers(0, max(shape[1] - crop[1], 0) + 1))
    return top, left


def crop_array(array: np.ndarray, top: int, left: int, crop: tuple[int, int]) -> np.ndarray:
    """The (h, w[, C]) window at (top, left) of `array`, zero-padded (False for bool) at the bottom
    and right where the array is smaller than the crop."""
    window = array[top : top + crop[0], left : left + crop[1]]
    pad = ((0, crop[0] - window.shape[0]), (0, crop[1] - window.shape[1])) + ((0, 0),) * (array.ndim - 2)
    if pad[0][1] or pad[1][1]:
        window = np.pad(window, pad)
    return window


def draw_jitter(rng: np.random.Generator, jitter: Jitter) -> JitterParams:
    """Draw jitter parameters within `jitter`'s ranges."""
    return JitterParams(
        brightness=float(rng.uniform(1 - jitter.brightness, 1 + jitter.brightness)),
        contrast=float(rng.uniform(1 - jitter.contrast, 1 + jitter.contrast)),
        saturation=float(rng.uniform(1 - jitter.saturation, 1 + jitter.saturation)),
        hue=float(rng.uniform(-jitter.hue, jitter.hue)),
    )


def colour_matrix(params: JitterParams, mean_luma: float) -> np.ndarray:
    """The (3, 4) affine colour transform of brightness, then contrast, then saturation.

    mean_luma: the image's mean grey level, which contrast blends towards (after brightness it is
    scaled by the brightness factor, since every step is linear).
    """
    b, c, s = params.brightness, params.contrast, params.saturation
    # saturation: s·x + (1 − s)·luma(x)·(1, 1, 1)
    saturation = s * np.eye(3) + (1 - s) * np.outer(np.ones(3), _LUMA)
    matrix = np.empty((3, 4))
    matrix[:, :3] = b * c * saturation  # saturation keeps grey levels, so it commutes with contrast
    matrix[:, 3] = (1 - c) * b * mean_luma
    return matrix.astype(np.float32)


def shift_hue(image: np.ndarray, hue: float) -> np.ndarray:
    """Shift the HSV hue of an (H, W, 3) float32 RGB image in [0, 1] by `hue` of the circle."""
    hsv: np.ndarray = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)  # float32 HSV: hue in degrees [0, 360)
    # OpenCV's HSV2RGB wraps hues in [360, 720) but not negative ones (those come back with wrong
    # colours), so a negative shift is applied as the equivalent positive one, in [0, 360).
    hsv[..., 0] += np.float32((hue % 1.0) * 360.0)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def apply_jitter(image: np.ndarray, params: JitterParams) -> np.ndarray:
    """Colour-jitter an (H, W, 3) float32 RGB image in [0, 1]; the result is clipped to [0, 1]."""
    mean_luma = float(np.dot(cv2.mean(image)[:3], _LUMA))
    out = cv2.transform(image, colour_matrix(params, mean_luma))
    np.clip(out, 0.0, 1.0, out=out)
    if params.hue != 0.0:
        out = shift_hue(out, params.hue)
        np.clip(out, 0.0, 1.0, out=out)
    return out


@cache
def _noise_table() -> np.ndarray:
    quantile = statistics.NormalDist().inv_cdf
    table = np.array([quantile((k + 0.5) / _NOISE_LEVELS) for k in range(_NOISE_LEVELS)])
    return (table / table.std()).astype(np.float32)


def gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...], std: float) -> np.ndarray:
    """Gaussian pixel noise of standard deviation `std`, float32 of `shape`, drawn from `rng`."""
    levels = rng.integers(0, _NOISE_LEVELS, shape, dtype=np.uint8)
    return cv2.LUT(levels, _noise_table() * np.float32(std))


def augment_right(image: np.ndarray, rng: np.random.Generator, settings: AugmentSettings) -> tuple[np.ndarray, RightParams]:
    """The paper's right-image augmentation: jitter, then blur (with probability), then noise.

    image: (H, W, 3) float32 RGB in [0, 1]. Returns the augmented image (same shape, in [0, 1])
    and the parameters drawn.
    """
    jitter = draw_jitter(rng, settings.right_jitter) if settings.right_jitter is not None else None
    out = apply_jitter(image, jitter) if jitter is not None else image
    blur_sigma = 0.0
    if rng.random() < settings.blur_probability:
        blur_sigma = float(rng.uniform(*settings.blur_sigma))
        if blur_sigma > 0.0:  # OpenCV needs a positive σ to size the kernel
            out = cv2.GaussianBlur(out, (0, 0), sigmaX=blur_sigma)
    if settings.noise_std > 0.0:
        out = out + gaussian_noise(rng, out.shape, settings.noise_std)
        np.clip(out, 0.0, 1.0, out=out)
    return out, RightParams(jitter, blur_sigma, settings.noise_std)


def to_chw(image: np.ndarray, normalised: bool = True) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] → (3, H, W) float32, ImageNet mean/std-normalised if asked.

    The result is a transposed view, not a copy: batch collation copies it anyway.
    """
    if normalised:
        # one affine pass in OpenCV; numpy's broadcasting costs ~10x more at 320x608
        image = cv2.transform(image, _IMAGENET_AFFINE)
    return image.transpose(2, 0, 1)


def limit_disparity(
    disparity: np.ndarray, max_disparity: float | None, mode: DisparityLimit = "mask"
) -> tuple[np.ndarray, np.ndarray]:
    """The training target and its validity: finite, > 0 and, with mode ``mask``, ≤ max_disparity.

    disparity: (H, W) float32, pixels. mode ``clamp`` lowers larger values to max_disparity and
    keeps them valid. Non-finite values become 0 so that a masked loss cannot produce NaN gradients.
    Returns (disparity (H, W) float32, valid (H, W) bool).
    """
    finite = np.isfinite(disparity)
    valid = finite & (disparity > 0)
    out = np.where(finite, disparity, np.float32(0.0)).astype(np.float32, copy=False)
    if max_disparity is not None:
        if mode == "mask":
            valid &= out <= max_disparity
        elif mode == "clamp":
            out = np.minimum(out, np.float32(max_disparity))
        else:
            raise ValueError(f"disparity limit mode must be 'mask' or 'clamp', got {mode!r}")
    return out, valid


def draw_scale(rng: np.random.Generator, settings: AugmentSettings, shape: tuple[int, int]) -> tuple[float, float]:
    """Draw the (x, y) scale factors of a sample of `shape` (H, W) under `settings`.

    The factors are raised where the scaled sample would be smaller than the crop (plus the
    y-jitter margin), so that scaling never introduces padding.
    """
    scale_x = scale_y = 1.0
    if settings.scale is not None:
        scale_x = scale_y = float(2.0 ** rng.uniform(*settings.scale))
    if settings.stretch > 0 and rng.random() < settings.stretch_probability:
        scale_x *= float(2.0 ** rng.uniform(-settings.stretch, settings.stretch))
        scale_y *= float(2.0 ** rng.uniform(-settings.stretch, settings.stretch))
    if settings.crop is not None:
        scale_y = max(scale_y, (settings.crop[0] + 2 * settings.y_jitter) / shape[0])
        scale_x = max(scale_x, settings.crop[1] / shape[1])
    return scale_x, scale_y


def scale_sample(
    left: np.ndarray, right: np.ndarray, disparity: np.ndarray, scale_x: float, scale_y: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """Resample a sample by (scale_x, scale_y), keeping `right[y, x - d] = left[y, x]`.

    left, right: (H, W, 3) uint8; disparity: (H, W) float32, pixels. Images and disparity are
    resampled bilinearly (OpenCV's pixel-centre convention) and the disparity is multiplied by the
    effective x scale. A pixel keeps its disparity only where its nearest source pixel is valid
    (finite, > 0) and so is every pixel its bilinear value mixes; elsewhere it becomes 0, which
    `limit_disparity` marks invalid. Returns (left, right, disparity, effective scale_x, scale_y).
    """
    size = scaled_size(disparity.shape, scale_x, scale_y)
    effective_x, effective_y = size[0] / disparity.shape[1], size[1] / disparity.shape[0]
    left = cv2.resize(left, size, interpolation=cv2.INTER_LINEAR)
    right = cv2.resize(right, size, interpolation=cv2.INTER_LINEAR)
    return left, right, scale_disparity(disparity, size), effective_x, effective_y


def scaled_size(shape: tuple[int, int], scale_x: float, scale_y: float) -> tuple[int, int]:
    """(width, height) of an (H, W) array scaled by (scale_x, scale_y), at least 1 px each."""
    return max(1, round(shape[1] * scale_x)), max(1, round(shape[0] * scale_y))


def scale_disparity(disparity: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An (H, W) float32 disparity map (pixels; valid where finite and > 0) resampled to `size`
    (W', H') bilinearly and multiplied by the x scale W' / W. A pixel keeps its value only where
    its nearest source pixel is valid and so is every pixel its bilinear value mixes; elsewhere
    it is 0 (invalid). Returns (H', W') float32."""
    usable = np.isfinite(disparity) & (disparity > 0)
    clean = np.where(usable, disparity, np.float32(0.0)).astype(np.float32, copy=False)
    scaled = cv2.resize(clean, size, interpolation=cv2.INTER_LINEAR) * np.float32(size[0] / disparity.shape[1])
    nearest = cv2.resize(usable.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    # a bilinear value that mixed an invalid neighbour (weight < 1 of valid ones) is not a disparity
    whole = cv2.resize(usable.astype(np.float32), size, interpolation=cv2.INTER_LINEAR) > 0.999
    scaled[~(nearest & whole)] = 0.0
    return scaled


def jittered_window(
    rng: np.random.Generator, shape: tuple[int, int], crop: tuple[int, int], y_jitter: int
) -> tuple[int, int, int]:
    """(top, left, y_shift): a crop window and the right view's vertical shift U{-j..j}.

    The left window's top leaves room for the shift where the image allows; the shift is
    reduced where it would leave the image.
    """
    room = max(shape[0] - crop[0], 0)
    margin = min(y_jitter, room // 2)
    top = int(rng.integers(margin, room - margin + 1))
    left = int(rng.integers(0, max(shape[1] - crop[1], 0) + 1))
    shift = int(rng.integers(-y_jitter, y_jitter + 1))
    return top, left, int(np.clip(top + shift, 0, room)) - top


def erase_patches(
    image: np.ndarray, rng: np.random.Generator, count: tuple[int, int], size: tuple[int, int]
) -> tuple[np.ndarray, tuple[tuple[int, int, int, int], ...]]:
    """Fill U{count} rectangles of `image` with its mean colour (an occluder the left view lacks).

    image: (H, W, 3) float32, changed in place. size: inclusive (low, high) of each side, px;
    corners are uniform over the image and patches are clipped to it. Returns the image and the
    (top, left, height, width) of each patch.
    """
    height, width = image.shape[:2]
    mean = np.asarray(cv2.mean(image)[:3], dtype=np.float32)
    boxes = []
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        top, left = int(rng.integers(0, height)), int(rng.integers(0, width))
        h, w = (int(v) for v in rng.integers(size[0], size[1] + 1, 2))
        h, w = min(h, height - top), min(w, width - left)
        image[top : top + h, left : left + w] = mean
        boxes.append((top, left, h, w))
    return image, tuple(boxes)


@dataclass(frozen=True)
class AugmentedViews:
    """Several views of one sample after `augment_views`: images (3, h, w) float32 each, as
    `AugmentedPair`'s; disparities (h, w) float32 px, 0 where not finite, and their valid masks,
    one per disparity given (None where none was); right_params: the draws of each view after the
    first; the rest as `AugmentedPair`."""

    images: list[np.ndarray]
    disparities: list[np.ndarray | None]
    valid: list[np.ndarray | None]
    crop: tuple[int, int]
    right_params: list[RightParams]
    shared_params: JitterParams | None
    spatial: SpatialParams
    extras: dict[str, np.ndarray]


def augment_pair(
    left: np.ndarray,
    right: np.ndarray,
    disparity: np.ndarray,
    rng: np.random.Generator,
    settings: AugmentSettings,
    *,
    extras: Mapping[str, Extra] | None = None,
) -> AugmentedPair:
    """The whole training transform of one sample: scale and stretch, crop (with the right view's
    y-jitter), shared jitter, right-image augmentation, eraser patches, normalisation and the
    max-disparity rule.

    left, right: (H, W, 3) uint8 RGB. disparity: (H, W) float32, pixels, left view.
    extras: further (H, W) arrays by name (`Extra`: e.g. an occlusion mask that follows the left
    view, a right-view disparity that follows the right one), returned in `AugmentedPair.extras`.
    The crop takes the same window from all of them, which keeps the disparity aligned (both
    views shift by the same columns); a sample smaller than the crop is zero-padded and the
    padding is invalid. `augment_views` with the two views.
    """
    views = augment_views([left, right], [disparity, None], rng, settings, extras=extras)
    target, valid = views.disparities[0], views.valid[0]
    assert target is not None and valid is not None
    left_chw, right_chw = views.images
    return AugmentedPair(
        left_chw, right_chw, target, valid, views.crop, views.right_params[0], views.shared_params, views.spatial, views.extras
    )


def augment_views(
    images: Sequence[np.ndarray],
    disparities: Sequence[np.ndarray | None],
    rng: np.random.Generator,
    settings: AugmentSettings,
    *,
    extras: Mapping[str, Extra] | None = None,
) -> AugmentedViews:
    """`augment_pair` over any number of views of one sample, each moved the same way.

    images: (H, W, 3) uint8 RGB, at least two; the first is the reference view (the pair's left),
    every other one takes the right view's part: its crop window shifted by the one y-jitter, the
    right-image augmentation and eraser patches, each view its own draws, in order. disparities:
    (H, W) float32 px, one per image, of that view (None: none). The one spatial scale, crop window
    and shared jitter apply to every view; each disparity goes through the max-disparity rule.
    With two views the draws are `augment_pair`'s.
    """
    if len(images) < 2 or len(disparities) != len(images):
        raise ValueError(
            f"augment_views needs two or more views and one disparity (or None) each, got {len(images)} and {len(disparities)}"
        )
    shape = images[0].shape
    for array in [*images, *(d for d in disparities if d is not None)]:
        if array.shape[:2] != shape[:2] or (array.ndim == 3 and array.shape != shape):
            raise ValueError(f"every view and disparity must share (H, W): {shape} and {array.shape}")
    extras = dict(extras or {})
    for name, extra in extras.items():
        if extra.array.shape != shape[:2]:
            raise ValueError(f"{name} {extra.array.shape} and the views {shape[:2]} must share (H, W)")
    views, maps = list(images), list(disparities)
    scale_x = scale_y = 1.0
    if settings.spatial:
        scale_x, scale_y = draw_scale(rng, settings, shape[:2])
        size = scaled_size(shape[:2], scale_x, scale_y)
        scale_x, scale_y = size[0] / shape[1], size[1] / shape[0]
        extras = {name: _scale_extra(extra, size) for name, extra in extras.items()}
        views = [cv2.resize(view, size, interpolation=cv2.INTER_LINEAR) for view in views]
        maps = [None if d is None else scale_disparity(d, size) for d in maps]
    views, maps, arrays, (top, offset, y_shift) = _crop_views(views, maps, extras, rng, settings)
    floats, shared, right_params, erased = _photometric(views, rng, settings)
    limited = [None if d is None else limit_disparity(d, settings.max_disparity, settings.disparity_limit) for d in maps]
    return AugmentedViews(
        [to_chw(view, settings.normalise) for view in floats],
        [None if pair is None else pair[0] for pair in limited],
        [None if pair is None else pair[1] for pair in limited],
        (top, offset),
        right_params,
        shared,
        SpatialParams(scale_x, scale_y, y_shift, erased),
        {name: _finished_extra(extras[name], array) for name, array in arrays.items()},
    )


def _crop_views(
    views: list[np.ndarray],
    disparities: list[np.ndarray | None],
    extras: Mapping[str, Extra],
    rng: np.random.Generator,
    settings: AugmentSettings,
) -> tuple[list[np.ndarray], list[np.ndarray | None], dict[str, np.ndarray], tuple[int, int, int]]:
    """`augment_views`'s crop: the views, disparities and extra arrays in one window (every view
    after the first shifted by the y-jitter), and (top, left, y_shift); all as they are without
    ``settings.crop``."""
    if settings.crop is None:
        return views, disparities, {name: extra.array for name, extra in extras.items()}, (0, 0, 0)
    shape = views[0].shape[:2]
    if settings.y_jitter:
        top, offset, y_shift = jittered_window(rng, shape, settings.crop, settings.y_jitter)
    else:
        (top, offset), y_shift = crop_window(rng, shape, settings.crop), 0
    # zero padding leaves disparity 0 there, which `limit_disparity` marks invalid
    tops = [top] + [top + y_shift] * (len(views) - 1)
    views = [crop_array(view, row, offset, settings.crop) for view, row in zip(views, tops, strict=True)]
    disparities = [
        None if d is None else crop_array(d, row, offset, settings.crop) for d, row in zip(disparities, tops, strict=True)
    ]
    arrays = {name: _crop_extra(extra, top, offset, y_shift, settings.crop) for name, extra in extras.items()}
    return views, disparities, arrays, (top, offset, y_shift)


def _photometric(
    views: Sequence[np.ndarray], rng: np.random.Generator, settings: AugmentSettings
) -> tuple[list[np.ndarray], JitterParams | None, list[RightParams], tuple[tuple[int, int, int, int], ...]]:
    """`augment_views`'s colour transforms of the (h, w, 3) uint8 views: all to float32 [0, 1],
    the shared jitter, then each view after the first its own right-view augmentation and eraser
    patches. Returns the views and the draws (shared jitter or None, each right view's, the
    erased boxes of them all)."""
    floats = [view.astype(np.float32) * np.float32(1 / 255) for view in views]
    shared = None
    if settings.shared_jitter is not None and rng.random() < settings.shared_probability:
        shared = draw_jitter(rng, settings.shared_jitter)
        floats = [apply_jitter(view, shared) for view in floats]
    right_params: list[RightParams] = []
    erased: list[tuple[int, int, int, int]] = []
    for k in range(1, len(floats)):
        floats[k], params = augment_right(floats[k], rng, settings)
        right_params.append(params)
        if settings.eraser_probability > 0 and rng.random() < settings.eraser_probability:
            floats[k], boxes = erase_patches(floats[k], rng, settings.eraser_count, settings.eraser_size)
            erased += boxes
    return floats, shared, right_params, tuple(erased)
