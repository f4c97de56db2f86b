"""Model zoo: known ONNX networks (depth, and inpainting for synthesis' model fill), their
download, verification and cache.

``pull`` downloads with resume (HTTP Range) and retries, checks the SHA-256 against the published
one where there is one, and records the verified digest beside the file
(``<name>.onnx.sha256``, ``sha256sum -c`` format). Every later use goes through
:func:`verified_model_path`, which hashes the file again and refuses it when it no longer matches.
A file that fails its checksum is deleted, never moved into place.

The cache is ``$MFSGEN_CACHE`` or ``~/.cache/mfsgen``; models live in its ``models/`` folder.
"""

from __future__ import annotations

import hashlib
import http.client
import os
import time
import urllib.error
import urllib.request
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

from tqdm import tqdm

from mfsgen import __version__
from mfsgen.common.atomic import atomic_write_bytes, create_new, open_in_place
from mfsgen.common.confined import check_inside, open_regular

CHUNK = 1 << 20
RETRYABLE_HTTP = (429, 500, 502, 503, 504)


class DownloadError(OSError):
    """A download failed (HTTP error, connection lost after every retry)."""


class ModelDigestError(DownloadError):
    """A file's SHA-256 is not the expected one; the file is not used."""


class UnknownModelError(KeyError, ValueError):
    """A name that is not in the zoo (a KeyError for the registry, a ValueError for the user)."""

    def __str__(self) -> str:
        return str(self.args[0])


class ModelNotPulledError(FileNotFoundError):
    """A zoo model is used before ``mfsgen models pull NAME`` downloaded it."""


Task = Literal["depth", "inpaint"]


@dataclass(frozen=True)
class ZooEntry:
    """A downloadable model.

    sha256: the expected digest, None where none could be verified (then the first download's
    digest is recorded and enforced from then on). non_commercial: the weights' licence forbids
    commercial use. spec: the fields of the stage's spec, as a dict: :class:`mfsgen.depth.ModelSpec`
    for ``task`` depth, ``mfsgen.synthesis.inpaint_spec.InpaintSpec`` for inpaint (an image and its
    hole mask in, the filled image out). size_bytes: the file's size where it is known (shown by
    ``models list``), else None.
    """

    name: str
    description: str
    url: str
    sha256: str | None
    licence: str
    non_commercial: bool
    homepage: str
    spec: dict[str, Any]
    size_bytes: int | None = None
    task: Task = "depth"


_RELATIVE = {"output_kind": "inverse_depth"}
_METRIC = {"output_kind": "metric_depth"}
_IMAGENET_518 = {**_RELATIVE, "normalisation": "imagenet", "input": "image", "output": "depth"}
_DYNAMIC_518 = {"policy": "multiple", "short_side": 518, "multiple": 14}
_HF_DA = {**_RELATIVE, "normalisation": "imagenet", "input": "pixel_values", "output": "predicted_depth", "size": _DYNAMIC_518}
_DA_RELEASE = "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v2.0.0/"
_DA1_RELEASE = "https://github.com/fabio-sim/Depth-Anything-ONNX/releases/download/v1.0.0/"
_MIDAS_RELEASE = "https://github.com/isl-org/MiDaS/releases/download/v2_1/"
_MIDAS31_RELEASE = "https://github.com/julienkay/com.doji.midas/releases/download/v1.0.0/"
# The revision of onnx-community/metric3d-vit-small recorded with its digest (its onnx/ folder changed).
_METRIC3D_SMALL_REVISION = "ee63b95d92d2f629b3e019e88f57eea7c1e97d4b"
# Ruicheng/moge-2-vits-normal-onnx at the revision projects pin with this file's digest.
_MOGE2_VITS_REVISION = "e50ffda41565591092adea54c6ac83d6212e1e23"
# MoGe-2's ONNX graph (microsoft/MoGe docs/onnx.md, commit 0744441): `image` 0-1 RGB (ImageNet
# normalisation is inside), a constant `num_tokens` (the ViT grid; its example exports with 1800,
# `infer` defaults to 3600), and `points`, an affine point map whose depth and focal length come
# from a shift-and-focal fit that `infer` does outside the graph (mfsgen.depth.points), times
# `metric_scale`; `mask` marks pixels with no point (sky).
_MOGE2 = {
    "output_kind": "metric_depth",
    "normalisation": "none",
    "input": "image",
    "output": "points",
    "size": _DYNAMIC_518,
    "extra_inputs": {"num_tokens": 1800},
    "points": {"mask": "mask", "scale": "metric_scale"},
}
_METRIC3D_LICENCE = "code BSD-2-Clause; the Hugging Face repository declares cc0-1.0; upstream states no licence for the weights"
# julienkay's exports put the normalisation inside the graph (x - 0.5) / 0.5 on RGB/255: feed RGB/255.
_MIDAS31 = {**_RELATIVE, "normalisation": "none", "input": "input_image", "output": "output_depth"}
# Metric3D's outputs are metric for a camera with this focal length at the network input's scale.
_METRIC3D_CANONICAL_FOCAL = 1000.0
_METRIC3D = {
    **_METRIC,
    "normalisation": "raw255",  # normalised inside the graph: raw 0-255 RGB in
    "input": "pixel_values",
    "output": "predicted_depth",
    "focal_px": _METRIC3D_CANONICAL_FOCAL,
    "size": {"policy": "pad", "size": [1064, 616], "pad_value": [124, 116, 104]},
}

