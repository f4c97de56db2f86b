"""Export an output folder in the layouts existing stereo training code reads (docs/loader.md).

``sceneflow`` (FlyingThings3D folders, both passes, disparity as PFM), ``kitti`` (KITTI 2015
folders, disparity as 16-bit PNG × 256), ``middlebury`` (MiddEval3 scene folders at full, half and
quarter resolution, ``disp0GT.pfm``) and ``middlebury2014`` (Middlebury 2014 ``<Scene>-perfect``
folders, ``disp0.pfm`` and ``disp1.pfm``). Each format names a file for the members it has a slot
for (`SLOTS`, by member field): the loop over `mfsgen.shards.members.MEMBERS` writes those the
output holds, a format's derived files (non-occluded masks, calibration, downsampled levels) come
after. Samples stream one at a time through `open_dataset`; images and masks are the shards' own
PNG bytes, copied; only disparities are decoded and re-encoded.

Resuming: every file is written atomically, and recorded (size, SHA-256) once its chunk is written
(`mfsgen.loaders.export_record`): a sample whose files are all recorded and unchanged is skipped,
anything else (a file planted or linked there, an edited one) is written again.
``DEST/mfsgen_export.json`` records the format and the SHA-256 of the source's ``index.parquet``:
a DEST holding an export of other data, or another format, is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import joblib
import numpy as np
from tqdm import tqdm

from mfsgen.common.atomic import atomic_write_bytes, temporary_path
from mfsgen.common.codecs import encode_pfm
from mfsgen.common.confined import describe_links, links_below
from mfsgen.loaders.augment import scale_disparity, scaled_size
from mfsgen.loaders.export_record import Recorded, is_recorded, read_written, record_written
from mfsgen.loaders.reader import StereoDataset, open_dataset
from mfsgen.shards.layout import OutputLayout, check_key
from mfsgen.shards.members import MEMBERS, EncodeOptions, Member, member

RECORD = "mfsgen_export.json"
OCCLUSION_FIELD, RIGHT_DISPARITY_FIELD, CONFIDENCE_FIELD = "occ.png", "disp_right.exr", "conf.png"
# Where each format puts a member, by field; {group}, {key} and {level} are filled per sample.
# Members without a slot in a format are not exported in it.
SLOTS: dict[str, dict[str, str]] = {
    # FlyingThings3D's TRAIN/<letter>/<sequence>/<view>/<frame>: loaders glob
    # frames_{clean,final}pass/TRAIN/*/*/left/*.png and derive the other paths by replacing words.
    "sceneflow": {
        "left.png": "frames_finalpass/{group}/left/{key}.png",
        "right.png": "frames_finalpass/{group}/right/{key}.png",
        "disp.exr": "disparity/{group}/left/{key}.pfm",
        "disp_right.exr": "disparity/{group}/right/{key}.pfm",
        "mask.png": "coverage/{group}/right/{key}.png",
        "occ.png": "occlusion/{group}/left/{key}.png",
        "conf.png": "confidence/{group}/left/{key}.png",
    },
    # KITTI 2015 names frame 10 of each pair *_10.png; _0 / _2 is the left camera, _1 / _3 the right
    "kitti": {
        "left.png": "training/image_2/{key}_10.png",
        "right.png": "training/image_3/{key}_10.png",
        "disp.exr": "training/disp_occ_0/{key}_10.png",
        "disp_right.exr": "training/disp_occ_1/{key}_10.png",
        "mask.png": "training/coverage_3/{key}_10.png",
    },
    "middlebury": {
        "left.png": "training{level}/{key}/im0.png",
        "right.png": "training{level}/{key}/im1.png",
        "disp.exr": "training{level}/{key}/disp0GT.pfm",
        "mask.png": "training{level}/{key}/mask1covered.png",
        "conf.png": "training{level}/{key}/conf0.png",
    },
    "middlebury2014": {
        "left.png": "train/{key}-perfect/im0.png",
        "right.png": "train/{key}-perfect/im1.png",
        "disp.exr": "train/{key}-perfect/disp0.pfm",
        "disp_right.exr": "train/{key}-perfect/disp1.pfm",
        "mask.png": "train/{key}-perfect/mask1covered.png",
        "conf.png": "train/{key}-perfect/conf0.png",
    },
}
FORMATS = tuple(SLOTS)
# Optional members a format's loaders cannot do without (torchvision's Middlebury2014Stereo globs disp1.pfm).
REQUIRED: dict[str, tuple[str, ...]] = {"middlebury2014": (RIGHT_DISPARITY_FIELD,)}
# Members a format has no place for (KITTI names its files by camera and frame), said at the end.
UNPLACED: dict[str, dict[str, str]] = {
    "kitti": {CONFIDENCE_FIELD: "KITTI 2015's layout has no place for a confidence map: conf.png is not exported"},
}
# Loaders that need a member the output lacks, said at the end of an export (docs/loader.md).
WANTED: dict[str, dict[str, str]] = {
    "sceneflow": {RIGHT_DISPARITY_FIELD: "torchvision's SceneFlowStereo (disparity/*/*/*/right/*.pfm)"},
    "kitti": {RIGHT_DISPARITY_FIELD: "torchvision's Kitti2015Stereo (training/disp_occ_1/*.png)"},
}
# Scene Flow's clean pass: the same PNGs as the final pass (there is one rendering), hard-linked.
CLEAN_PASS = ("frames_finalpass/", "frames_cleanpass/")
# KITTI stores round(256 d) in 16 bits with 0 = no ground truth: 255.996 px is the largest value.
KITTI_SCALE = 256.0
KITTI_MAX = 65535 / KITTI_SCALE
# MiddEval3's resolutions (full, half, quarter: IGEV-Stereo lists its scenes from trainingH), the
# values of mask0nocc.png, and its list of training scenes.
MIDDLEBURY_LEVELS = {"F": 1.0, "H": 0.5, "Q": 0.25}
MIDDLEBURY_NONOCCLUDED, MIDDLEBURY_OCCLUDED = 255, 128
MIDDLEBURY_SCENES = "official_train.txt"
# torchvision's Middlebury2014Stereo refuses a train/ folder none of whose entries starts with a
# Middlebury 2014 training scene name; this note's name is such an entry (docs/loader.md).
MIDDLEBURY2014_NOTE = "train/Adirondack-is-not-here.mfsgen.txt"
# Samples per parallel task: small enough for a live progress bar, large enough to amortise.
CHUNK = 32


class ExportError(ValueError):
    """An export that cannot start or go on (a DEST holding other data, an unknown format, a
    member the format needs that the output lacks)."""


def kitti_disparity_png(disparity: np.ndarray) -> tuple[bytes, int]:
    """KITTI 16-bit disparity PNG bytes, and the number of pixels it cannot store.

    disparity: (H, W) float, pixels; NaN/inf = no ground truth. Stored as round(256 d), 0 = no
    ground truth. Valid disparities below 1/512 px are stored as 1/256 px (0 would mark them
    invalid); those above 255.996 px cannot be stored and are marked invalid (0), not clipped,
    so that no training target is silently wrong. Returns (PNG bytes, pixels marked invalid that
    had a finite disparity).
    """
    values = np.asarray(disparity, dtype=np.float64)
    finite = np.isfinite(values)
    scaled = np.rint(np.where(finite, values, 0.0) * KITTI_SCALE)
    over = finite & (scaled > 65535)
    stored = np.where(finite & ~over, np.maximum(scaled, 1), 0).astype(np.uint16)
    return _png(stored), int(np.count_nonzero(over))


def _png(image: np.ndarray) -> bytes:
    """(H, W) uint8/uint16 gray or (H, W, 3) uint8 RGB -> PNG bytes (OpenCV, fast level 1)."""
    pixels = image[..., ::-1] if image.ndim == 3 else image
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"OpenCV could not encode a PNG of shape {image.shape} {image.dtype}")
    return buffer.tobytes()


def middlebury_ndisp(disparity: np.ndarray) -> int:
    """Middlebury's ``ndisp`` for a synthetic pair: above every finite disparity (pixels)."""
    finite = disparity[np.isfinite(disparity)]
    return math.floor(float(finite.max()) if finite.size else 0.0) + 1


