"""An export format written outside mfsgen/ (docs/ARCHITECTURE.md, "What a change touches"): one
folder per sample, the views as the shards' PNGs, the disparity as a 16-bit PNG × 64, and a list
of the samples. ``mfsgen export OUT --format tests.loaders.custom_format:PerSampleFolders DEST``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mfsgen.loaders.exports.base import ExportFormat, disparity_png


class PerSampleFolders(ExportFormat):
    name = "per_sample_folders"
    description = "one folder per sample, disparity x64 as 16-bit PNG"
    slots = {"left.png": "{key}/left.png", "right.png": "{key}/right.png", "disp.exr": "{key}/disparity_x64.png"}

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        return disparity_png(disparity, 64.0)

    def folder_files(self, samples: Sequence[tuple[str, int]], fields: Sequence[str]) -> dict[str, bytes]:
        return {"samples.txt": "".join(f"{key}\n" for key, _ in samples).encode()}


class NamedLikeKitti(PerSampleFolders):
    """A format of one's own whose ``name`` a built-in has: its export is no KITTI export."""

    name = "kitti"
