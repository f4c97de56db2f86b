"""``sceneflow``: FlyingThings3D's folders, both passes, disparity as PFM (docs/loader.md)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mfsgen.loaders.exports.base import ExportFormat, pfm

# FlyingThings3D's TRAIN/<letter>/<sequence>/<view>/<frame>: loaders glob
# frames_{clean,final}pass/TRAIN/*/*/left/*.png and derive the other paths by replacing words.
_GROUP = "TRAIN/mfsgen/{shard}"
# Scene Flow's disparities are dense: its loaders have no "none" value, only a validity rule,
# d < 512 px (RAFT-Stereo, IGEV-Stereo, OpenStereo) or d below their largest disparity (unimatch,
# PSMNet), under which a 0 is a valid target of 0 px and a NaN fails OpenStereo's check or turns
# a masked loss into NaN. A pixel without ground truth (the fill of a synthesised left view with
# --pair, the right view's pixels no left pixel reaches) holds this: every such rule drops it, and
# so does each pixel a loader's bilinear scale augmentation mixes it into with a weight above
# 5.2e-7, which stays above 512 px.
NO_DISPARITY = 1e9


class SceneFlow(ExportFormat):
    name = "sceneflow"
    description = "FlyingThings3D folders (clean and final pass), PFM disparity"
    slots = {
        "left.png": f"frames_finalpass/{_GROUP}/left/{{key}}.png",
        "right.png": f"frames_finalpass/{_GROUP}/right/{{key}}.png",
        "disp.exr": f"disparity/{_GROUP}/left/{{key}}.pfm",
        "disp_right.exr": f"disparity/{_GROUP}/right/{{key}}.pfm",
        "mask.png": f"coverage/{_GROUP}/right/{{key}}.png",
        "occ.png": f"occlusion/{_GROUP}/left/{{key}}.png",
        "conf.png": f"confidence/{_GROUP}/left/{{key}}.png",
    }
    # The clean pass: the same PNGs as the final pass (there is one rendering), hard-linked.
    linked = {
        "clean:left.png": (f"frames_cleanpass/{_GROUP}/left/{{key}}.png", "left.png"),
        "clean:right.png": (f"frames_cleanpass/{_GROUP}/right/{{key}}.png", "right.png"),
    }
    openstereo = {
        "openstereo_train_cleanpass.txt": ("clean:left.png", "clean:right.png", "disp.exr"),
        "openstereo_train_finalpass.txt": ("left.png", "right.png", "disp.exr"),
    }

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        """Scene Flow's PFM, `NO_DISPARITY` where there is none."""
        return pfm(disparity, NO_DISPARITY), 0

    def choices(self) -> dict[str, Any]:
        """The "none" value: an export that wrote 0 there (mfsgen before it) does not resume into this one."""
        return {"no_disparity": NO_DISPARITY}