# Every digest was recorded for the same file (same URL, and for Hugging Face the same revision
# where one is pinned) by a project that verifies it on download, or is the Hugging Face LFS object
# id; docs/depth.md says which, per entry. None means no verified digest was found.
ZOO: dict[str, ZooEntry] = {
    e.name: e
    for e in (
        ZooEntry(
            name="midas_v21_small",
            description="MiDaS v2.1 small (EfficientNet-Lite3): fast, coarse",
            url=_MIDAS_RELEASE + "model-small.onnx",
            sha256="2d8c6cb8f415229daf1eb041024208e2608c9f98e17c81cc7c6ecb449c56fd58",
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/isl-org/MiDaS",
            # The official runner feeds RGB/255 only; `mfsgen models inspect` shows what the graph does.
            spec={**_RELATIVE, "normalisation": "none", "size": {"policy": "fixed", "size": [256, 256]}},
            size_bytes=66_764_249,
        ),
        ZooEntry(
            name="midas_v21_large",
            description="MiDaS v2.1 large (ResNeXt-101): the paper's default network",
            url=_MIDAS_RELEASE + "model-f6b98070.onnx",
            sha256=None,
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/isl-org/MiDaS",
            # ImageNet normalisation is baked into this export: feed RGB/255.
            spec={**_RELATIVE, "normalisation": "none", "size": {"policy": "fixed", "size": [384, 384]}},
        ),
        ZooEntry(
            name="midas_v31_swin2_large",
            description="MiDaS v3.1 DPT Swin2-L 384 (julienkay export)",
            url=_MIDAS31_RELEASE + "dpt_swin2_large_384.onnx",
            sha256=None,
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/julienkay/com.doji.midas",
            spec={**_MIDAS31, "size": {"policy": "fixed", "size": [384, 384]}},
        ),
        ZooEntry(
            name="midas_v31_swin2_tiny",
            description="MiDaS v3.1 DPT Swin2-T 256 (julienkay export): small and fast",
            url=_MIDAS31_RELEASE + "dpt_swin2_tiny_256.onnx",
            sha256=None,
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/julienkay/com.doji.midas",
            spec={**_MIDAS31, "size": {"policy": "fixed", "size": [256, 256]}},
        ),
        ZooEntry(
            name="dpt_large",
            description="MiDaS v3.0 DPT large (ViT-L/16 384, julienkay export)",
            url=_MIDAS31_RELEASE + "dpt_large_384.onnx",
            sha256=None,
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/julienkay/com.doji.midas",
            spec={**_MIDAS31, "size": {"policy": "fixed", "size": [384, 384]}},
        ),
        ZooEntry(
            name="dpt_hybrid",
            description="MiDaS v3 DPT hybrid, community export",
            url="https://github.com/parkchamchi/MiDaS/releases/download/22.12.07/dpt_hybrid_384.onnx",
            sha256=None,
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/parkchamchi/MiDaS",
            spec={**_RELATIVE, "normalisation": "half", "size": {"policy": "fixed", "size": [384, 384]}},
        ),
        ZooEntry(
            name="depth_anything_v1_small",
            description="Depth Anything V1 small (ViT-S), any size, one image per call",
            url=_DA1_RELEASE + "depth_anything_vits14.onnx",
            sha256=None,
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            spec={**_IMAGENET_518, "size": _DYNAMIC_518},
        ),
        ZooEntry(
            name="depth_anything_v2_small",
            description="Depth Anything V2 small (ViT-S), dynamic shape",
            url=_DA_RELEASE + "depth_anything_v2_vits_dynamic.onnx",
            sha256="46c4e8eeda3a27f34701831b6a2ec7753d7b38779b215acb5633424703deed8f",
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            # Whether its batch is free is not established (projects using it document [1, 3, H, W]):
            # bind_spec reads it from the graph.
            spec={**_IMAGENET_518, "size": _DYNAMIC_518},
            size_bytes=99_092_268,
        ),
        ZooEntry(
            name="depth_anything_v2_small_static",
            description="Depth Anything V2 small (ViT-S), TorchDynamo export fixed at 518x518",
            url=_DA_RELEASE + "depth_anything_v2_vits.onnx",
            sha256="d2b11a11c1d4a12b47608fa65a17ee9a4c605b55ee1730c8e3b526304f2562be",
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            # Input `l_x_`; the output is not named `depth`: take the first one.
            spec={
                **_RELATIVE,
                "normalisation": "imagenet",
                "input": "l_x_",
                "size": {"policy": "fixed", "size": [518, 518]},
            },
            size_bytes=99_373_606,
        ),
        ZooEntry(
            name="depth_anything_v2_base",
            description="Depth Anything V2 base (ViT-B), dynamic shape",
            url=_DA_RELEASE + "depth_anything_v2_vitb_dynamic.onnx",
            sha256=None,
            licence="CC-BY-NC-4.0",
            non_commercial=True,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            spec={**_IMAGENET_518, "size": _DYNAMIC_518},
        ),
        ZooEntry(
            name="depth_anything_v2_large",
            description="Depth Anything V2 large (ViT-L), dynamic shape",
            url=_DA_RELEASE + "depth_anything_v2_vitl_dynamic.onnx",
            sha256=None,
            licence="CC-BY-NC-4.0",
            non_commercial=True,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            spec={**_IMAGENET_518, "size": _DYNAMIC_518},
        ),
        # The metric files: added after the v2.0.0 tag (3128cb9) to the v2.0.0 release with the
        # relative head's final ReLU (zeros, issue #16); PR #27 (cb548af, merged as 9abf814 on
        # 2024-10-03) put the sigmoid back and asked for a re-release. No tag or release follows
        # v2.0.0 and the maintainer pointed to v2.0.0 for the metric files afterwards (issue #29,
        # 2024-10-23), so the corrected files are v2.0.0's assets; the exporter publishes no digests
        # (the indoor one is the digest projects using its metric output pin). docs/depth.md, Zoo.
        ZooEntry(
            name="depth_anything_v2_small_indoor",
            description="Depth Anything V2 small, metric (Hypersim, up to 20 m)",
            url=_DA_RELEASE + "depth_anything_v2_vits_indoor_dynamic.onnx",
            sha256="2e25a3f332b34d885a1b3059cab471f7916a36099325810821b2d6e0471f74ad",
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            spec={**_IMAGENET_518, **_METRIC, "size": _DYNAMIC_518},
        ),
        ZooEntry(
            name="depth_anything_v2_small_outdoor",
            description="Depth Anything V2 small, metric (Virtual KITTI 2, up to 80 m)",
            url=_DA_RELEASE + "depth_anything_v2_vits_outdoor_dynamic.onnx",
            sha256=None,
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://github.com/fabio-sim/Depth-Anything-ONNX",
            spec={**_IMAGENET_518, **_METRIC, "size": _DYNAMIC_518},
        ),
        ZooEntry(
            name="depth_anything_v2_small_hf",
            description="Depth Anything V2 small (ViT-S), onnx-community export",
            url="https://huggingface.co/onnx-community/depth-anything-v2-small/resolve/main/onnx/model.onnx",
            sha256="afb6a5c28f3b6bf1618c6e43f02073ef9dfdc70e937502d51603e57b0a1df10c",
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://huggingface.co/onnx-community/depth-anything-v2-small",
            spec=_HF_DA,
            size_bytes=99_060_839,
        ),
        ZooEntry(
            name="depth_anything_v2_base_hf",
            description="Depth Anything V2 base (ViT-B), onnx-community fp16 export",
            url="https://huggingface.co/onnx-community/depth-anything-v2-base/resolve/main/onnx/model_fp16.onnx",
            sha256=None,
            licence="CC-BY-NC-4.0",
            non_commercial=True,
            homepage="https://huggingface.co/onnx-community/depth-anything-v2-base",
            spec=_HF_DA,
        ),
        ZooEntry(
            name="metric3d_v2_small",
            description="Metric3D v2 small (ViT-S), metric depth at focal 1000 px, fp16 export",
            url=f"https://huggingface.co/onnx-community/metric3d-vit-small/resolve/{_METRIC3D_SMALL_REVISION}/onnx/model_fp16.onnx",
            sha256="4afcc0893dbb3c0c63e270f8bb24bfa63ccf2dc68ab9c0c3601fdae4f0aafd9b",
            licence=_METRIC3D_LICENCE,
            non_commercial=False,
            homepage="https://github.com/YvanYin/Metric3D",
            spec=_METRIC3D,
            size_bytes=75_778_144,
        ),
        ZooEntry(
            name="metric3d_v2_large",
            description="Metric3D v2 large (ViT-L), metric depth at focal 1000 px, fp16 export",
            url="https://huggingface.co/onnx-community/metric3d-vit-large/resolve/main/onnx/model_fp16.onnx",
            sha256="bede661725a7e1808f2cd69d07f3d2a6e5b011a1bde4128e5df9d21232224d8e",
            licence=_METRIC3D_LICENCE,
            non_commercial=False,
            homepage="https://github.com/YvanYin/Metric3D",
            spec=_METRIC3D,
            size_bytes=825_204_259,
        ),
        ZooEntry(
            name="moge2_vits",
            description="MoGe-2 ViT-S (normal), metric point map -> depth and focal length",
            url=f"https://huggingface.co/Ruicheng/moge-2-vits-normal-onnx/resolve/{_MOGE2_VITS_REVISION}/model.onnx",
            sha256="24eacb5dc7a2c54c7bc98f7de085ffbed79ad006ea5b664c2c2cdc02ff3a52f0",
            licence="MIT (MoGe; the ONNX repository declares no licence)",
            non_commercial=False,
            homepage="https://github.com/microsoft/MoGe",
            spec=_MOGE2,
            size_bytes=140_852_051,
        ),
    )
}