def middlebury_calib(disparity: np.ndarray) -> str:
    """Middlebury ``calib.txt`` for a synthetic pair: exact size and disparity range, nominal camera.

    disparity: (H, W) float, pixels (inf = none). mfsgen disparities have no metric meaning, so
    the camera is a nominal pinhole (focal length W px, principal point at the centre, identical
    for both views, doffs 0, baseline 1: depth comes out in baseline units). ndisp bounds the
    range: every finite disparity is below it.
    """
    height, width = disparity.shape
    finite = disparity[np.isfinite(disparity)]
    low, high = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    camera = f"[{width:.3f} 0 {width / 2:.3f}; 0 {width:.3f} {height / 2:.3f}; 0 0 1]"
    return (
        f"cam0={camera}\ncam1={camera}\ndoffs=0\nbaseline=1\nwidth={width}\nheight={height}\n"
        f"ndisp={middlebury_ndisp(disparity)}\nisint=0\nvmin={low:.6f}\nvmax={high:.6f}\n"
    )


def _levels(fmt: str) -> dict[str, float]:
    """A format's resolution levels and their scale factors (only MiddEval3 has several)."""
    return MIDDLEBURY_LEVELS if fmt == "middlebury" else {"": 1.0}


def _prefix(level: str) -> str:
    """The role prefix of a level's files: none at full resolution."""
    return f"{level}:" if level not in ("", "F") else ""


