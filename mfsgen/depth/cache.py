"""The depth cache: raw model output per image as float32 EXR, content-addressed.

Maps are stored uncompressed: ZIP shrinks a float32 depth map by ~5 % (its low mantissa bits are
noise) and costs ~100 ms per 1280x960 map against ~3 ms, which would make one depth process
writing for a whole device CPU-bound (docs/depth.md, "Depth at scale"). Any compression reads.

The cache folder is a local path or a URL (``s3://bucket/depth``, read and written with the run's
`mfsgen.common.storage.Storage`), so workers on several machines share it; entries are written
atomically (one PUT on object stores).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from mfsgen.common import storage
from mfsgen.common.codecs import decode_exr_with_header, encode_exr, stated_sizes
from mfsgen.common.storage import DEFAULT, Storage

CACHE_VERSION = "mfsgen-depth-cache-1"
# Header attribute of a cached map holding the focal length a model gave (image pixels), as the
# text of the float64 (an EXR float attribute is 32-bit: a cached focal length must equal a fresh one).
FOCAL_ATTRIBUTE = "mfsgen_focal_px"
CACHE_COMPRESSION = "none"
# Bytes an entry may hold beyond its float32 pixels: its header and offset table (a reader's 1 MiB
# for a member's headers, `mfsgen.shards.members.Member.bound`)
_CACHE_OVERHEAD_BOUND = 1 << 20


def cache_bound(height: int, width: int) -> int:
    """The most bytes a cached map of an H x W sample holds (uncompressed float32, the largest a
    run writes; an inpainting cache's RGB view, a PNG, holds fewer): what `mfsgen merge` copies of
    a part's entry at most, and what a run or a reader reads of one."""
    return 4 * height * width + _CACHE_OVERHEAD_BOUND


def cache_key(version: str, model_sha256: str, spec: Mapping[str, Any], image: np.ndarray, extra: bytes = b"") -> str:
    """SHA-256 naming one image's cached map: the cache's version (`CACHE_VERSION` for depth), the
    model file, the bound spec (its ``to_dict()``), the pixels and ``extra`` (the inpainting
    cache's: the view's packed holes)."""
    digest = hashlib.sha256(version.encode())
    digest.update(model_sha256.encode())
    digest.update(json.dumps(spec, sort_keys=True).encode())
    digest.update(repr(image.shape).encode())
    digest.update(np.ascontiguousarray(image).tobytes())
    digest.update(extra)
    return digest.hexdigest()


def cache_path(cache_dir: str | os.PathLike[str], key: str, suffix: str = ".exr") -> str:
    """``cache_dir/ab/<key><suffix>`` (two-character fan-out keeps folders small); the inpainting
    cache keeps its filled views the same way, as ``.png``."""
    if not re.fullmatch(r"[0-9a-f]{64}", key):
        raise ValueError(f"cache keys are 64 hex digits (SHA-256), got {key!r}")
    return storage.join(cache_dir, key[:2], f"{key}{suffix}")


def read_entry(path: str | os.PathLike[str], shape: tuple[int, int] | None, store: Storage = DEFAULT) -> bytes | None:
    """The bytes of cache entry ``path``; None when absent or unreadable, or, for an (H, W)
    ``shape`` map or image, when it holds more bytes than one (`cache_bound`: a sparse file of
    gigabytes under an entry's name is not read whole) or its header states another size (a small
    file may state 16384 x 16384): a cache shared by runs, or an output folder handed over, is
    anyone's files."""
    try:
        data = store.read_bytes(path, None if shape is None else cache_bound(*shape))
    except (OSError, ValueError):  # FileTooLargeError too
        return None
    return data if shape is None or all(size == shape for size in stated_sizes(data)[1]) else None


def load_cached(
    path: str | os.PathLike[str], store: Storage = DEFAULT, shape: tuple[int, int] | None = None
) -> np.ndarray | None:
    """The cached (H, W) float32 map (of ``shape``: `read_entry`), or None when absent or
    unreadable (then it is recomputed)."""
    cached = load_cached_with_focal(path, store, shape)
    return None if cached is None else cached[0]


def load_cached_with_focal(
    path: str | os.PathLike[str], store: Storage = DEFAULT, shape: tuple[int, int] | None = None
) -> tuple[np.ndarray, float | None] | None:
    """(map, focal length in image pixels or None) from the cache (of ``shape``: `read_entry`);
    None when absent or unreadable."""
    data = read_entry(path, shape, store)
    if data is None:
        return None
    try:
        depth, header = decode_exr_with_header(data)
    except ValueError:
        return None
    focal = header.get(FOCAL_ATTRIBUTE)
    return depth, None if focal is None else float(focal)


def store_cached(
    path: str | os.PathLike[str], depth: np.ndarray, focal_px: float | None = None, store: Storage = DEFAULT
) -> None:
    """Write ``depth`` (H, W) as float32 EXR atomically (temporary name, then rename).

    focal_px: the focal length the model gave for this image (image pixels), kept in the header.
    """
    attributes = None if focal_px is None else {FOCAL_ATTRIBUTE: repr(float(focal_px))}
    store.put_bytes(path, encode_exr(depth, CACHE_COMPRESSION, attributes))