# Inpainting networks for synthesis' `fill: inpaint_model` (docs/inpaint.md, "Zoo"): an RGB image
# and its hole mask in, the filled image out. Each signature is the exporter's (its export script),
# each digest the Hugging Face LFS object id of the file at the pinned revision, the one projects
# downloading it verify.
_LAMA_REVISION = "c3c0c9e468934d62e79c329e35d82dd09ff8c444"  # Carve/LaMa-ONNX; lama_fp32.onnx from a3ee2fc
_MIGAN_REVISION = "406830d0fa60666da0071c342ad2fbc8f30c5c64"  # andraniksargsyan/migan
INPAINT_ZOO: dict[str, ZooEntry] = {
    e.name: e
    for e in (
        ZooEntry(
            name="lama",
            description="Big LaMa (FFC ResNet, Places2), Carve's fp32 export fixed at 512x512",
            url=f"https://huggingface.co/Carve/LaMa-ONNX/resolve/{_LAMA_REVISION}/lama_fp32.onnx",
            sha256="1faef5301d78db7dda502fe59966957ec4b79dd64e16f03ed96913c7a4eb68d6",
            licence="Apache-2.0",
            non_commercial=False,
            homepage="https://huggingface.co/Carve/LaMa-ONNX",
            # ExportLama.forward(image, mask): image 0-1, mask 1 = hole, returns clamp(inpainted * 255).
            spec={
                "image": "image",
                "mask": "mask",
                "output": "output",
                "normalisation": "none",
                "mask_marks": "hole",
                "output_range": "0-255",
                "size": {"policy": "fixed", "size": [512, 512]},
            },
            size_bytes=208_044_816,
            task="inpaint",
        ),
        ZooEntry(
            name="migan",
            description="MI-GAN 512 Places2 ONNX pipeline v2 (crops around the holes, resizes to 512 inside)",
            url=f"https://huggingface.co/andraniksargsyan/migan/resolve/{_MIGAN_REVISION}/migan_pipeline_v2.onnx",
            sha256="6f1f3530a1a2324b19752018ce756088b07973cda8d7d890034ace5c8a48c40b",
            licence="MIT",
            non_commercial=False,
            homepage="https://github.com/Picsart-AI-Research/MI-GAN",
            # scripts/create_onnx_pipeline.py: uint8 `image` and `mask` (255 = known) of any size ->
            # uint8 `result`; it finds one bounding box of the holes per call, so one image per call.
            spec={
                "image": "image",
                "mask": "mask",
                "output": "result",
                "normalisation": "raw255",
                "mask_marks": "known",
                "size": {"policy": "multiple", "multiple": 1},
                "max_batch": 1,
            },
            size_bytes=28_079_181,
            task="inpaint",
        ),
    )
}
assert not set(ZOO) & set(INPAINT_ZOO), "zoo names are file names in one cache folder"