def sample_paths(fmt: str, key: str, shard: int, fields: Sequence[str]) -> dict[str, str]:
    """The files of one sample in DEST, relative to DEST, by role (layouts in docs/loader.md).

    fields: the members the output holds. Roles: the member field of each slot the format has
    (prefixed ``H:`` / ``Q:`` for MiddEval3's half and quarter levels), then the derived files:
    sceneflow ``clean:left.png`` / ``clean:right.png`` (the clean pass), kitti ``disp_noc_0``
    (with ``occ.png``), middlebury ``nocc`` and ``calib`` per level, middlebury2014 ``calib``.
    """
    check_key(key)  # a key from the index becomes a path in DEST: never one outside it
    if fmt not in SLOTS:
        raise ExportError(f"unknown export format {fmt!r}; formats: {', '.join(FORMATS)}")
    paths = {}
    for level in _levels(fmt):
        prefix = _prefix(level)
        values = {"key": key, "group": f"TRAIN/mfsgen/{shard:06d}", "level": level}
        for field, template in SLOTS[fmt].items():
            if field in fields:
                paths[prefix + field] = template.format(**values)
        if fmt == "middlebury":
            paths[prefix + "nocc"] = f"training{level}/{key}/mask0nocc.png"
            paths[prefix + "calib"] = f"training{level}/{key}/calib.txt"
    if fmt == "sceneflow":
        for field in ("left.png", "right.png"):
            paths[f"clean:{field}"] = paths[field].replace(*CLEAN_PASS, 1)
    elif fmt == "kitti" and OCCLUSION_FIELD in fields:
        paths["disp_noc_0"] = f"training/disp_noc_0/{key}_10.png"
    elif fmt == "middlebury2014":
        paths["calib"] = f"train/{key}-perfect/calib.txt"
    return paths


class _Decoded(dict):
    """A sample's members decoded on first use, once for all of a format's files and levels;
    disparities with NaN where they have none (a right-view disparity stores 0 there)."""

    def __init__(self, members: Mapping[str, bytes]) -> None:
        super().__init__()
        self.members = members

    def __missing__(self, field: str) -> np.ndarray:
        entry = member(field)
        value = entry.decode(self.members[field])
        if entry.resample == "disparity" and entry.view == "right":
            value = np.where(value > 0, value, np.nan).astype(np.float32)
        self[field] = value
        return value


