"""Precomputed depth maps: one file per image (ground truth or another tool's output)."""

from __future__ import annotations

import os
import string
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mfsgen.common.codecs import decode_exr
from mfsgen.common.npy import read_npy_map, read_npz_map, read_pfm_map
from mfsgen.common.opencv_log import quiet_opencv
from mfsgen.common.steps import InputRecord
from mfsgen.depth.kinds import DEPTH_KINDS, DepthKind
from mfsgen.depth.spec import _choice
from mfsgen.onnx.sizes import interpolation

PATTERN_FIELDS = ("stem", "name", "relpath")


PRECOMPUTED_SUFFIXES = (".npy", ".npz", ".png", ".exr", ".pfm")


def resolve_pattern(pattern: str, source_path: str | os.PathLike[str], root: str | os.PathLike[str]) -> Path:
    """The depth file for one image.

    pattern placeholders: ``{stem}`` (file name without suffix), ``{name}`` (file name),
    ``{relpath}`` (path relative to ``root`` without suffix). A relative result is taken relative
    to ``root``. source_path: the image, absolute or relative to ``root``.
    """
    fields = [f for _, f, _, _ in string.Formatter().parse(pattern) if f is not None]
    bad = [f for f in fields if f not in PATTERN_FIELDS]
    if bad:
        raise ValueError(
            f"depth pattern {pattern!r} has unknown placeholders {bad}; use " + ", ".join("{" + f + "}" for f in PATTERN_FIELDS)
        )
    source, root = Path(source_path), Path(root)
    if source.is_absolute():
        try:
            relative = source.relative_to(root)
        except ValueError:
            raise ValueError(f"image {source} is not inside its input root {root}") from None
    else:
        relative = source
    resolved = Path(pattern.format(stem=source.stem, name=source.name, relpath=relative.with_suffix("").as_posix()))
    return resolved if resolved.is_absolute() else root / resolved


def first_file_problem(pattern: str, inputs: Sequence[InputRecord], probes: int = 5) -> str | None:
    """What to say when ``pattern`` gives no existing file for the first ``probes`` inputs that
    were listed (a pattern relative to the wrong folder fails every image as depth.missing, found
    only after the first shard), or when the first file it gives is not a map `read_depth_file`
    reads (an 8-bit PNG fails every image as depth.unreadable); None when that file reads, or
    none is listed."""
    listed = [item for item in inputs if not item.error_code][:probes]
    paths = [resolve_pattern(pattern, item.path, item.root) for item in listed]
    found = next(((item, path) for item, path in zip(listed, paths, strict=True) if path.is_file()), None)
    if found is not None:
        try:
            read_depth_file(found[1])
        except (OSError, ValueError) as error:
            return f"the map of {found[0].source}, {found[1]}, is unreadable (the run would fail it as depth.unreadable): {error}"
        return None
    if not paths:
        return None
    first = listed[0]
    relative = "" if Path(pattern).is_absolute() else f" (a relative pattern starts at the input's root, {first.root})"
    return (
        f"{pattern!r} gives none of the first {len(paths)} images a file: {first.source} would read {paths[0]}, "
        f"which does not exist{relative}"
    )


def one_file_problem(pattern: str, inputs: Sequence[InputRecord], probes: int = 5) -> str | None:
    """What to say when ``pattern`` gives the first ``probes`` inputs listed (two at least) one and
    the same file (a pattern without a placeholder): the run would fail every image that shares
    it as depth.ambiguous, found only once its shards are made; else None."""
    listed = [item for item in inputs if not item.error_code][:probes]
    paths = {resolve_pattern(pattern, item.path, item.root) for item in listed}
    if len(listed) < 2 or len(paths) != 1:
        return None
    placeholders = ", ".join("{" + field + "}" for field in PATTERN_FIELDS)
    return (
        f"{pattern!r} gives each of the first {len(listed)} images the same file, {paths.pop()} (one map cannot be "
        f"the depth of them all: the run would fail them as depth.ambiguous): name each image's map with {placeholders}"
    )