def list_models() -> list[ZooEntry]:
    """The zoo, in a stable order: depth models, then inpainting models."""
    return [*ZOO.values(), *INPAINT_ZOO.values()]


def get_entry(name: str) -> ZooEntry:
    """The entry called ``name`` (depth or inpainting); UnknownModelError naming the known ones otherwise."""
    entry = ZOO.get(name) or INPAINT_ZOO.get(name)
    if entry is None:
        raise UnknownModelError(f"unknown zoo model {name!r}; known: {', '.join([*ZOO, *INPAINT_ZOO])}")
    return entry


def _size_text(size: dict[str, Any]) -> str:
    if size["policy"] == "fixed":
        return "fixed {}x{}".format(*size["size"])
    if size["policy"] == "multiple" and "short_side" not in size:  # an inpainting graph: padded, never resized
        return "any size" + (f", sides x{size['multiple']}" if size["multiple"] > 1 else "")
    if size["policy"] == "multiple":
        return f"shorter side {size['short_side']}, sides x{size['multiple']}"
    return "padded into {}x{}".format(*size["size"])


def _megabytes(size_bytes: int | None) -> str:
    return "?" if size_bytes is None else f"{size_bytes / 1e6:.0f} MB"


def _licence_text(entry: ZooEntry) -> str:
    return ("NON-COMMERCIAL " if entry.non_commercial else "") + entry.licence


