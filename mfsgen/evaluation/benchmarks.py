"""Readers for the stereo benchmarks, in the layouts and formats their downloads unpack to.

=============  =============================================================================
kitti2015      ``training/image_2/NNNNNN_10.png`` (left), ``image_3`` (right), ``disp_occ_0``
               (all pixels) and ``disp_noc_0`` (non-occluded) as uint16 PNG: disparity × 256,
               0 = no ground truth. 200 training pairs; the paper's 40 validation indices.
kitti2012      the same with ``colored_0``, ``colored_1`` (or the grayscale ``image_0``, ``image_1``
               its devkit reads), ``disp_occ``, ``disp_noc``; 194 pairs, the paper's 34 indices.
middlebury     MiddEval3 ``trainingF|H|Q/<scene>/``: ``im0.png``, ``im1.png``, ``calib.txt``
               and, from the GT archive, ``disp0GT.pfm`` (inf = no ground truth) and
               ``mask0nocc.png`` (255 non-occluded, 128 occluded, 0 no ground truth);
               ``ndisp`` of calib.txt bounds the disparities. The 15 training scenes.
eth3d          ``two_view_training/<scene>/im0.png, im1.png`` and
               ``two_view_training_gt/<scene>/disp0GT.pfm, mask0nocc.png`` (255 non-occluded).
               The 27 training scenes.
=============  =============================================================================

Split ``val`` is what the paper evaluates on (KITTI: its validation indices; Middlebury and
ETH3D: the whole training set) and every file of it must be present; ``all`` is every pair
found in the folder. A missing file is a :class:`BenchmarkError` naming it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from mfsgen.common.npy import read_pfm_map
from mfsgen.common.opencv_log import quiet_opencv
from mfsgen.common.yamlio import YamlError, utf8_text

Split = Literal["val", "all"]
SPLITS = ("val", "all")

KITTI2015_VAL = (
    1, 3, 6, 20, 26, 35, 38, 41, 43, 44, 49, 60, 67, 70, 81, 84, 89, 97, 109, 119,
    122, 123, 129, 130, 132, 134, 141, 144, 152, 158, 159, 165, 171, 174, 179, 182, 184, 186, 187, 196,
)  # fmt: skip
# The supplement says "40 images" but lists these 34; the list is what was evaluated.
KITTI2012_VAL = (
    3, 6, 20, 26, 38, 41, 43, 44, 49, 60, 67, 70, 81, 84, 89, 97, 109, 119,
    122, 123, 129, 130, 132, 134, 141, 144, 152, 158, 165, 171, 174, 179, 184, 186,
)  # fmt: skip
MIDDLEBURY_TRAINING = (
    "Adirondack", "ArtL", "Jadeplant", "Motorcycle", "MotorcycleE", "Piano", "PianoL", "Pipes",
    "Playroom", "Playtable", "PlaytableP", "Recycle", "Shelves", "Teddy", "Vintage",
)  # fmt: skip
ETH3D_TRAINING = (
    "delivery_area_1l", "delivery_area_1s", "delivery_area_2l", "delivery_area_2s", "delivery_area_3l",
    "delivery_area_3s", "electro_1l", "electro_1s", "electro_2l", "electro_2s", "electro_3l", "electro_3s",
    "facade_1s", "forest_1s", "forest_2s", "playground_1l", "playground_1s", "playground_2l", "playground_2s",
    "playground_3l", "playground_3s", "terrace_1s", "terrace_2s", "terrains_1l", "terrains_1s", "terrains_2l",
    "terrains_2s",
)  # fmt: skip


class BenchmarkError(ValueError):
    """A benchmark folder that cannot be evaluated (missing or unreadable file); names the file."""


@dataclass(frozen=True)
class GroundTruth:
    """disparity: (H, W) float32, pixels, NaN where there is none; valid: (H, W) bool;
    nonoccluded: (H, W) bool, valid pixels also seen by the right camera; max_disparity: the
    benchmark's disparity range at this resolution, px (Middlebury's ``ndisp``), if it has one."""

    disparity: np.ndarray
    valid: np.ndarray
    nonoccluded: np.ndarray
    max_disparity: float | None = None


@dataclass(frozen=True)
class BenchmarkImage:
    """One evaluation pair: its name (``000003_10``, ``Motorcycle``) and files."""

    name: str
    left: Path
    right: Path
    files: tuple[Path, ...]  # ground-truth files, read by ``reader``
    reader: Callable[[tuple[Path, ...]], GroundTruth]

    def read_left(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB (grayscale images are repeated over the channels)."""
        return read_rgb(self.left)

    def read_right(self) -> np.ndarray:
        return read_rgb(self.right)

    def ground_truth(self) -> GroundTruth:
        """The image's ground truth; BenchmarkError when no pixel has one (a file of holes would
        score every prediction as perfect, or as nothing)."""
        truth = self.reader(self.files)
        if not truth.valid.any():
            raise BenchmarkError(
                f"{self.files[0]}: no pixel has ground truth (every value is a hole: NaN, inf, or 0 in a KITTI PNG)"
            )
        return truth