def _encode_disparity(fmt: str, disparity: np.ndarray) -> tuple[bytes, int]:
    """A disparity map (NaN = none) in the format's file: KITTI's PNG (0 = none), Middlebury's PFM
    (inf = none), Scene Flow's PFM (dense in the original; 0 = none here, as the member stores it)."""
    if fmt == "kitti":
        return kitti_disparity_png(disparity)
    finite = np.isfinite(disparity)
    return encode_pfm(np.where(finite, disparity, 0.0 if fmt == "sceneflow" else np.inf)), 0


def _resampled(entry: Member, value: np.ndarray, factor: float) -> np.ndarray:
    """A member's value at `factor` of its resolution (MiddEval3's H and Q), as loaders resample it."""
    if factor == 1.0:
        return value
    size = scaled_size(value.shape[:2], factor, factor)
    if entry.resample == "disparity":
        scaled = scale_disparity(value, size)  # 0 where a pixel mixed one without disparity
        return np.where(scaled > 0, scaled, np.nan).astype(np.float32)
    if entry.resample == "nearest":
        return cv2.resize(value.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    return cv2.resize(value, size, interpolation=cv2.INTER_AREA)  # area averaging: no aliasing


def _nocc(disparity: np.ndarray, decoded: _Decoded) -> np.ndarray:
    """MiddEval3's mask0nocc.png values for a level's disparity (H, W) float32 px, NaN = none:
    255 non-occluded, 128 occluded (from ``occ.png``, resampled nearest), 0 no ground truth."""
    nocc = np.full(disparity.shape, MIDDLEBURY_NONOCCLUDED, np.uint8)
    if OCCLUSION_FIELD in decoded.members:
        occluded = cv2.resize(decoded[OCCLUSION_FIELD].view(np.uint8), disparity.shape[::-1], interpolation=cv2.INTER_NEAREST)
        nocc[occluded.astype(bool)] = MIDDLEBURY_OCCLUDED
    nocc[~np.isfinite(disparity)] = 0
    return nocc


def _level_files(fmt: str, level: str, paths: Mapping[str, str], decoded: _Decoded) -> tuple[dict[str, bytes], int]:
    """The slotted members of one resolution level, and the Middlebury formats' mask0nocc.png and
    calib.txt (from that level's left-view disparity)."""
    prefix, factor = _prefix(level), _levels(fmt)[level]
    files, invalid, disparity = {}, 0, None
    for entry in MEMBERS:
        if prefix + entry.field not in paths:
            continue
        path = paths[prefix + entry.field]
        if entry.resample == "disparity":
            value = _resampled(entry, decoded[entry.field], factor)
            disparity = value if entry.field == "disp.exr" else disparity
            files[path], count = _encode_disparity(fmt, value)
            invalid += count
        elif factor != 1.0:
            value = _resampled(entry, decoded[entry.field], factor)
            if value.dtype.kind == "f":  # a confidence: its member's own 16-bit encoding
                files[path] = entry.encode(np.clip(value, 0.0, 1.0), EncodeOptions())
            else:
                files[path] = _png(value * np.uint8(255) if value.dtype == bool else value)
        else:
            files[path] = decoded.members[entry.field]  # the shard's own PNG bytes
    if prefix + "nocc" in paths and disparity is not None:
        files[paths[prefix + "nocc"]] = _png(_nocc(disparity, decoded))
    if prefix + "calib" in paths and disparity is not None:
        files[paths[prefix + "calib"]] = middlebury_calib(disparity).encode()
    return files, invalid


def sample_files(fmt: str, key: str, shard: int, members: Mapping[str, bytes]) -> tuple[dict[str, bytes], int]:
    """The bytes of one sample's files in DEST, by relative path, and the pixels marked invalid.

    members: the sample's raw members by field (``left.png``, ``right.png``, ``disp.exr``,
    ``mask.png``, and the optional members the output has). Pixels marked invalid: finite
    disparities the format cannot store (KITTI: above 255.996 px); 0 for the PFM formats.
    Scene Flow's clean-pass files are not here: `export` hard-links them to the final pass's.
    """
    paths = sample_paths(fmt, key, shard, tuple(members))
    decoded = _Decoded(members)
    files: dict[str, bytes] = {}
    invalid = 0
    for level in _levels(fmt):
        level_files, count = _level_files(fmt, level, paths, decoded)
        files |= level_files
        invalid += count
    if "disp_noc_0" in paths:
        noc = np.where(decoded[OCCLUSION_FIELD], np.nan, decoded["disp.exr"])
        files[paths["disp_noc_0"]] = kitti_disparity_png(noc)[0]
    return files, invalid


def clean_pass_links(fmt: str, key: str, shard: int, fields: Sequence[str]) -> dict[str, str]:
    """Scene Flow's clean-pass files and the final-pass files they are hard links of (else empty)."""
    paths = sample_paths(fmt, key, shard, fields)
    return {paths[role]: paths[role.removeprefix("clean:")] for role in paths if role.startswith("clean:")}


def link_or_copy(source: Path, path: Path) -> None:
    """Make `path` a hard link of `source`, atomically; a copy where the file system has no hard links."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(path)
    try:
        tmp.unlink(missing_ok=True)
        os.link(source, tmp)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        atomic_write_bytes(path, source.read_bytes())


def _fields(dataset: StereoDataset) -> tuple[str, ...]:
    return tuple(f for f in dataset.fields if f != "json")


def _is_complete(dest: Path, fmt: str, key: str, shard: int, fields: Sequence[str], recorded: Recorded) -> bool:
    """Whether each of the sample's files is one this export wrote, unchanged (`export_record`)."""
    return all(is_recorded(dest, path, recorded) for path in sample_paths(fmt, key, shard, fields).values())


def _export_samples(dataset: StereoDataset, dest: str, fmt: str) -> tuple[int, int]:
    """Write every sample of `dataset`; returns (samples written, pixels marked invalid)."""
    shards = dataset.index["shard"].to_pylist()
    invalid = 0
    written: dict[str, bytes] = {}
    for i in range(len(dataset)):
        key, shard = dataset.key(i), int(shards[i])
        files, count = sample_files(fmt, key, shard, dataset.read_members(i, _fields(dataset)))
        for path, data in files.items():
            atomic_write_bytes(Path(dest) / path, data)
        for path, source in clean_pass_links(fmt, key, shard, _fields(dataset)).items():
            link_or_copy(Path(dest) / source, Path(dest) / path)
            files[path] = files[source]
        written |= files
        invalid += count
    record_written(Path(dest), written)  # last: a chunk cut short is redone
    return len(dataset), invalid


def _chunks(positions: Sequence[int], size: int) -> Iterator[list[int]]:
    for start in range(0, len(positions), size):
        yield list(positions[start : start + size])


def _check_record(dest: Path, fmt: str, index_sha256: str) -> None:
    links = links_below(dest, sorted(entry.name for entry in dest.iterdir())) if dest.is_dir() else []
    if links:  # a write through one would leave DEST; a file link would count as a finished sample
        raise ExportError(f"{describe_links(links, dest)}; an export writes only inside DEST: remove them or choose another DEST")
    path = dest / RECORD
    if path.is_file():
        record = json.loads(path.read_text())
        if record.get("format") != fmt or record.get("index_sha256") != index_sha256:
            raise ExportError(
                f"{dest} holds a {record.get('format')} export of {record.get('source')} "
                f"(index SHA-256 {str(record.get('index_sha256'))[:12]}...); resuming needs the same "
                f"format and output folder: remove {dest} or choose another DEST"
            )
    elif dest.exists() and any(dest.iterdir()):
        raise ExportError(f"{dest} is not empty and holds no mfsgen export ({RECORD}): choose an empty or new DEST")


def _check_members(dataset: StereoDataset, fmt: str) -> list[str]:
    """ExportError when the format's loaders need a member the output lacks; else the notes on
    loaders that will miss one (the pipeline setting that writes it)."""
    missing = [f for f in REQUIRED.get(fmt, ()) if f not in dataset.fields]
    if missing:
        raise ExportError(
            f"format {fmt} needs the member(s) {missing}, which {dataset.root} lacks: rerun its pipeline with "
            f"encode.optional_members: [{', '.join(missing)}] (e.g. --set 'encode.optional_members=[{', '.join(missing)}]')"
        )
    wanted = [
        f"{loader} needs {field}, which {dataset.root} lacks: rerun its pipeline with encode.optional_members: [{field}]"
        for field, loader in WANTED.get(fmt, {}).items()
        if field not in dataset.fields
    ]
    return wanted + [note for field, note in UNPLACED.get(fmt, {}).items() if field in dataset.fields]


def _finish(dest: Path, fmt: str, dataset: StereoDataset) -> None:
    """The format's folder-level files, written when every sample is."""
    if fmt == "middlebury":
        # MiddEval3 lists its training scenes; RAFT-Stereo's loader keeps only the scenes listed.
        scenes = "".join(f"{dataset.key(i)}\n" for i in range(len(dataset)))
        atomic_write_bytes(dest / MIDDLEBURY_SCENES, scenes.encode())
    elif fmt == "middlebury2014":
        note = (
            "torchvision's Middlebury2014Stereo refuses a train/ folder none of whose entries starts with one of\n"
            "Middlebury 2014's training scene names; this file's name is such an entry. The scenes here are\n"
            "mfsgen samples, one <key>-perfect folder each (docs/loader.md, Export).\n"
        )
        atomic_write_bytes(dest / MIDDLEBURY2014_NOTE, note.encode())


def export(out_dir: str | Path, dest: str | Path, fmt: str, *, jobs: int = 1, progress: bool = True) -> dict[str, Any]:
    """Export the successful samples of output folder `out_dir` to `dest` in format `fmt`.

    jobs: parallel worker processes (1: this process). Returns a summary: samples, written,
    skipped (complete from an earlier export), invalid_pixels (finite disparities the format
    cannot store, marked invalid: KITTI above 255.996 px), notes (loaders that need a member the
    output lacks). Raises ExportError for an unknown format, a DEST holding another export or a
    member the format needs, FileNotFoundError for a folder that is not an output.
    """
    if fmt not in SLOTS:
        raise ExportError(f"unknown export format {fmt!r}; formats: {', '.join(FORMATS)}")
    if jobs < 1:
        raise ExportError(f"jobs must be at least 1, got {jobs}")
    out, dest = Path(out_dir), Path(dest)
    dataset = open_dataset(out)
    notes = _check_members(dataset, fmt)
    index_sha256 = hashlib.sha256(Path(OutputLayout(str(out)).index).read_bytes()).hexdigest()
    _check_record(dest, fmt, index_sha256)
    record = {"format": fmt, "source": str(out.absolute()), "index_sha256": index_sha256, "samples": len(dataset)}
    atomic_write_bytes(dest / RECORD, json.dumps({**record, "complete": False}, indent=1).encode())

    shards = dataset.index["shard"].to_pylist()
    fields = _fields(dataset)
    recorded = read_written(dest)
    todo = [i for i in range(len(dataset)) if not _is_complete(dest, fmt, dataset.key(i), int(shards[i]), fields, recorded)]
    skipped = len(dataset) - len(todo)
    written = invalid = 0
    bar = tqdm(total=len(dataset), initial=skipped, unit="sample", disable=not progress, file=sys.stderr)
    with bar:
        if jobs == 1:
            results = (_export_samples(dataset.subset(chunk), str(dest), fmt) for chunk in _chunks(todo, CHUNK))
        else:
            calls = (joblib.delayed(_export_samples)(dataset.subset(chunk), str(dest), fmt) for chunk in _chunks(todo, CHUNK))
            results = joblib.Parallel(n_jobs=jobs, return_as="generator_unordered")(calls)
        for count, bad in results:
            written, invalid = written + count, invalid + bad
            bar.update(count)
    _finish(dest, fmt, dataset)
    summary = {**record, "complete": True, "written": written, "skipped": skipped, "invalid_pixels": invalid, "notes": notes}
    atomic_write_bytes(dest / RECORD, json.dumps(summary, indent=1).encode())
    return {**summary, "dest": str(dest)}