# (title, width) of each column of `describe`; the licence comes last because it can be long.
DESCRIBE_COLUMNS = (
    ("name", 32),
    ("inference size", 30),
    ("output", 14),
    ("file", 8),
    ("sha256", 14),
    ("cache", 11),
    ("licence", 0),
)


def describe_header() -> str:
    """The column titles matching :func:`describe`'s lines."""
    return " ".join(f"{title:<{width}}" for title, width in DESCRIBE_COLUMNS).rstrip()


def describe(entry: ZooEntry, cache_dir: str | os.PathLike[str] | None = None) -> str:
    """One line for `mfsgen models list`: name, size policy, output kind (``inpainting`` for an
    inpainting model), file size (the known size, else the pulled file's), whether the SHA-256 is
    pinned, pulled or not, and the licence (``NON-COMMERCIAL`` first where it is)."""
    path = model_file(entry.name, cache_dir)
    pulled = path.is_file()
    size = entry.size_bytes if entry.size_bytes is not None or not pulled else path.stat().st_size
    values = (
        entry.name,
        _size_text(entry.spec["size"]),
        entry.spec["output_kind"] if entry.task == "depth" else "inpainting",
        _megabytes(size),
        "pinned" if entry.sha256 else "first pull",
        "pulled" if pulled else "not pulled",
        _licence_text(entry),
    )
    return " ".join(f"{v:<{width}}" for v, (_, width) in zip(values, DESCRIBE_COLUMNS, strict=True)).rstrip()