@dataclass(frozen=True)
class Benchmark:
    """What a benchmark is evaluated with: thresholds τ (px, those its official evaluation
    reports, plus the paper's main τ), whether D1 is reported (KITTI 2015 only), and the paper's
    inference size (W, H) for networks."""

    name: str
    thresholds: tuple[float, ...]
    main_threshold: float
    d1: bool
    inference_size: tuple[int, int]
    lister: Callable[[Path, Split], list[BenchmarkImage]]
    archives: Mapping[str, str] = field(default_factory=dict)  # file name -> the download that holds it

    def images(self, root: str | Path, split: Split = "val") -> list[BenchmarkImage]:
        """The pairs of ``split`` under ``root``, sorted by name; raises BenchmarkError."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
        root = Path(root)
        if not root.is_dir():
            raise BenchmarkError(f"{self.name}: no such folder {root}")
        images = self.lister(root, split)
        if not images:
            raise BenchmarkError(f"{self.name}: found no image pairs under {root}")
        for image in images:
            for path in (image.left, image.right, *image.files):
                if not path.is_file():
                    archive = self.archives.get(path.name)
                    where = f" It comes with {archive}" if archive else ""
                    if not path.parent.is_dir():
                        where += _FOLDER_HINTS.get(path.parent.name, "")
                    raise BenchmarkError(f"{self.name}: missing {path} (incomplete download?{where})")
        return images


# ---------------------------------------------------------------------------------------------
# File formats
# ---------------------------------------------------------------------------------------------


def _imread(path: Path, flags: int) -> np.ndarray | None:
    with quiet_opencv:  # a broken file gets an error naming it below, not OpenCV's log lines
        return cv2.imread(str(path), flags)


def read_rgb(path: Path) -> np.ndarray:
    """An 8-bit PNG (colour or grayscale) -> (H, W, 3) uint8 RGB."""
    image = _imread(path, cv2.IMREAD_COLOR_RGB)
    if image is None:
        raise BenchmarkError(f"cannot read image {path}")
    return image


def read_kitti_disparity(path: Path) -> np.ndarray:
    """KITTI disparity PNG -> (H, W) float32 pixels, NaN where the stored value is 0."""
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
        what = "unreadable" if raw is None else f"{raw.dtype} with shape {raw.shape}"
        raise BenchmarkError(f"{path}: a KITTI disparity map is a single-channel uint16 PNG, got {what}")
    disparity = raw.astype(np.float32) / 256.0
    disparity[raw == 0] = np.nan
    return disparity


def read_pfm_disparity(path: Path) -> np.ndarray:
    """Middlebury/ETH3D ``disp0GT.pfm`` -> (H, W) float32 pixels, NaN where it is inf or NaN."""
    try:
        disparity = read_pfm_map(path)
    except ValueError as error:
        raise BenchmarkError(f"{path}: {error}") from None
    return np.where(np.isfinite(disparity), disparity, np.float32(np.nan)).astype(np.float32)


def read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """An 8-bit ``mask0nocc.png`` -> (H, W) uint8, checked against the disparity's shape."""
    mask = _imread(path, cv2.IMREAD_UNCHANGED)
    if mask is None or mask.dtype != np.uint8 or mask.ndim != 2:
        what = "unreadable" if mask is None else f"{mask.dtype} with shape {mask.shape}"
        raise BenchmarkError(f"{path}: an occlusion mask is a single-channel 8-bit PNG, got {what}")
    if mask.shape != shape:
        raise BenchmarkError(f"{path} is {mask.shape[1]}x{mask.shape[0]} but its disparity is {shape[1]}x{shape[0]}")
    return mask


def read_calib(path: Path) -> dict[str, str]:
    """Middlebury ``calib.txt`` (``key=value`` lines) -> dict of strings."""
    try:
        text = utf8_text(path.read_bytes(), str(path))
    except YamlError as error:  # the shared check of a text file's bytes, named by its file
        raise BenchmarkError(str(error)) from error
    entries = {}
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise BenchmarkError(f"{path}:{number}: expected key=value, got {line!r}")
        entries[key.strip()] = value.strip()
    return entries


# ---------------------------------------------------------------------------------------------
# KITTI
# ---------------------------------------------------------------------------------------------


def _kitti_truth(files: tuple[Path, ...]) -> GroundTruth:
    occ, noc = (read_kitti_disparity(p) for p in files)
    if occ.shape != noc.shape:
        raise BenchmarkError(f"{files[0]} and {files[1]} differ in size")
    valid = np.isfinite(occ)
    return GroundTruth(occ, valid, valid & np.isfinite(noc))


