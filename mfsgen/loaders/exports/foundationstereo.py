"""``foundationstereo``: the layout of NVIDIA's FoundationStereo Dataset (FSD, docs/loader.md).

``<scene>/dataset/data/left/rgb/<frame>.jpg``, ``right/rgb/<frame>.jpg`` and
``left/disparity/<frame>.png``, the disparity as an 8-bit RGB PNG holding round(1000 d) in base
255, read as ``(R·255² + G·255 + B) / 1000`` (FoundationStereo's ``depth_uint8_decoding``). Read by
OpenStereo's and LightStereoX's ``FoundationStereoDataset`` (``glob(root/*/dataset/data/)``, then
``left/rgb/*.jpg``, the other paths by replacing ``left``, ``rgb`` and ``.jpg`` in the whole path;
valid where the disparity is below 512 px) and, through a list of its paths, NVIDIA TAO's stereo
``FSD`` dataset (0 read as none, valid below its ``max_disparity``).
"""

from __future__ import annotations

import numpy as np

from mfsgen.loaders.exports.base import RIGHT_DISPARITY_FIELD, ExportFormat, png

# round(1000 d) as three base-255 digits (R, G, B), each 0..254 so that a code has one spelling:
# 1/1000 px steps (the stored value within 1/2000 px of the disparity).
FSD_SCALE, FSD_BASE = 1000, 255
# The largest code, (254, 254, 254) = 16581.374 px, marks "no ground truth": FSD has no validity
# mask, and its readers take 0 px for a valid disparity (OpenStereo: valid = d < 512) or for none
# (TAO), but both read a disparity above every max_disparity as none. The largest valid one is
# one step below: 16581.373 px.
FSD_NONE = FSD_BASE**3 - 1
FSD_MAX_DISPARITY = (FSD_NONE - 1) / FSD_SCALE


def fsd_disparity_png(disparity: np.ndarray) -> tuple[bytes, int]:
    """FSD's RGB disparity PNG and the number of pixels it marked none that had a finite disparity.

    disparity: (H, W) float, pixels; NaN/inf = no ground truth. Stored as the digits of
    round(1000 d): R = code // 255², G = code // 255 % 255, B = code % 255. A valid disparity below
    1/2000 px is stored as 1/1000 px (TAO reads 0 as none); one above `FSD_MAX_DISPARITY`, or a
    negative one (which no synthesised map has), is marked none (`FSD_NONE`), not clipped, so that
    no training target is silently wrong.
    """
    values = np.asarray(disparity, dtype=np.float64)
    finite = np.isfinite(values)
    scaled = np.rint(np.where(finite, values, 0.0) * FSD_SCALE)
    unstorable = finite & ((scaled >= FSD_NONE) | (values < 0))
    code = np.where(finite & ~unstorable, np.maximum(scaled, 1), FSD_NONE).astype(np.int64)
    digits = np.stack([code // FSD_BASE**2, code // FSD_BASE % FSD_BASE, code % FSD_BASE], axis=-1)
    return png(digits.astype(np.uint8)), int(np.count_nonzero(unstorable))


# One scene folder per shard: the readers glob root/*/dataset/data/, one level down.
_DATA = "{shard}/dataset/data"


class FoundationStereo(ExportFormat):
    name = "foundationstereo"
    description = "FoundationStereo Dataset (FSD) scenes, RGB-coded PNG disparity x1000"
    slots = {
        "left.png": f"{_DATA}/left/rgb/{{key}}.jpg",
        "right.png": f"{_DATA}/right/rgb/{{key}}.jpg",
        "disp.exr": f"{_DATA}/left/disparity/{{key}}.png",
        "mask.png": f"{_DATA}/right/coverage/{{key}}.png",
        "occ.png": f"{_DATA}/left/occlusion/{{key}}.png",
        "conf.png": f"{_DATA}/left/confidence/{{key}}.png",
    }
    # FSD's layout has the left view's disparity only, and its readers read no other.
    unplaced = {RIGHT_DISPARITY_FIELD: "FSD's layout has no right-view disparity: disp_right.exr is not exported"}
    jpeg_views = True  # its readers glob left/rgb/*.jpg

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return fsd_disparity_png(disparity)