def cache_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """The mfsgen cache: ``override``, else ``$MFSGEN_CACHE``, else ``~/.cache/mfsgen``."""
    if override is not None:
        return Path(override).expanduser()
    return Path(os.environ.get("MFSGEN_CACHE") or Path.home() / ".cache" / "mfsgen").expanduser()


def model_file(name: str, directory: str | os.PathLike[str] | None = None) -> Path:
    """Where the zoo model ``name`` is kept: ``<cache>/models/<name>.onnx``."""
    return cache_dir(directory) / "models" / f"{name}.onnx"


def _record_file(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes; NotAFileError for a FIFO or a device (reading would block)."""
    with open_regular(path) as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _partial_size(part: Path) -> int:
    """The size of the partial download ``part`` (0: none); LinkedFileError when it is a link or
    has other hard links (it is continued in place)."""
    if not os.path.lexists(part):
        return 0
    descriptor = open_in_place(part, os.O_RDONLY, "the partial download")
    try:
        return os.fstat(descriptor).st_size
    finally:
        os.close(descriptor)


def _open_part(part: Path, offset: int) -> BinaryIO:
    """The partial download opened to continue at ``offset`` (0: a new file), never through a link."""
    if offset:
        return os.fdopen(open_in_place(part, os.O_WRONLY | os.O_APPEND, "the partial download"), "ab")
    return create_new(part)


def _fetch(url: str, part: Path, progress: bool, timeout: float, label: str) -> None:
    """Download ``url`` into ``part``, continuing from its current size when the server allows."""
    offset = _partial_size(part)
    headers = {"User-Agent": f"mfsgen/{__version__}"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
    try:
        response = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout)
    except urllib.error.HTTPError as error:
        if error.code == 416 and offset:
            return  # nothing left to send: the partial file is complete; the checksum will tell
        raise
    with response:
        if offset and response.status != 206:
            offset = 0  # the server ignored the range: start again
        length = response.headers.get("Content-Length")
        total = offset + int(length) if length is not None else None
        with (
            _open_part(part, offset) as handle,
            tqdm(
                total=total, initial=offset, unit="B", unit_scale=True, unit_divisor=1024, desc=label, disable=not progress
            ) as bar,
        ):
            while chunk := response.read(CHUNK):
                handle.write(chunk)
                bar.update(len(chunk))
            received = handle.tell()
    if total is not None and received < total:
        raise ConnectionError(f"connection closed after {received} of {total} bytes")


def download(
    url: str,
    destination: str | os.PathLike[str],
    *,
    sha256: str | None = None,
    progress: bool = True,
    retries: int = 3,
    timeout: float = 60.0,
    backoff: float = 0.5,
) -> str:
    """Download ``url`` to ``destination`` and return the file's SHA-256.

    Bytes go to ``<destination>.part``; a cut connection is retried ``retries`` times, each time
    resuming from what arrived (HTTP Range). With ``sha256`` the finished file must match it, else
    it is deleted and ModelDigestError raised. Only a complete (and matching) file is renamed into
    place. HTTP errors raise DownloadError naming the status; 5xx and 429 are retried.
    """
    destination = Path(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    part = destination.with_name(destination.name + ".part")
    for attempt in range(retries + 1):
        try:
            _fetch(url, part, progress, timeout, destination.name)
            break
        except urllib.error.HTTPError as error:
            if error.code not in RETRYABLE_HTTP or attempt == retries:
                raise DownloadError(f"HTTP {error.code} {error.reason} for {url}") from error
        except (urllib.error.URLError, ConnectionError, TimeoutError, http.client.HTTPException) as error:
            if attempt == retries:
                raise DownloadError(f"download of {url} failed after {retries + 1} attempts: {error}") from error
        time.sleep(backoff * 2**attempt)
    digest = sha256_file(part)
    if sha256 is not None and digest != sha256.lower():
        part.unlink()
        raise ModelDigestError(f"checksum mismatch for {url}: expected sha256 {sha256.lower()}, got {digest}; file deleted")
    os.replace(part, destination)
    return digest


def _write_record(path: Path, digest: str) -> None:
    atomic_write_bytes(_record_file(path), f"{digest}  {path.name}\n".encode())


def _check(entry: ZooEntry, path: Path) -> str:
    """The digest of a cached model after checking it against its record and the published one."""
    record = _record_file(path)
    if not record.is_file():  # a FIFO too: never read
        raise ModelDigestError(f"{path} has no recorded checksum ({record.name}); run `mfsgen models pull {entry.name}` again")
    with open_regular(record) as handle:
        recorded = (handle.read().decode(errors="replace").split() or [""])[0].lower()  # empty: a mismatch
    digest = sha256_file(path)
    expected = (entry.sha256 or recorded).lower()
    if digest != recorded or digest != expected:
        raise ModelDigestError(
            f"{path} is corrupted or was modified: sha256 {digest}, expected {expected}; "
            f"run `mfsgen models pull {entry.name}` to download it again"
        )
    return digest


HUGGING_FACE = "https://huggingface.co"
_TRUE = ("1", "true", "yes", "on")


def offline() -> bool:
    """Whether downloads are off: ``MFSGEN_OFFLINE`` or Hugging Face's ``HF_HUB_OFFLINE`` is set."""
    return any(os.environ.get(name, "").lower() in _TRUE for name in ("MFSGEN_OFFLINE", "HF_HUB_OFFLINE"))


def source_url(entry: ZooEntry) -> str:
    """Where ``entry`` is downloaded from: ``MFSGEN_MODEL_MIRROR/<name>.onnx`` when a mirror of the
    zoo is set (an http(s) or file:// folder), a Hugging Face URL under ``HF_ENDPOINT`` (Hugging
    Face's mirror setting), else the entry's own pinned URL. The digest is checked all the same."""
    mirror = os.environ.get("MFSGEN_MODEL_MIRROR")
    if mirror:
        return f"{mirror.rstrip('/')}/{entry.name}.onnx"
    endpoint = os.environ.get("HF_ENDPOINT")
    if endpoint and entry.url.startswith(HUGGING_FACE + "/"):
        return endpoint.rstrip("/") + entry.url[len(HUGGING_FACE) :]
    return entry.url


def pull(name: str | ZooEntry, cache_dir: str | os.PathLike[str] | None = None, progress: bool = True) -> Path:
    """Make the zoo model available locally and return its path.

    An already pulled file is re-verified and kept; one that fails verification is removed and
    downloaded again. Models without a published digest get their first download's digest
    recorded (with a warning). Non-commercial licences are warned about.
    """
    entry = get_entry(name) if isinstance(name, str) else name
    path = model_file(entry.name, cache_dir)
    # the cache may be reached through a link (MFSGEN_CACHE on a big disk); nothing pull writes below it
    written = (path, path.with_name(path.name + ".part"), _record_file(path))
    check_inside(path.parent.parent, [f"models/{p.name}" for p in written], "mfsgen models pull")
    if entry.non_commercial:
        warnings.warn(f"{entry.name} is licensed {entry.licence}: non-commercial use only", UserWarning, stacklevel=2)
    if path.exists():
        try:
            _check(entry, path)
            return path
        except ModelDigestError as error:
            warnings.warn(f"{error}; downloading again", UserWarning, stacklevel=2)
            path.unlink()
    if offline():
        raise DownloadError(
            f"{entry.name} is not in the cache ({path}) and downloads are off (MFSGEN_OFFLINE / HF_HUB_OFFLINE): "
            f"copy the file there from a machine that has it, or set MFSGEN_MODEL_MIRROR"
        )
    digest = download(source_url(entry), path, sha256=entry.sha256, progress=progress)
    if entry.sha256 is None:
        warnings.warn(
            f"{entry.name} has no published checksum; recorded sha256 {digest} of this download and will enforce it",
            UserWarning,
            stacklevel=2,
        )
    _write_record(path, digest)
    return path


def verified_model_path(name: str | ZooEntry, cache_dir: str | os.PathLike[str] | None = None) -> tuple[Path, str]:
    """(path, SHA-256) of a pulled zoo model, after checking the file against its recorded digest.

    Raises ModelNotPulledError when it was never pulled, ModelDigestError when it changed since.
    """
    entry = get_entry(name) if isinstance(name, str) else name
    path = model_file(entry.name, cache_dir)
    if not path.is_file():
        raise ModelNotPulledError(f"zoo model {entry.name!r} is not downloaded; run `mfsgen models pull {entry.name}`")
    return path, _check(entry, path)
