"""Predicted disparity maps on disk: PFM, 16-bit PNG (value / 256, KITTI's format), NPY, EXR.

A 0 in a PNG (KITTI's format: "0 = no estimate") is read as NaN; other formats keep their
values (Middlebury marks unknown disparities ``+inf``). What a protocol does with missing pixels
is :mod:`mfsgen.evaluation.protocol`'s business.

A prediction is matched to a benchmark image by name: ``PRED/<name>.<ext>`` (``000003_10.png``,
``Motorcycle.pfm``) or, as Middlebury submissions are laid out, ``PRED/<name>/disp0*.<ext>``
(``Motorcycle/disp0MyMethod.pfm``). Exactly one candidate must exist.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mfsgen.common.codecs import decode_exr
from mfsgen.common.confined import open_regular
from mfsgen.common.npy import read_npy_map, read_pfm_map
from mfsgen.common.opencv_log import quiet_opencv

EXTENSIONS = (".pfm", ".png", ".npy", ".exr")


class PredictionError(ValueError):
    """A prediction that is missing, ambiguous or unreadable; names the file."""


def _read(path: Path) -> bytes:
    with open_regular(path) as handle:  # a FIFO is refused (NotAFileError), not waited on
        return handle.read()


def read_prediction(path: Path) -> np.ndarray:
    """A disparity file -> (H, W) float32 pixels (PNG 0 -> NaN). The format follows the extension."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".pfm":
            return read_pfm_map(path)
        if suffix == ".exr":
            return decode_exr(_read(path))
        if suffix == ".npy":  # the header checked before anything is allocated (mfsgen.common.npy)
            return read_npy_map(path).astype(np.float32)
        if suffix == ".png":
            data = _read(path)
            with quiet_opencv:  # the error below says what is wrong, not OpenCV's log lines
                raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
            if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
                what = "unreadable" if raw is None else f"{raw.dtype} with shape {raw.shape}"
                raise ValueError(f"a PNG prediction is single-channel uint16 (disparity x 256), got {what}")
            return np.where(raw == 0, np.float32(np.nan), raw.astype(np.float32) / 256.0)
    except (ValueError, OSError) as error:
        raise PredictionError(f"{path}: {error}") from None
    raise PredictionError(f"{path}: unsupported prediction format; use one of {', '.join(EXTENSIONS)}")


def find_prediction(folder: Path, name: str) -> Path:
    """The one prediction file for image ``name`` in ``folder``; PredictionError otherwise."""
    candidates = [folder / f"{name}{ext}" for ext in EXTENSIONS if (folder / f"{name}{ext}").is_file()]
    if (folder / name).is_dir():
        found = sorted(p for p in (folder / name).glob("disp0*") if p.suffix.lower() in EXTENSIONS)
        # MiddEval3's SDK: a method's sparse map disp0<Method>_s.pfm beside its dense one, scored apart
        candidates += [p for p in found if not (p.stem.endswith("_s") and p.with_stem(p.stem[:-2]) in found)]
    if not candidates:
        raise PredictionError(f"no prediction for {name!r} in {folder}: expected {name}.pfm/.png/.npy/.exr or {name}/disp0*.pfm")
    if len(candidates) > 1:
        raise PredictionError(f"several predictions for {name!r}: {', '.join(str(p) for p in candidates)}")
    return candidates[0]