# KITTI's NNNNNN_10 (and the 9-digit keys of `mfsgen export --format kitti`, a held-out synthetic set)
# Why a whole ground-truth folder may be missing, by its name
_FOLDER_HINTS = {
    name: f" No {name}/ at all: `mfsgen export --format kitti` writes it from an output's occ.png member"
    for name in ("disp_noc_0", "disp_noc")
}
_KITTI_NAME = re.compile(r"\d+_10")


def _image_folders(training: Path, images: tuple[tuple[str, str], ...]) -> tuple[str, str]:
    """The first (left, right) folder pair of ``images`` that ``training`` holds both of (KITTI
    2012's colour pair, else its grayscale one: a download of colored_0 alone falls back to
    image_0 and image_1); BenchmarkError naming what is there and what is missing otherwise."""
    complete = [pair for pair in images if all((training / side).is_dir() for side in pair)]
    if complete:
        return complete[0]
    halves = [pair if (training / pair[0]).is_dir() else pair[::-1] for pair in images]
    found = [f"{there}/ without {missing}/" for there, missing in halves if (training / there).is_dir()]
    wanted = " or ".join(f"{left}/ and {right}/" for left, right in images)
    raise BenchmarkError(f"{training} has {'; '.join(found) or 'none of ' + wanted}: it needs {wanted} (incomplete download?)")


def _kitti(
    images: tuple[tuple[str, str], ...], truth: tuple[str, str], val: tuple[int, ...]
) -> Callable[[Path, Split], list[BenchmarkImage]]:
    """images: the (left, right) folder pairs a download may hold, preferred first."""
    occ_dir, noc_dir = truth

    def lister(root: Path, split: Split) -> list[BenchmarkImage]:
        has_images = any((root / left).is_dir() for left, _ in images)
        training = root if has_images or not (root / "training").is_dir() else root / "training"
        left_dir, right_dir = _image_folders(training, images)
        if split == "val":
            names = [f"{i:06d}_10" for i in val]
        else:  # by KITTI's names: not macOS's ._000000_10.png AppleDouble files a copied archive leaves
            names = sorted(p.stem for p in (training / left_dir).glob("*_10.png") if _KITTI_NAME.fullmatch(p.stem))
        return [
            BenchmarkImage(
                name,
                training / left_dir / f"{name}.png",
                training / right_dir / f"{name}.png",
                (training / occ_dir / f"{name}.png", training / noc_dir / f"{name}.png"),
                _kitti_truth,
            )
            for name in names
        ]

    return lister


# ---------------------------------------------------------------------------------------------
# Middlebury 2014 and ETH3D two-view
# ---------------------------------------------------------------------------------------------


def _pfm_truth(files: tuple[Path, ...]) -> GroundTruth:
    disparity = read_pfm_disparity(files[0])
    mask = read_mask(files[1], disparity.shape)
    valid = np.isfinite(disparity)
    return GroundTruth(disparity, valid, valid & (mask == 255))


def _middlebury_truth(files: tuple[Path, ...]) -> GroundTruth:
    truth = _pfm_truth(files[:2])
    calib = read_calib(files[2])
    height, width = truth.disparity.shape
    for key, actual in (("width", width), ("height", height)):
        if key in calib and calib[key] != str(actual):
            raise BenchmarkError(f"{files[2]} says {key}={calib[key]} but {files[0]} has {key} {actual}")
    try:
        ndisp = float(calib["ndisp"]) if "ndisp" in calib else None
    except ValueError:
        raise BenchmarkError(f"{files[2]}: ndisp={calib['ndisp']!r} is not a number") from None
    if ndisp is not None and not (math.isfinite(ndisp) and ndisp > 0):
        # the disparity range predictions are clipped to: NaN would make every pixel a hole
        raise BenchmarkError(f"{files[2]}: ndisp={calib['ndisp']!r} is not a positive finite number of pixels")
    return GroundTruth(truth.disparity, truth.valid, truth.nonoccluded, ndisp)


def _scene_folder(root: Path) -> Path:
    """The folder holding the scenes: ``root`` itself, or its one ``trainingF|H|Q``, also under
    the ``MiddEval3`` folder the archives unpack to."""
    if (root / "im0.png").is_file():
        raise BenchmarkError(f"{root} is one scene; give the folder that holds the scene folders")
    if (root / "MiddEval3").is_dir() and not any((root / f"training{r}").is_dir() for r in "FHQ"):
        root = root / "MiddEval3"
    resolutions = [root / f"training{r}" for r in "FHQ" if (root / f"training{r}").is_dir()]
    if len(resolutions) > 1:
        raise BenchmarkError(f"{root} holds {', '.join(p.name for p in resolutions)}; give one of them as the root")
    scenes = resolutions[0] if resolutions else root
    full_2014 = next(iter(sorted(scenes.glob("*/disp0.pfm"))), None)
    if full_2014 is not None and not any(scenes.glob("*/disp0GT.pfm")):
        # the 2014 dataset (Adirondack-perfect/...) has neither MiddEval3's scene list nor its occlusion masks
        raise BenchmarkError(
            f"{scenes} holds Middlebury 2014 dataset scenes ({full_2014.parent.name}/disp0.pfm), not MiddEval3; "
            "--benchmark middlebury reads MiddEval3's trainingF|H|Q (MiddEval3-data-F.zip with MiddEval3-GT0-F.zip, "
            "whose scenes hold disp0GT.pfm and mask0nocc.png)"
        )
    return scenes


