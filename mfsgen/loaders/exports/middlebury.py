"""``middlebury`` (MiddEval3 scene folders at full, half and quarter resolution) and
``middlebury2014`` (Middlebury 2014 ``<Scene>-perfect`` folders), disparity as PFM (docs/loader.md)."""

from __future__ import annotations

import io
import math
import zipfile
from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from mfsgen.loaders.exports.base import OCCLUSION_FIELD, Decoded, ExportFormat, pfm, png, stored_or_computed_right
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, left_occlusion

# MiddEval3's resolutions (full, half, quarter: IGEV-Stereo lists its scenes from trainingH), the
# values of mask0nocc.png, and its list of training scenes.
MIDDLEBURY_LEVELS = {"F": 1.0, "H": 0.5, "Q": 0.25}
MIDDLEBURY_NONOCCLUDED, MIDDLEBURY_OCCLUDED = 255, 128
MIDDLEBURY_SCENES = "official_train.txt"
# torchvision's Middlebury2014Stereo refuses a train/ folder none of whose entries starts with a
# Middlebury 2014 training scene name, and unimatch's Middlebury2014 takes every entry of that
# folder for a scene except ``*.zip`` (the archives Middlebury publishes beside the scenes): the
# note is a zip archive with such a name, so that both read the folder (docs/loader.md).
MIDDLEBURY2014_NOTE = "train/Adirondack-is-not-here.mfsgen.zip"
_NOTE_TEXT = (
    "torchvision's Middlebury2014Stereo refuses a train/ folder none of whose entries starts with one of\n"
    "Middlebury 2014's training scene names; this archive's name is such an entry (a zip, so that\n"
    "unimatch's Middlebury2014, which skips *.zip, does not take it for a scene). The scenes here are\n"
    "mfsgen samples, one <key>-perfect folder each (docs/loader.md, Export).\n"
)


def middlebury_ndisp(disparity: np.ndarray) -> int:
    """Middlebury's ``ndisp`` for a synthetic pair: above every finite disparity (pixels)."""
    finite = disparity[np.isfinite(disparity)]
    return math.floor(float(finite.max()) if finite.size else 0.0) + 1


