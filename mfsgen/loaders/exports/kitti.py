"""``kitti``: KITTI 2015's ``training/`` folders, disparity as 16-bit PNG × 256 (docs/loader.md)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from mfsgen.loaders.exports.base import (
    CONFIDENCE_FIELD,
    OCCLUSION_FIELD,
    Decoded,
    ExportFormat,
    disparity_png,
    stored_or_computed_right,
)

# KITTI stores round(256 d) in 16 bits with 0 = no ground truth: 255.996 px is the largest value.
KITTI_SCALE = 256.0


def kitti_disparity_png(disparity: np.ndarray) -> tuple[bytes, int]:
    """KITTI's 16-bit disparity PNG (`disparity_png` at scale 256) and the pixels it marked invalid."""
    return disparity_png(disparity, KITTI_SCALE)


class Kitti(ExportFormat):
    name = "kitti"
    description = "KITTI 2015 folders, 16-bit PNG disparity x256"
    # KITTI 2015 names frame 10 of each pair *_10.png; _0 / _2 is the left camera, _1 / _3 the right
    slots = {
        "left.png": "training/image_2/{key}_10.png",
        "right.png": "training/image_3/{key}_10.png",
        "disp.exr": "training/disp_occ_0/{key}_10.png",
        "disp_right.exr": "training/disp_occ_1/{key}_10.png",
        "mask.png": "training/coverage_3/{key}_10.png",
    }
    # KITTI names its files by camera and frame: no place for a confidence map.
    unplaced = {CONFIDENCE_FIELD: "KITTI 2015's layout has no place for a confidence map: conf.png is not exported"}
    openstereo = {"openstereo_train.txt": ("left.png", "right.png", "disp.exr")}

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        """With ``occ.png``, KITTI's non-occluded disparities: ``disp_noc_0`` (the left one with
        occluded pixels 0) and ``disp_noc_1`` (the right one: OpenStereo's ``USE_NOC`` with
        ``RETURN_RIGHT_DISP`` reads it)."""
        if OCCLUSION_FIELD not in fields:
            return {}
        return {f"disp_noc_{n}": f"training/disp_noc_{n}/{{key}}_10.png" for n in (0, 1)}

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return kitti_disparity_png(disparity)

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        if "disp_noc_0" not in paths:
            return {}
        # Every right-view pixel with a disparity is the nearest surface the warp carried there from
        # a left pixel, which the left view sees: the right view's non-occluded disparity is its whole one.
        return {
            paths["disp_noc_0"]: kitti_disparity_png(np.where(decoded[OCCLUSION_FIELD], np.nan, disparity))[0],
            paths["disp_noc_1"]: kitti_disparity_png(stored_or_computed_right(decoded))[0],
        }
