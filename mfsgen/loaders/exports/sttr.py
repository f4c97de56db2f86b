"""``sttr``: FlyingThings3D as STTR reads it, with both views' occlusion masks (docs/loader.md).

STTR's ``SceneFlowFlyingThingsDataset`` (mli0603/stereo-transformer, dataset/scene_flow.py) lists
``frame_finalpass/TRAIN/*/*/left/*`` (``frame``, not Scene Flow's ``frames``), finds the right
view and both PFM disparities by replacing words in the whole path (``left`` by ``right``,
``frame_finalpass`` by ``disparity``, ``.png`` by ``.pfm``), and pairs the i-th image with the
i-th entry of the flat, natsorted folder ``occlusion/TRAIN/left/`` (the right view's mask at
that path with ``left`` replaced by ``right``); every one of those files must exist.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np

from mfsgen.loaders.exports.base import (
    CONFIDENCE_FIELD,
    OCCLUSION_FIELD,
    Decoded,
    stored_or_computed_right,
)
from mfsgen.loaders.exports.sceneflow import SceneFlow
from mfsgen.shards.members import EncodeOptions, member
from mfsgen.synthesis.warp import left_occlusion

_GROUP = "TRAIN/mfsgen/{shard}"
# One flat folder per view: STTR lists occlusion/TRAIN/left/ and pairs its sorted names with the
# sorted images, so the names are the keys (sorted as the shard folders and keys the images sit in).
_OCCLUSION = {"occlusion_left": "occlusion/TRAIN/left/{key}.png", "occlusion_right": "occlusion/TRAIN/right/{key}.png"}


class STTR(SceneFlow):
    """Scene Flow's PFM disparities (its 1e9 where there is none) in STTR's folders: one pass,
    no split lists (STTR lists folders), and the occlusion masks."""

    name = "sttr"
    description = "STTR's FlyingThings3D folders (frame_finalpass, PFM disparities, both views' occlusion masks)"
    slots = {
        "left.png": f"frame_finalpass/{_GROUP}/left/{{key}}.png",
        "right.png": f"frame_finalpass/{_GROUP}/right/{{key}}.png",
        "disp.exr": f"disparity/{_GROUP}/left/{{key}}.pfm",
        "disp_right.exr": f"disparity/{_GROUP}/right/{{key}}.pfm",
        "mask.png": f"coverage/{_GROUP}/right/{{key}}.png",
        CONFIDENCE_FIELD: f"confidence/{_GROUP}/left/{{key}}.png",
    }
    linked: ClassVar[dict[str, tuple[str, str]]] = {}
    openstereo: ClassVar[dict[str, tuple[str, str, str]]] = {}

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        """Both views' occlusion masks, for every sample: STTR opens them for each one."""
        return dict(_OCCLUSION)

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        """The occlusion masks (8-bit, 255 = occluded, as ``occ.png``): the left view's is
        ``occ.png`` when the output has it (the default pair) and otherwise the same rule applied
        to the exported disparities (`left_occlusion`: pixels without a disparity count as
        occluded); the right view's marks the pixels no left pixel reaches, those the right-view
        PFM holds 1e9 for (STTR marks them occluded itself too, as x + d > width)."""
        right = stored_or_computed_right(decoded)
        reached = np.isfinite(right)
        mask = member(OCCLUSION_FIELD)
        if OCCLUSION_FIELD in decoded.members:
            left = decoded.members[OCCLUSION_FIELD]
        else:
            left = mask.encode(left_occlusion(disparity, right, reached), EncodeOptions())
        return {paths["occlusion_left"]: left, paths["occlusion_right"]: mask.encode(~reached, EncodeOptions())}
