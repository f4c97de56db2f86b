"""``crestereo``: the CREStereo dataset's layout (docs/loader.md).

``<group>/<name>_left.jpg``, ``_right.jpg``, ``_left.disp.png`` and ``_right.disp.png``, the
disparities as 16-bit PNG holding round(32 d), 0 = none. Read by CREStereo's own
``CREStereoDataset`` (megvii-research/CREStereo dataset.py: ``glob(root/**/*_left.jpg)``, the other
paths from the name's prefix, both disparities / 32), unimatch's (``data_dir/*/*_left.jpg``, the
three lists sorted) and OpenStereo's (a split list, ``openstereo_train.txt``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import cv2
import numpy as np

from mfsgen.loaders.exports.base import RIGHT_DISPARITY_FIELD, Decoded, ExportFormat, disparity_png
from mfsgen.shards.members import Member
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, warp_with_zbuffer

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


def right_disparity(left: np.ndarray, disparity: np.ndarray, discontinuity: float) -> np.ndarray:
    """The right view's disparity implied by the left view's: the left pixels forward-warped to
    x - d by the synthesis warp (`warp_with_zbuffer`: one surface across steps up to
    `discontinuity` px, the nearest surface wins), NaN where no left pixel lands.

    left: (H, W, 3) uint8; disparity: (H, W) float32, pixels, NaN = none. For the warping methods
    (mfs, affine, superpixels) this is the warp's own right-view disparity, the ``disp_right.exr``
    member, up to the stored disparity's rounding; returns (H, W) float32, pixels.
    """
    warped = warp_with_zbuffer(left, disparity, discontinuity=discontinuity)
    return np.where(warped.covered, warped.right_disparity, np.nan).astype(np.float32)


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

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        """Without the ``disp_right.exr`` member, ``*_right.disp.png`` is computed (`right_disparity`):
        CREStereo's own loader reads it for every sample (its left-right flip swaps the two)."""
        return {} if RIGHT_DISPARITY_FIELD in fields else {"computed_right": self.slots[RIGHT_DISPARITY_FIELD]}

    def notes(self, fields: Sequence[str], root: str) -> list[str]:
        computed = (
            f"*_right.disp.png computed from the left disparity by the synthesis warp, as {root} has no {RIGHT_DISPARITY_FIELD}; "
            f"rerun its pipeline with encode.optional_members: [{RIGHT_DISPARITY_FIELD}] to export the stored one"
        )
        return super().notes(fields, root) + ([] if RIGHT_DISPARITY_FIELD in fields else [computed])

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        if "computed_right" not in paths:
            return {}
        settings = decoded["json"].get("settings", {})
        right = right_disparity(decoded["left.png"], disparity, float(settings.get("discontinuity", DEFAULT_DISCONTINUITY)))
        return {paths["computed_right"]: self.encode_disparity(right)[0]}

    def encode_view(self, entry: Member, data: bytes, decoded: Decoded) -> bytes:
        """The views as JPEG; masks and confidence keep the shards' PNG bytes."""
        return jpeg(decoded[entry.field]) if entry.field in ("left.png", "right.png") else data

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return disparity_png(disparity, CRESTEREO_SCALE)