def _middlebury(root: Path, split: Split) -> list[BenchmarkImage]:
    scenes = _scene_folder(root)
    if split == "val":
        names = list(MIDDLEBURY_TRAINING)
    else:
        names = sorted(p.parent.name for p in scenes.glob("*/im0.png"))
    return [
        BenchmarkImage(
            name,
            scenes / name / "im0.png",
            scenes / name / "im1.png",
            (scenes / name / "disp0GT.pfm", scenes / name / "mask0nocc.png", scenes / name / "calib.txt"),
            _middlebury_truth,
        )
        for name in names
    ]


def _eth3d_folders(root: Path) -> tuple[Path, Path]:
    """(the scene folders of the images, those of the ground truth). The two 7z archives hold
    scene folders without a top folder: unpacked into ``two_view_training/`` and
    ``two_view_training_gt/``, or both into one folder (``--root`` that folder or its parent), whose
    scenes then hold ``disp0GT.pfm`` and ``mask0nocc.png`` beside the images."""
    images = root / "two_view_training"
    if not images.is_dir() and any(root.glob("*/im0.png")):
        images = root
    if not images.is_dir():
        raise BenchmarkError(f"eth3d: missing {images} (incomplete download?)")
    truth = images.parent / "two_view_training_gt"
    if truth.is_dir():
        return images, truth
    if any(images.glob("*/disp0GT.pfm")):
        return images, images
    raise BenchmarkError(
        f"eth3d: missing {truth} (incomplete download? two_view_training_gt.7z unpacks to the scenes' disp0GT.pfm "
        "and mask0nocc.png, into that folder or into the image scenes' own)"
    )


def _eth3d(root: Path, split: Split) -> list[BenchmarkImage]:
    images, truth = _eth3d_folders(root)
    names = list(ETH3D_TRAINING) if split == "val" else sorted(p.parent.name for p in images.glob("*/im0.png"))
    return [
        BenchmarkImage(
            name,
            images / name / "im0.png",
            images / name / "im1.png",
            (truth / name / "disp0GT.pfm", truth / name / "mask0nocc.png"),
            _pfm_truth,
        )
        for name in names
    ]


# Middlebury's and ETH3D's ground truth, which come in an archive of their own
_TRUTH_FILES = ("disp0GT.pfm", "mask0nocc.png")

BENCHMARKS: dict[str, Benchmark] = {
    # KITTI 2015's devkit reports D1 only; bad-τ and EPE are the paper's figures
    "kitti2015": Benchmark(
        "kitti2015", (1, 2, 3), 3, True, (1280, 384),
        _kitti((("image_2", "image_3"),), ("disp_occ_0", "disp_noc_0"), KITTI2015_VAL),
    ),
    # evaluate_stereo.cpp: Out-Noc / Out-All at 2-5 px, Avg-Noc / Avg-All (EPE); no D1
    "kitti2012": Benchmark(
        "kitti2012", (2, 3, 4, 5), 3, False, (1280, 384),
        _kitti((("colored_0", "colored_1"), ("image_0", "image_1")), ("disp_occ", "disp_noc"), KITTI2012_VAL),
    ),
    # the thresholds of Middlebury's and ETH3D's result tables (bad 0.5, 1, 2, 4)
    "middlebury": Benchmark(
        "middlebury", (0.5, 1, 2, 4), 2, False, (1280, 768), _middlebury,
        dict.fromkeys(_TRUTH_FILES, "the ground-truth archive of its resolution, MiddEval3-GT0-F.zip, -H or -Q"),
    ),
    "eth3d": Benchmark(
        "eth3d", (0.5, 1, 2, 4), 1, False, (768, 448), _eth3d, dict.fromkeys(_TRUTH_FILES, "two_view_training_gt.7z")
    ),
}  # fmt: skip


def get_benchmark(name: str) -> Benchmark:
    """The benchmark called ``name``; KeyError lists the known ones."""
    try:
        return BENCHMARKS[name]
    except KeyError:
        raise KeyError(f"unknown benchmark {name!r}; known: {', '.join(BENCHMARKS)}") from None
