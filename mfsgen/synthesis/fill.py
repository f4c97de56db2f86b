"""Background fill of occlusion holes with a colour-transferred other image (paper §3.2)."""

from __future__ import annotations

from functools import cached_property

import cv2
import numpy as np
from numba import njit

from mfsgen.common.arrays import as_rgb


def resize_to_canvas(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Scale ``image`` isotropically to cover a height x width canvas and crop the centre.

    image: (h, w, 3) uint8, any size. Keeping the aspect ratio keeps background textures natural.
    Returns (height, width, 3) uint8 (the input itself when it already has that size).
    """
    image = as_rgb(image, "background")
    if not (height > 0 and width > 0):
        raise ValueError(f"canvas must be positive, got {height} x {width}")
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    factor = max(height / h, width / w)
    scaled_h, scaled_w = max(height, round(h * factor)), max(width, round(w * factor))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    scaled = cv2.resize(image, (scaled_w, scaled_h), interpolation=interpolation)
    top, left = (scaled_h - height) // 2, (scaled_w - width) // 2
    return np.ascontiguousarray(scaled[top : top + height, left : left + width])


# OpenCV's 8-bit CIELAB stores L * 255 / 100, a + 128, b + 128.
_LAB8_SCALE = np.array([100 / 255, 1.0, 1.0])
_LAB8_OFFSET = np.array([0.0, 128.0, 128.0])


def lab_statistics(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and standard deviation of ``image`` in CIELAB.

    image: (H, W, 3) uint8 RGB. Returns (mean, std), each (3,) float64 in CIELAB units (L 0-100, a,
    b): the population statistics over every fourth row and column of the image, with OpenCV's
    8-bit (table-driven) conversion, which cuts the cost of the fill by a quarter. On the 88 photos
    of the test corpus at 640x480 the results are within 0.5 units (means) and 8 % (deviations, the
    worst being nearly flat logos) of full-resolution float CIELAB.
    """
    image = as_rgb(image, "image")
    # Whole pixels as 3-byte items: numpy copies every fourth one 2x faster than (h, w, 3) bytes.
    pixels = image.reshape(image.shape[0], -1).view("V3")[::4, ::4]
    subsampled = np.ascontiguousarray(pixels).view(np.uint8).reshape(*pixels.shape, 3)
    mean, std = cv2.meanStdDev(cv2.cvtColor(subsampled, cv2.COLOR_RGB2Lab))
    return mean.ravel() * _LAB8_SCALE - _LAB8_OFFSET, std.ravel() * _LAB8_SCALE


def _transfer_pixels(
    pixels: np.ndarray, source_stats: tuple[np.ndarray, np.ndarray], reference_stats: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """Map (N, 3) uint8 RGB pixels through the Reinhard transfer in float CIELAB (pointwise)."""
    (source_mean, source_std), (reference_mean, reference_std) = source_stats, reference_stats
    # A flat source channel has nothing to scale: it just moves to the reference mean.
    gain = np.divide(reference_std, source_std, out=np.zeros(3), where=source_std > 0)
    affine = np.zeros((3, 4))
    affine[np.arange(3), np.arange(3)] = gain
    affine[:, 3] = reference_mean - gain * source_mean
    lab = cv2.cvtColor(pixels.reshape(1, -1, 3).astype(np.float32) * np.float32(1 / 255), cv2.COLOR_RGB2Lab)
    rgb = cv2.cvtColor(cv2.transform(lab, affine), cv2.COLOR_Lab2RGB)
    # OpenCV clips out-of-gamut colours to [0, 1] here, so the "Abs" is a no-op: this is a rounded,
    # saturated conversion to uint8 in one pass.
    return cv2.convertScaleAbs(rgb, alpha=255).reshape(-1, 3)


def reinhard_transfer(source: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Reinhard et al. 2001 colour transfer: give ``source`` the colour statistics of ``reference``.

    source: (h, w, 3) uint8 RGB, the image to recolour. reference: (H, W, 3) uint8 RGB, any size.
    In CIELAB, each channel becomes (x - mean_s) * std_r / std_s + mean_r, with the population mean
    and standard deviation of each whole image (``lab_statistics``); the per-pixel mapping runs in
    float CIELAB. A flat source channel (std 0) takes the reference mean. Colours outside sRGB are
    clipped.
    Returns (h, w, 3) uint8 RGB.
    """
    source = as_rgb(source, "source")
    mapped = _transfer_pixels(source, lab_statistics(source), lab_statistics(as_rgb(reference, "reference")))
    return mapped.reshape(source.shape)


def fill_holes(right: np.ndarray, covered: np.ndarray, background: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Copy ``background`` into the pixels of ``right`` that no warped pixel reached.

    right: (H, W, 3) uint8. covered: (H, W) bool. background: (h, w, 3) uint8, any size, resized to
    the canvas with ``resize_to_canvas``. reference: (h', w', 3) uint8 or None; when given, the
    background is colour transferred to it first, exactly ``reinhard_transfer(background,
    reference)``, but only the hole pixels are mapped (the statistics still describe the whole
    images).
    Returns a new (H, W, 3) uint8 image. ``BackgroundFill`` does the same for several views of
    one sample, resizing the background and computing the statistics once.
    """
    right = as_rgb(right, "right")
    height, width = right.shape[:2]
    return BackgroundFill(background, height, width, reference)(right, covered)


class BackgroundFill:
    """``fill_holes`` with one background and reference for every view of a sample: the canvas
    (height x width) and the colour statistics are made once, on first use, and each canvas pixel
    is colour transferred once, by the first view whose hole it fills (the transfer is pointwise,
    so a pixel's value is the same whichever view maps it)."""

    def __init__(self, background: np.ndarray, height: int, width: int, reference: np.ndarray | None = None) -> None:
        self.canvas = resize_to_canvas(background, height, width)
        self.reference = None if reference is None else as_rgb(reference, "reference")
        self._transferred = np.empty_like(self.canvas)
        self._done = np.zeros(height * width, np.bool_)  # canvas pixels already in _transferred

    @cached_property
    def statistics(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """(the canvas's, the reference's) ``lab_statistics``."""
        assert self.reference is not None
        return lab_statistics(self.canvas), lab_statistics(self.reference)

    def __call__(self, right: np.ndarray, covered: np.ndarray) -> np.ndarray:
        """``right`` (H, W, 3) uint8 with its pixels not ``covered`` ((H, W) bool) filled: a new image."""
        right = as_rgb(right, "right")
        covered = np.asarray(covered)
        if covered.shape != right.shape[:2] or covered.dtype != np.bool_:
            raise ValueError(f"covered must be (H, W) = {right.shape[:2]} bool, got shape {covered.shape} dtype {covered.dtype}")
        if right.shape != self.canvas.shape:
            raise ValueError(f"right must be {self.canvas.shape} like the fill's canvas, got {right.shape}")
        filled = right.copy()
        if self.reference is None:
            cv2.copyTo(self.canvas, (~covered).view(np.uint8), filled)  # ~20x faster than np.copyto(where=)
            return filled
        holes = np.flatnonzero(~covered)
        if holes.size == 0:
            return filled
        new = holes[~self._done[holes]]
        if new.size:
            mapped = _transfer_pixels(_gather_pixels(self.canvas.reshape(-1), new), *self.statistics)
            _scatter_pixels(mapped, new, self._transferred.reshape(-1))
            self._done[new] = True
        _scatter_pixels(_gather_pixels(self._transferred.reshape(-1), holes), holes, filled.reshape(-1))
        return filled


# numpy's fancy indexing of 3-byte pixels goes item by item: these loops take a third less time.
@njit(cache=True, nogil=True)
def _gather_pixels(flat, pixels):
    """(N, 3) uint8: the RGB pixels numbered ``pixels`` (N,) of a flat (H * W * 3,) image."""
    out = np.empty((pixels.size, 3), np.uint8)
    for k in range(pixels.size):
        start = pixels[k] * 3
        out[k, 0], out[k, 1], out[k, 2] = flat[start], flat[start + 1], flat[start + 2]
    return out


@njit(cache=True, nogil=True)
def _scatter_pixels(values, pixels, flat):
    """Write (N, 3) uint8 ``values`` to the RGB pixels numbered ``pixels`` of a flat image."""
    for k in range(pixels.size):
        start = pixels[k] * 3
        flat[start], flat[start + 1], flat[start + 2] = values[k, 0], values[k, 1], values[k, 2]