def read_depth_file(path: str | os.PathLike[str]) -> np.ndarray:
    """A depth map file -> (H, W) float32.

    ``.npy``; ``.npz`` (its only array, or one named depth/disparity/inverse_depth/disp);
    16-bit single-channel ``.png``; ``.exr`` (channel Y or the only one); ``.pfm``.
    Raises OSError when the file cannot be read, ValueError when its content is not a depth map.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    # .npy and .npz headers are checked before anything is allocated (mfsgen.common.npy)
    if suffix == ".npy":
        array = read_npy_map(path)
    elif suffix == ".npz":
        array = read_npz_map(path, ("depth", "disparity", "inverse_depth", "disp"))
    elif suffix == ".png":
        with quiet_opencv:  # the error below says what is wrong, not OpenCV's log lines
            png = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if png is None:
            raise ValueError(f"{path.name} is not a readable PNG")
        array = png
        if array.dtype != np.uint16 or array.ndim != 2:
            raise ValueError(f"{path.name} is {array.dtype} with shape {array.shape}; depth PNGs must be 16-bit single-channel")
    elif suffix == ".exr":
        array = decode_exr(path.read_bytes())
    elif suffix == ".pfm":
        array = read_pfm_map(path)
    else:
        raise ValueError(f"unsupported depth file {path.name}; use one of {', '.join(PRECOMPUTED_SUFFIXES)}")
    array = np.asarray(array)
    if array.ndim == 3 and 1 in (array.shape[0], array.shape[-1]):
        array = array.reshape(array.shape[1:] if array.shape[0] == 1 else array.shape[:-1])
    if array.ndim != 2 or array.dtype.kind not in "fiu" or array.size == 0:
        raise ValueError(f"{path.name} holds {array.dtype} of shape {array.shape}; a depth map is a 2-D array of numbers")
    return array.astype(np.float32)


def load_precomputed(
    pattern: str,
    kind: DepthKind,
    source_path: str | os.PathLike[str],
    root: str | os.PathLike[str],
    scale: float = 1.0,
) -> np.ndarray:
    """The precomputed (H, W) float32 map for one image, times ``scale`` (e.g. 1/256 for KITTI
    disparity PNGs), at the map's own resolution; see :func:`match_image_size` for the next step.

    Raises FileNotFoundError naming the resolved path when it is missing.
    """
    _choice(kind, DEPTH_KINDS, "precomputed kind")
    path = resolve_pattern(pattern, source_path, root)
    if not path.is_file():
        raise FileNotFoundError(f"precomputed depth not found: {path}")
    array = read_depth_file(path)
    if kind == "disparity" and path.suffix.lower() == ".png":
        array[array == 0] = np.nan  # a 16-bit disparity PNG's 0 is no value (KITTI's format), not infinitely far
    return array * np.float32(scale) if scale != 1 else array


class InvalidDepthError(ValueError):
    """A precomputed map that holds too few values to be an image's depth (``depth.invalid``)."""


def _invalid(depth: np.ndarray, kind: DepthKind) -> np.ndarray:
    # The same validity rule as disparity.to_inverse_depth, which later fills these pixels.
    invalid = ~np.isfinite(depth)
    if kind in ("depth", "metric_depth"):
        invalid |= depth <= 0
    elif kind == "disparity":
        invalid |= depth < 0
    return invalid


def _same_aspect(size: tuple[int, int], image: tuple[int, int]) -> bool:
    """Whether a map of ``size`` (w, h) has the aspect ratio of an ``image`` (w, h), within 2 %."""
    return abs(size[0] / size[1] - image[0] / image[1]) <= 0.02 * (image[0] / image[1])


def match_image_size(depth: np.ndarray, shape: tuple[int, int], kind: DepthKind, max_holes: float = 1.0) -> np.ndarray:
    """A precomputed map (h, w) -> (H, W) = ``shape``, the (possibly resized) image's size.

    Invalid pixels (non-finite; depth <= 0; disparity < 0) survive as they are: with any present
    the map is resized nearest-neighbour so that they do not bleed into valid ones. Pixel
    disparity is rescaled with the width. Raises ValueError when the aspect ratios differ (the
    map belongs to another image, or is of a photo's pixels before its EXIF rotation),
    InvalidDepthError when more than ``max_holes`` of its pixels are invalid (all of them, at 1.0).
    """
    height, width = shape
    h, w = depth.shape
    if not _same_aspect((w, h), (width, height)):
        # the images step has applied the photo's EXIF orientation: a map of its stored pixels is turned
        turned = (
            "; it does with width and height swapped: a map of the photo before its EXIF rotation? save maps of the "
            "upright image (EXIF orientation applied)"
        )
        raise ValueError(
            f"precomputed depth is {w}x{h}, which does not match the image's aspect ({width}x{height})"
            f"{turned if _same_aspect((h, w), (width, height)) else ''}"
        )
    invalid = _invalid(depth, kind)
    if invalid.all():
        raise InvalidDepthError(f"precomputed depth ({kind}) has no valid pixel")
    if invalid.mean() > max_holes:
        raise InvalidDepthError(
            f"precomputed depth ({kind}) has a value at {100 * (1 - invalid.mean()):.0f} % of its pixels, under the "
            f"{100 * (1 - max_holes):.0f} % of depth.precomputed.max_holes {max_holes}: a sparse map (LiDAR ground truth "
            "such as KITTI's) makes a right view of scattered holes; densify it first (docs/depth.md, Precomputed depth)"
        )
    if (w, h) == (width, height):
        resized = depth
    else:
        method = cv2.INTER_NEAREST if invalid.any() else interpolation((w, h), (width, height))
        resized = cv2.resize(depth, (width, height), interpolation=method)
    if kind == "disparity":
        resized = resized * np.float32(width / w)
    return np.ascontiguousarray(resized, dtype=np.float32)
