"""``crestereo``: the CREStereo dataset's layout (docs/loader.md).

``<group>/<name>_left.jpg``, ``_right.jpg``, ``_left.disp.png`` and ``_right.disp.png``, the
disparities as 16-bit PNG holding round(32 d), 0 = none. Read by CREStereo's own
``CREStereoDataset`` (megvii-research/CREStereo dataset.py: ``glob(root/**/*_left.jpg)``, the other
paths from the name's prefix, both disparities / 32), unimatch's (``data_dir/*/*_left.jpg``, the
three lists sorted) and OpenStereo's (a split list, ``openstereo_train.txt``).
"""

from __future__ import annotations

import cv2
import numpy as np

from mfsgen.loaders.exports.base import Decoded, ExportFormat, disparity_png
from mfsgen.shards.members import Member

# CREStereo's disparity PNGs hold round(32 d): 1/64 px precision, at most 65535 / 32 = 2047.97 px.
CRESTEREO_SCALE = 32.0
# The views are JPEG, as the layout's loaders glob them: quality 100 without chroma subsampling,
# the closest a JPEG gets to the shards' PNGs (docs/loader.md states the measured difference).
JPEG_QUALITY = 100
_JPEG = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]


def jpeg(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (OpenCV, `JPEG_QUALITY`, 4:4:4)."""
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]), _JPEG)
    if not ok:
        raise ValueError(f"OpenCV could not encode a JPEG of shape {image.shape} {image.dtype}")
    return buffer.tobytes()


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

    def encode_view(self, entry: Member, data: bytes, decoded: Decoded) -> bytes:
        """The views as JPEG; masks and confidence keep the shards' PNG bytes."""
        return jpeg(decoded[entry.field]) if entry.field in ("left.png", "right.png") else data

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return disparity_png(disparity, CRESTEREO_SCALE)
