"""Predicted disparity maps on disk: PFM, 16-bit PNG (value / 256, KITTI's format), NPY, EXR.

A 0 in a PNG (KITTI's format: "0 = no estimate") is read as NaN; other formats keep their
values (Middlebury marks unknown disparities ``+inf``). What a protocol does with missing pixels
is :mod:`mfsgen.evaluation.protocol`'s business.

A prediction is matched to a benchmark image by name: ``PRED/<name>.<ext>`` (``000003_10.png``,
``Motorcycle.pfm``) or, as Middlebury submissions are laid out, ``PRED/<name>/disp0*.<ext>``
(``Motorcycle/disp0MyMethod.pfm``). Exactly one candidate must exist.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from numpy.lib import format as npy_format

from mfsgen.common.codecs import decode_exr, decode_pfm
from mfsgen.common.constants import MAX_PIXELS_LIMIT

EXTENSIONS = (".pfm", ".png", ".npy", ".exr")


class PredictionError(ValueError):
    """A prediction that is missing, ambiguous or unreadable; names the file."""


def read_prediction(path: Path) -> np.ndarray:
    """A disparity file -> (H, W) float32 pixels (PNG 0 -> NaN). The format follows the extension."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".pfm":
            return decode_pfm(path.read_bytes())
        if suffix == ".exr":
            return decode_exr(path.read_bytes())
        if suffix == ".npy":
            return read_npy(path)
        if suffix == ".png":
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
                what = "unreadable" if raw is None else f"{raw.dtype} with shape {raw.shape}"
                raise ValueError(f"a PNG prediction is single-channel uint16 (disparity x 256), got {what}")
            return np.where(raw == 0, np.float32(np.nan), raw.astype(np.float32) / 256.0)
    except (ValueError, OSError) as error:
        raise PredictionError(f"{path}: {error}") from None
    raise PredictionError(f"{path}: unsupported prediction format; use one of {', '.join(EXTENSIONS)}")


def _map_shape(shape: tuple[int, ...]) -> tuple[int, int] | None:
    """(H, W) of an array shape that is a map, (H, W), (1, H, W) or (H, W, 1), with a pixel at least; else None."""
    if len(shape) == 3 and 1 in (shape[0], shape[-1]):
        shape = shape[1:] if shape[0] == 1 else shape[:-1]
    return (shape[0], shape[1]) if len(shape) == 2 and min(shape) >= 1 else None


def read_npy(path: Path) -> np.ndarray:
    """An ``.npy`` prediction -> (H, W) float32, its header checked before any pixel is read:
    a real-valued (H, W) map ((1, H, W) and (H, W, 1) too) of at most `MAX_PIXELS_LIMIT` pixels
    whose data the file holds in full, so that a header declaring 90000 x 90000 allocates
    nothing. ValueError (PredictionError from `read_prediction`) otherwise."""
    readers = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}
    with open(path, "rb") as handle:
        version = npy_format.read_magic(handle)
        if version not in readers:
            raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]} (1.0 and 2.0 are read)")
        shape, fortran, dtype = readers[version](handle)
        available = os.fstat(handle.fileno()).st_size - handle.tell()
        if np.issubdtype(dtype, np.complexfloating):
            raise ValueError(f"a prediction is real-valued disparity, got complex {dtype}")
        hw = _map_shape(shape)
        if hw is None or dtype.hasobject or not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
            raise ValueError(f"expected a 2-D real-valued array, got {dtype} with shape {shape}")
        if hw[0] * hw[1] > MAX_PIXELS_LIMIT:
            raise ValueError(f"the header declares {hw[1]}x{hw[0]} pixels, above the {MAX_PIXELS_LIMIT} a map may have")
        needed = hw[0] * hw[1] * dtype.itemsize
        if needed > available:
            raise ValueError(f"truncated: the header declares {shape} {dtype} ({needed} bytes), the file holds {available}")
        array = np.fromfile(handle, dtype=dtype, count=hw[0] * hw[1])
    return array.reshape(hw, order="F" if fortran else "C").astype(np.float32)


def find_prediction(folder: Path, name: str) -> Path:
    """The one prediction file for image ``name`` in ``folder``; PredictionError otherwise."""
    candidates = [folder / f"{name}{ext}" for ext in EXTENSIONS if (folder / f"{name}{ext}").is_file()]
    if (folder / name).is_dir():
        candidates += sorted(p for p in (folder / name).glob("disp0*") if p.suffix.lower() in EXTENSIONS)
    if not candidates:
        raise PredictionError(f"no prediction for {name!r} in {folder}: expected {name}.pfm/.png/.npy/.exr or {name}/disp0*.pfm")
    if len(candidates) > 1:
        raise PredictionError(f"several predictions for {name!r}: {', '.join(str(p) for p in candidates)}")
    return candidates[0]
