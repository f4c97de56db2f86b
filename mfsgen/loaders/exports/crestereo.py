"""``crestereo``: the CREStereo dataset's layout (docs/loader.md).

``<group>/<name>_left.jpg``, ``_right.jpg``, ``_left.disp.png`` and ``_right.disp.png``, the
disparities as 16-bit PNG holding round(32 d), 0 = none. Read by CREStereo's own
``CREStereoDataset`` (megvii-research/CREStereo dataset.py: ``glob(root/**/*_left.jpg)``, the other
paths from the name's prefix, both disparities / 32), unimatch's (``data_dir/*/*_left.jpg``, the
three lists sorted) and OpenStereo's (a split list, ``openstereo_train.txt``).
"""

from __future__ import annotations

import numpy as np

from mfsgen.loaders.exports.base import ExportFormat, disparity_png

# CREStereo's disparity PNGs hold round(32 d): 1/64 px precision, at most 65535 / 32 = 2047.97 px.
CRESTEREO_SCALE = 32.0


class CREStereo(ExportFormat):
    name = "crestereo"
    description = "CREStereo dataset folders (*_left.jpg, *_left.disp.png x32); OpenStereo split list"
    # One folder per shard: unimatch globs data_dir/*/*_left.jpg, one level down.
    slots = {
        "left.png": "{shard}/{key}_left.jpg",
        "right.png": "{shard}/{key}_right.jpg",
        "disp.exr": "{shard}/{key}_left.disp.png",
        "disp_right.exr": "{shard}/{key}_right.disp.png",
        "mask.png": "{shard}/{key}_right.covered.png",
        "occ.png": "{shard}/{key}_left.occ.png",
        "conf.png": "{shard}/{key}_left.conf.png",
    }
    openstereo = {"openstereo_train.txt": ("left.png", "right.png", "disp.exr")}
    jpeg_views = True  # its loaders glob *.jpg
    synthesised_left_note = (
        "the left view is a synthesised one: its filled pixels have no ground truth, stored as 0, which CREStereo's "
        "and unimatch's loaders drop but IGEV++'s, BridgeDepth's and OpenStereo's CREStereo datasets train on as a "
        "target of 0 px; give those the sceneflow export (docs/loader.md, crestereo)"
    )

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return disparity_png(disparity, CRESTEREO_SCALE)