def middlebury_calib(disparity: np.ndarray) -> str:
    """Middlebury ``calib.txt`` for a synthetic pair: exact size and disparity range, nominal camera.

    disparity: (H, W) float, pixels (inf = none). mfsgen disparities have no metric meaning, so
    the camera is a nominal pinhole (focal length W px, principal point at the centre, identical
    for both views, doffs 0, baseline 1: depth comes out in baseline units). ndisp bounds the
    range: every finite disparity is below it.
    """
    height, width = disparity.shape
    finite = disparity[np.isfinite(disparity)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    camera = f"[{width:.3f} 0 {width / 2:.3f}; 0 {width:.3f} {height / 2:.3f}; 0 0 1]"
    return (
        f"cam0={camera}\ncam1={camera}\ndoffs=0\nbaseline=1\nwidth={width}\nheight={height}\n"
        f"ndisp={middlebury_ndisp(disparity)}\nisint=0\nvmin={low:.6f}\nvmax={high:.6f}\n"
    )


def _nocc(disparity: np.ndarray, right: np.ndarray, factor: float, decoded: Decoded) -> np.ndarray:
    """MiddEval3's mask0nocc.png values for a level's disparity (H, W) float32 px, NaN = none, at
    ``factor`` of full resolution, with the right view's ``right`` at that level: 255
    non-occluded, 128 occluded, 0 no ground truth. Occluded: ``occ.png`` resampled nearest, or
    without it (a synthesised left view, an output without the member) the rule ``occ.png`` was
    made by, `left_occlusion`, applied to the exported pair, its discontinuity scaled to the level."""
    if OCCLUSION_FIELD in decoded.members:
        occluded = cv2.resize(decoded[OCCLUSION_FIELD].view(np.uint8), disparity.shape[::-1], interpolation=cv2.INTER_NEAREST)
        occluded = occluded.astype(bool)
    else:
        occluded = left_occlusion(disparity, right, np.isfinite(right), DEFAULT_DISCONTINUITY * factor)
    nocc = np.where(occluded, MIDDLEBURY_OCCLUDED, MIDDLEBURY_NONOCCLUDED).astype(np.uint8)
    nocc[~np.isfinite(disparity)] = 0
    return nocc


def _zip(name: str, text: str) -> bytes:
    """A zip archive of one text file, the same bytes on every run (a fixed date)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), text)
    return buffer.getvalue()


class _Middlebury(ExportFormat):
    """Middlebury's scene folders: PFM with inf where there is no ground truth, calib.txt."""

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return pfm(disparity, np.inf), 0

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        return {paths[prefix + "calib"]: middlebury_calib(disparity).encode()}


class MiddEval3(_Middlebury):
    name = "middlebury"
    description = "MiddEval3 trainingF/H/Q scenes, PFM disparity"
    levels = MIDDLEBURY_LEVELS
    # disp1GT.pfm and mask1nocc.png are MiddEval3's right-view ground truth (its GT1 archives):
    # STTR's Middlebury2014Dataset (dataset/middlebury.py) and StereoAnywhere's MiddleburyDataset
    # open both for every training scene.
    slots = {
        "left.png": "training{level}/{key}/im0.png",
        "right.png": "training{level}/{key}/im1.png",
        "disp.exr": "training{level}/{key}/disp0GT.pfm",
        "disp_right.exr": "training{level}/{key}/disp1GT.pfm",
        "mask.png": "training{level}/{key}/mask1covered.png",
        "conf.png": "training{level}/{key}/conf0.png",
    }
    openstereo = {
        f"openstereo_train_{level}.txt": (f"{prefix}left.png", f"{prefix}right.png", f"{prefix}disp.exr")
        for level, prefix in (("F", ""), ("H", "H:"), ("Q", "Q:"))
    }

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        return {
            "nocc": "training{level}/{key}/mask0nocc.png",
            "nocc_right": "training{level}/{key}/mask1nocc.png",
            "calib": "training{level}/{key}/calib.txt",
        }

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        """`_Middlebury`'s files, ``mask0nocc.png`` (`_nocc`) and ``mask1nocc.png``: 255 where the
        right view has a disparity, 0 where it has none. A right pixel with a disparity is the
        nearest surface the warp carried there from a left pixel, one the left view sees: none is
        occluded (128)."""
        factor = self.levels[prefix.removesuffix(":") or "F"]
        right = stored_or_computed_right(decoded, factor)
        nocc_right = np.where(np.isfinite(right), MIDDLEBURY_NONOCCLUDED, 0).astype(np.uint8)
        return super().derived_files(prefix, paths, decoded, disparity) | {
            paths[prefix + "nocc"]: png(_nocc(disparity, right, factor, decoded)),
            paths[prefix + "nocc_right"]: png(nocc_right),
        }

    def folder_files(self, samples: Sequence[tuple[str, int]], fields: Sequence[str]) -> dict[str, bytes]:
        # MiddEval3 lists its training scenes; RAFT-Stereo's loader keeps only the scenes listed.
        scenes = "".join(f"{key}\n" for key, _ in samples).encode()
        return super().folder_files(samples, fields) | {MIDDLEBURY_SCENES: scenes}


class Middlebury2014(_Middlebury):
    name = "middlebury2014"
    description = "Middlebury 2014 <Scene>-perfect folders (torchvision, unimatch)"
    slots = {
        "left.png": "train/{key}-perfect/im0.png",
        "right.png": "train/{key}-perfect/im1.png",
        "disp.exr": "train/{key}-perfect/disp0.pfm",
        "disp_right.exr": "train/{key}-perfect/disp1.pfm",
        "mask.png": "train/{key}-perfect/mask1covered.png",
        "conf.png": "train/{key}-perfect/conf0.png",
    }
    # unimatch's Middlebury2014 reads each scene with im1.png, im1E.png and im1L.png (the other
    # exposure and lighting): one rendering, hard-linked.
    linked = {
        "im1E": ("train/{key}-perfect/im1E.png", "right.png"),
        "im1L": ("train/{key}-perfect/im1L.png", "right.png"),
    }

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        return {"calib": "train/{key}-perfect/calib.txt"}

    def folder_files(self, samples: Sequence[tuple[str, int]], fields: Sequence[str]) -> dict[str, bytes]:
        return super().folder_files(samples, fields) | {MIDDLEBURY2014_NOTE: _zip("README.txt", _NOTE_TEXT)}
