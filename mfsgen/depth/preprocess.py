"""Pre- and post-processing of network inputs and outputs (pure array work)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from mfsgen.depth.kinds import DepthKind, to_inverse_depth
from mfsgen.depth.spec import BoundSpec
from mfsgen.onnx.sizes import Placement, fit_image, interpolation
from mfsgen.onnx.tensors import ModelSpecError, image_batch


class DepthError(ValueError):
    """One image's depth is unusable (non-finite or constant); the pipeline makes it a failure row."""


def make_batch(
    images: Sequence[np.ndarray],
    placements: Sequence[Placement],
    bound: BoundSpec,
) -> np.ndarray:
    """Images of one canvas size -> the network input, normalised, in the graph's layout and dtype.

    Returns (N, 3, H, W) for nchw or (N, H, W, 3) for nhwc.
    """
    fitted = np.stack([fit_image(im, p, bound.size.pad_value) for im, p in zip(images, placements, strict=True)])
    spec = bound.spec
    coding = None if spec.mean is None or spec.std is None else (spec.mean, spec.std)
    return image_batch(fitted, spec.normalisation, spec.layout, bound.input_dtype, spec.channels, coding)


def split_maps(output: np.ndarray, batch: int) -> np.ndarray:
    """A network output -> (N, h, w) float32 maps, one per image of the batch.

    Accepts (h, w) for a batch of 1, (N, h, w), (N, 1, h, w) and (N, h, w, 1).
    """
    array = np.asarray(output)
    if array.ndim == 2 and batch == 1:
        array = array[None]
    elif array.ndim == 4 and array.shape[1] == 1:
        array = array[:, 0]
    elif array.ndim == 4 and array.shape[3] == 1:
        array = array[..., 0]
    if array.ndim != 3 or array.shape[0] != batch:
        raise ModelSpecError(f"model output of shape {np.shape(output)} is not one map per image for a batch of {batch}")
    return array.astype(np.float32, copy=False)


def validate_depth(depth: np.ndarray, source: str = "depth model") -> None:
    """Raise DepthError if ``depth`` (H, W) has NaN or inf, or is constant (no depth ordering)."""
    finite = np.isfinite(depth)
    if not finite.all():
        problem = "NaN" if np.isnan(depth).any() else "inf"
        raise DepthError(f"{source} returned {problem}")
    low, high = float(depth.min()), float(depth.max())
    if high - low <= 1e-6 * max(1.0, abs(low), abs(high)):
        raise DepthError(f"{source} returned a constant map ({low:g})")


def output_to_image(
    raw: np.ndarray,
    placement: Placement,
    image_size: tuple[int, int],
    kind: DepthKind,
) -> np.ndarray:
    """One output map -> (H, W) float32 aligned with the image.

    raw: (h, w) network output; it may be at another resolution than the canvas (the content box
    is scaled accordingly). image_size: (W, H). Returns relative inverse depth; for kind
    ``disparity`` pixel disparity at the image's resolution; for ``metric_depth`` depth in metres
    (resampled as inverse depth like ``depth``, so +inf marks pixels at infinity). Raises
    DepthError for NaN, inf or a constant map.
    """
    out_h, out_w = raw.shape
    canvas_w, canvas_h = placement.canvas
    x0, y0, w, h = placement.box
    sx, sy = out_w / canvas_w, out_h / canvas_h
    left, top = int(round(x0 * sx)), int(round(y0 * sy))
    right, bottom = max(left + 1, int(round((x0 + w) * sx))), max(top + 1, int(round((y0 + h) * sy)))
    content = raw[top:bottom, left:right]
    validate_depth(content)
    if kind in ("depth", "metric_depth"):
        try:
            content = to_inverse_depth(content, "depth")
        except ValueError:
            raise DepthError("depth model returned no positive depth") from None
        validate_depth(content)  # e.g. all but one pixel non-positive: constant after filling
    # Checked at the network's (smaller) resolution: resampling cannot add NaN or flatten a map.
    width, height = image_size
    crop_h, crop_w = content.shape
    resized: np.ndarray = cv2.resize(content, (width, height), interpolation=interpolation((crop_w, crop_h), (width, height)))
    if kind == "disparity":
        resized *= np.float32(width / crop_w)  # pixels of the output map -> image pixels
    elif kind == "metric_depth":
        with np.errstate(divide="ignore"):
            resized = np.reciprocal(resized)  # back to metres; inverse depth 0 -> +inf
    return np.ascontiguousarray(resized, dtype=np.float32)


def focal_to_image(focal_canvas: float, placement: Placement, image_width: int) -> float:
    """A focal length in pixels of the network canvas -> pixels of the image (horizontal scale)."""
    return float(focal_canvas) * image_width / placement.box[2]
