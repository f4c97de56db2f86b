"""Test helper: a small mfsgen output folder of synthetic samples, made with the real writer.

Images are smooth random textures; depth is a slanted plane with a nearer rectangle, so samples have
occlusions and holes. Right views and disparities come from the real synthesis core.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mfsgen.common.codecs import (
    DEFAULT_DISPARITY_PRECISION,
    disparity_step,
    encode_exr,
    encode_png,
)
from mfsgen.common.settings import to_dict
from mfsgen.loaders.reader import open_dataset
from mfsgen.shards.index import (
    STATUS_FAILED,
    STATUS_OK,
    member_columns,
    merge,
    rows_to_table,
    write_table,
)
from mfsgen.shards.members import encode_sample, view_columns
from mfsgen.shards.step import EncodeSettings
from mfsgen.shards.writer import ShardWriter
from mfsgen.synthesis.mfs import SynthesisSettings, synthesize

# Small disparities suit the small test images (the paper's 50-225 px would exceed their width).
TEST_SETTINGS = {"max_disparity": [4.0, 12.0]}


@dataclass
class BuiltOutput:
    """The folder, the disparity precision and, per input index of a successful sample, the arrays
    written (disparity before rounding)."""

    root: Path
    disparity_precision: str = DEFAULT_DISPARITY_PRECISION
    samples: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def tolerance(self) -> float:
        """Largest error, px, of a stored disparity against `samples` (`disparity_tolerance`)."""
        return disparity_tolerance({"encode": {"disparity_precision": self.disparity_precision}})


def texture(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 smooth random texture; size is (W, H)."""
    width, height = size
    coarse = rng.integers(0, 256, (max(height // 6, 2), max(width // 6, 2), 3), dtype=np.uint8)
    return cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)


def inverse_depth(rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 relative inverse depth: a slanted plane and a nearer rectangle."""
    width, height = size
    y = np.linspace(0.2, 0.5, height, dtype=np.float32)[:, None]
    depth = np.repeat(y, width, axis=1)
    top, left = int(rng.integers(0, height // 2)), int(rng.integers(0, width // 2))
    depth[top : top + height // 3, left : left + width // 3] = 1.0
    return depth


def disparity_tolerance(provenance: dict[str, Any]) -> float:
    """Largest error, px, of a stored disparity: half the grid step of the precision the sample's
    provenance records (0 for ``exact``)."""
    step = disparity_step(provenance["encode"]["disparity_precision"])
    return 0.0 if step is None else step / 2


def build_output(
    root: Path,
    n: int = 6,
    *,
    samples_per_shard: int = 2,
    size: tuple[int, int] = (96, 64),
    failed: Sequence[int] = (),
    datasets: Sequence[str] = ("coco", "ade20k"),
    depth_cache: bool = True,
    settings: dict[str, Any] | None = None,
    images: Sequence[np.ndarray] | None = None,
    depth_blur: float = 0.0,
    seed: int = 0,
    disparity_precision: str = DEFAULT_DISPARITY_PRECISION,
    confidence: bool = False,
) -> BuiltOutput:
    """Write `n` inputs to `root` (shards, shard indexes, index.parquet, depth cache).

    size: (W, H) of every sample. failed: input indices recorded as failures (no members).
    datasets: cycled over the inputs as their `dataset` column. settings: synthesis settings over
    `TEST_SETTINGS`. images: (H, W, 3) uint8 left images, cycled, instead of random textures.
    depth_blur: σ (px) of a Gaussian blur of the depth edges, as mono networks blur them.
    disparity_precision: the encode step's; recorded in each provenance as the runner does.
    `samples` keep the disparity before rounding (compare within `disparity_tolerance`).
    confidence: also write conf.png, the depth min-max normalised (kept as ``confidence``).
    """
    root = Path(root)
    encode = EncodeSettings(disparity_precision=disparity_precision)
    settings = SynthesisSettings.from_dict({**TEST_SETTINGS, **(settings or {})}).to_dict()
    rng = np.random.default_rng(seed)
    if images is None:
        images = [texture(rng, size) for _ in range(n)]
    images = [images[i % len(images)] for i in range(n)]
    for image in images:
        if image.shape != (size[1], size[0], 3) or image.dtype != np.uint8:
            raise ValueError(f"images must be {(size[1], size[0], 3)} uint8, got {image.shape} {image.dtype}")
    built = BuiltOutput(root, disparity_precision)
    shard_tables = []
    for shard in range((n + samples_per_shard - 1) // samples_per_shard):
        tar = f"shards/{shard:06d}.tar"
        rows = []
        with ShardWriter(root / tar) as writer:
            for i in range(shard * samples_per_shard, min((shard + 1) * samples_per_shard, n)):
                key = f"{i:09d}"
                row: dict[str, Any] = {
                    "index": i,
                    "key": key,
                    "shard": shard,
                    "source": f"img_{i}.png",
                    "root": "/data",
                    "dataset": datasets[i % len(datasets)],
                    "orig_width": size[0],
                    "orig_height": size[1],
                    "seed": seed * 1000 + i,
                    "name": "test",
                }
                if i in failed:
                    rows.append(
                        {**row, "status": STATUS_FAILED, "error": "decode: not an image", "error_code": "decode.not_an_image"}
                    )
                    continue
                depth = inverse_depth(rng, size)
                if depth_blur > 0:
                    depth = cv2.GaussianBlur(depth, (0, 0), depth_blur)
                background = images[(i + 1) % n]
                result = synthesize(images[i], depth, background, rng=row["seed"], **settings)
                provenance = {"settings": settings, "seed": row["seed"], "source": row["source"], "encode": to_dict(encode)}
                optional = {"conf.png": (depth - depth.min()) / (depth.max() - depth.min())} if confidence else {}
                if result.views:  # synthesis.views: the right view's own disparity too, as the encode step adds
                    optional["disp_right.exr"] = result.right_disparity
                members = encode_sample(
                    images[i], result.right, result.disparity, result.covered, provenance,
                    png_level=encode.png_level, png_encoder=encode.png_encoder, disparity_precision=encode.disparity_precision,
                    optional=optional or None, views=result.views,
                )  # fmt: skip
                locations = writer.add(key, members)
                if depth_cache:
                    digest = hashlib.sha256(encode_png(images[i])).hexdigest()
                    cache = f"depth_cache/{digest[:2]}/{digest}.exr"
                    (root / cache).parent.mkdir(parents=True, exist_ok=True)
                    (root / cache).write_bytes(encode_exr(depth))
                    row["depth_cache"] = cache
                rows.append(
                    {
                        **row,
                        **member_columns(locations),
                        **result.stats,
                        **view_columns(result.views),
                        "status": STATUS_OK,
                        "tar": tar,
                        "width": size[0],
                        "height": size[1],
                        "background": f"img_{(i + 1) % n}.png",
                        "model": "test",
                    }
                )
                built.samples[i] = {
                    "left": images[i],
                    "right": result.right,
                    "disparity": result.disparity,
                    "covered": result.covered,
                    "depth": depth,
                    **({"confidence": optional["conf.png"]} if confidence else {}),
                }
        path = root / f"shards/{shard:06d}.parquet"
        write_table(rows_to_table(rows), path)
        shard_tables.append(path)
        # the resume marker, as the runner writes it last (what `mfsgen verify` checks of it)
        stats = {"shard": shard, "tar_bytes": (root / tar).stat().st_size}
        (root / f"shards/{shard:06d}_stats.json").write_text(json.dumps(stats))
    merge(shard_tables, root / "index.parquet")
    return built


def exact_pair(
    rng: np.random.Generator, size: tuple[int, int] = (96, 64), disparities: tuple[int, int] = (3, 7)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sample with an exact integer disparity: ``right[y, x - d] == left[y, x]`` wherever x - d ≥ 0.

    size: (W, H). The right view is a smooth texture; the disparity is `disparities[0]` with a
    nearer rectangle at `disparities[1]`; each left pixel copies the right pixel d columns to its
    left (pixels whose x - d falls outside the image copy the right view's first column).
    Returns (left, right (H, W, 3) uint8, disparity (H, W) float32 px).
    """
    width, height = size
    right = texture(rng, size)
    disparity = np.full((height, width), disparities[0], np.float32)
    top, left = int(rng.integers(0, height // 2)), int(rng.integers(width // 4, width // 2))
    disparity[top : top + height // 2, left : left + width // 3] = disparities[1]
    source = np.maximum(np.arange(width)[None, :] - disparity.astype(np.int64), 0)
    return right[np.arange(height)[:, None], source], right, disparity


def write_pairs(
    root: Path,
    pairs: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    samples_per_shard: int = 2,
    optional: Sequence[dict[str, np.ndarray]] | None = None,
) -> Path:
    """An output folder holding the given (left, right, disparity) samples, all covered, with
    optional members by field per sample (``occ.png``, ``disp_right.exr``)."""
    root = Path(root)
    shard_tables = []
    for shard in range((len(pairs) + samples_per_shard - 1) // samples_per_shard):
        tar, rows = f"shards/{shard:06d}.tar", []
        with ShardWriter(root / tar) as writer:
            for i in range(shard * samples_per_shard, min((shard + 1) * samples_per_shard, len(pairs))):
                left, right, disparity = pairs[i]
                key = f"{i:09d}"
                covered = np.ones(disparity.shape, bool)
                extras = optional[i] if optional is not None else None
                locations = writer.add(key, encode_sample(left, right, disparity, covered, {"seed": i}, optional=extras))
                rows.append(
                    {
                        "index": i,
                        "key": key,
                        "shard": shard,
                        "source": f"pair_{i}.png",
                        "dataset": "pairs",
                        "status": STATUS_OK,
                        "tar": tar,
                        "width": disparity.shape[1],
                        "height": disparity.shape[0],
                        **member_columns(locations),
                    }
                )
        path = root / f"shards/{shard:06d}.parquet"
        write_table(rows_to_table(rows), path)
        shard_tables.append(path)
    merge(shard_tables, root / "index.parquet")
    return root


def with_json_members(out: Path, dest: Path, change: Callable[[bytes], bytes]) -> None:
    """A copy ``dest`` of output folder ``out`` whose samples of shard 0 have their json member's
    bytes ``change``d, the index, shard 0's parquet and stats rewritten to match (an edited folder
    handed over)."""
    shutil.copytree(out, dest)
    dataset, rows = open_dataset(dest, status=None), []
    with ShardWriter(str(dest / "shards" / "000000.tar")) as writer:
        for i, row in enumerate(dataset.index.to_pylist()):
            if row["shard"] == 0 and row["tar"]:
                members = dataset.read_members(i, dataset.stored(i))
                row |= member_columns(writer.add(row["key"], {**members, "json": change(members["json"])}))
            rows.append(row)
    write_table(rows_to_table(rows), str(dest / "index.parquet"))
    write_table(rows_to_table([row for row in rows if row["shard"] == 0]), str(dest / "shards" / "000000.parquet"))
    stats = json.loads((dest / "shards" / "000000_stats.json").read_text())
    stats["tar_bytes"] = (dest / "shards" / "000000.tar").stat().st_size
    (dest / "shards" / "000000_stats.json").write_text(json.dumps(stats))
