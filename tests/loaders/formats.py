"""Test helpers: independent readers of exported files, and a real output with the optional members."""

from __future__ import annotations

import glob
import os
import re
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.photos import photo


def read_pfm(path: Path) -> np.ndarray:
    """An independent PFM reader: three text lines, then float32 rows from the bottom up."""
    data = path.read_bytes()
    header = re.match(rb"(Pf)\n(\d+) (\d+)\n(\S+)\n", data)
    assert header, f"{path} has no single-channel PFM header"
    width, height, scale = int(header.group(2)), int(header.group(3)), float(header.group(4))
    assert scale < 0, "Scene Flow and Middlebury write little-endian (negative scale)"
    body = data[header.end() :]
    assert len(body) == width * height * 4
    return np.frombuffer(body, "<f4").reshape(height, width)[::-1]


def read_png(path: Path) -> np.ndarray:
    """A PNG as Pillow reads it, as the stereo loaders do: (H, W, 3) uint8 RGB, or (H, W) gray."""
    with Image.open(path) as image:
        return np.asarray(image.convert("RGB") if image.mode in ("RGB", "RGBA", "P") else image)


def run_with_optional_members(folder: Path, count: int = 3, size: tuple[int, int] = (320, 200)) -> Path:
    """A real pipeline output of `count` photo-like images of `size` (W, H; 1.9x to the crop:
    within images.max_upscale) with both optional members (occ.png, disp_right.exr) and exact
    disparities; returns its folder."""
    photos = folder / "photos"
    photos.mkdir(parents=True)
    for i in range(count):
        cv2.imwrite(str(photos / f"photo_{i:02d}.png"), photo(i, *size))
    raw = {
        "name": "o",
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(folder / "out"), "samples_per_shard": 2},
        "executor": {"backend": "sequential"},
    }
    settings = ["encode.optional_members=[occ.png, disp_right.exr]", "encode.disparity_precision=exact"]
    assert run(manifest_module.validate(raw, assignments=settings), progress=False)["ok"] == count
    return folder / "out"


def exported_real_output(tmp_path_factory, fmt: str, dest_name: str) -> tuple[Path, dict[str, dict], Path, dict]:
    """A real output with occ.png and disp_right.exr (`run_with_optional_members`, 3 samples),
    its samples by key, its export in format ``fmt`` to a folder ``dest_name``, and the summary."""
    from mfsgen.loaders.export import export
    from mfsgen.loaders.reader import open_dataset

    root = run_with_optional_members(tmp_path_factory.mktemp("optional"), count=3)
    dest = tmp_path_factory.mktemp("export") / dest_name
    summary = export(root, dest, fmt, progress=False)
    return root, {sample["key"]: sample for sample in open_dataset(root)}, dest, summary


# --- Faithful ports of other loaders' file finding and decoding (they cannot be imported here:
# megengine, torch-only research repositories). Each keeps the loader's own globbing, path
# rewriting and decoding calls, and returns what its __getitem__ would read.

CRESTEREO = "https://github.com/megvii-research/CREStereo/blob/ad3a1613bdedd88b93247e5f002cb7c80799762d/dataset.py"
UNIMATCH = "https://github.com/autonomousvision/unimatch/blob/943a99006950ab6c84ea72a72beb147fdd03c19a"
OPENSTEREO = "https://github.com/XiandaGuo/OpenStereo/blob/23d71c92e33ad1f80dfc42bf29f5c6a914d38769/stereo/datasets"


def crestereo_dataset(root: str) -> list[dict[str, np.ndarray]]:
    """CREStereo's CREStereoDataset(root) ({CRESTEREO}#L162-L215): ``glob(root/**/*_left.jpg,
    recursive)``, the other paths from the name's prefix up to its last ``_``, images by
    cv2.imread (BGR: turned to RGB here), both disparities cv2.imread(UNCHANGED) / 32 (a missing
    right one is None there, which fails its ``.astype``)."""
    samples = []
    for left_path in glob.glob(os.path.join(root, "**/*_left.jpg"), recursive=True):
        prefix = left_path[: left_path.rfind("_")]
        images = [cv2.imread(prefix + name, cv2.IMREAD_COLOR) for name in ("_left.jpg", "_right.jpg")]
        disparities = [cv2.imread(prefix + name, cv2.IMREAD_UNCHANGED) for name in ("_left.disp.png", "_right.disp.png")]
        assert all(d is not None for d in disparities), f"{prefix}: CREStereo's loader reads both disparities"
        left, right = (image[..., ::-1] for image in images)
        samples.append({"path": left_path, "left": left, "right": right, "disp": disparities[0].astype(np.float32) / 32})
        samples[-1]["disp_right"] = disparities[1].astype(np.float32) / 32
    return samples


def unimatch_read_img(path: str) -> np.ndarray:
    """unimatch's read_img ({UNIMATCH}/utils/file_io.py#L14-L17): Pillow, RGB, float32."""
    with Image.open(path) as image:
        return np.array(image.convert("RGB")).astype(np.float32)


def unimatch_crestereo(data_dir: str) -> list[dict[str, np.ndarray]]:
    """unimatch's CREStereoDataset(data_dir) ({UNIMATCH}/dataloader/stereo/datasets.py#L513-L534):
    three sorted globs ``data_dir/*/*_left.jpg``, ``*_right.jpg``, ``*_left.disp.png`` of equal
    length zipped; the disparity Pillow / 32 ({UNIMATCH}/utils/file_io.py#L182-L184), inf -> 0."""
    lefts, rights, disparities = (
        sorted(glob.glob(data_dir + pattern)) for pattern in ("/*/*_left.jpg", "/*/*_right.jpg", "/*/*_left.disp.png")
    )
    assert len(lefts) == len(rights) == len(disparities)
    samples = []
    for left, right, disparity in zip(lefts, rights, disparities, strict=True):
        with Image.open(disparity) as image:
            disp = np.array(image).astype(np.float32) / 32.0
        disp[disp == np.inf] = 0
        samples.append({"path": left, "left": unimatch_read_img(left), "right": unimatch_read_img(right), "disp": disp})
    return samples


def unimatch_middlebury2014(data_dir: str) -> list[dict[str, np.ndarray]]:
    """unimatch's Middlebury2014(data_dir) ({UNIMATCH}/dataloader/stereo/datasets.py#L432-L458):
    every entry of data_dir not ending ``.zip`` is a scene, read three times with im1.png,
    im1E.png and im1L.png as the right view; disp0.pfm, inf -> 0 (#L69-L71). Without
    half_resolution (its default halves the three arrays, which changes no file it reads)."""
    samples = []
    for scene in [entry for entry in sorted(os.listdir(data_dir)) if not entry.endswith(".zip")]:
        for data_type in ("", "E", "L"):
            disp = read_pfm(Path(data_dir, scene, "disp0.pfm")).copy()
            disp[disp == np.inf] = 0
            left, right = (os.path.join(data_dir, scene, name) for name in ("im0.png", f"im1{data_type}.png"))
            samples.append({"path": left, "left": unimatch_read_img(left), "right": unimatch_read_img(right), "disp": disp})
    return samples


def openstereo_split(split_file: str) -> list[list[str]]:
    """OpenStereo's DatasetTemplate ({OPENSTEREO}/dataset_template.py#L33-L36): each line of
    DATA_SPLIT's file, stripped and split on single spaces."""
    with open(split_file) as handle:
        return [line.strip().split(" ") for line in handle.readlines()]


def openstereo_dataset(
    kind: str, root: str, split_file: str, right_disp: bool = True, use_noc: bool = False
) -> list[dict[str, np.ndarray]]:
    """OpenStereo's dataset classes' __getitem__, with DATA_PATH `root` and DATA_SPLIT `split_file`
    (RETURN_RIGHT_DISP `right_disp`, where the class has it; KittiDataset's USE_NOC `use_noc`):
    ``os.path.join(root, x)`` for each column, images Pillow RGB float32, then per `kind`:

    * ``crestereo`` ({OPENSTEREO}/crestereo_dataset.py#L19-L67): disparity cv2 UNCHANGED / 32, the
      right one at the disparity's path with every 'left' replaced by 'right';
    * ``sceneflow`` ({OPENSTEREO}/sceneflow_dataset.py#L26-L68): readpfm, no NaN allowed; right one
      by the same replace;
    * ``kitti`` ({OPENSTEREO}/kitti_dataset.py#L19-L40): with USE_NOC the disparity's path has
      'disp_occ' replaced by 'disp_noc' (#L23-L24); Pillow / 256; right one by replacing 'c_0'
      with 'c_1' in that path (#L37);
    * ``middlebury`` ({OPENSTEREO}/middlebury_dataset.py#L17-L38): readpfm, inf -> 0, and
      ``occ_mask = mask0nocc.png (beside im0.png, as L) != 255``.
    """
    samples = []
    for item in openstereo_split(split_file):
        left, right, disp_path = (os.path.join(root, x) for x in item[:3])
        if kind == "kitti" and use_noc:
            disp_path = disp_path.replace("disp_occ", "disp_noc")
        sample = {"path": left, "left": unimatch_read_img(left), "right": unimatch_read_img(right)}
        other = {"crestereo": "right", "sceneflow": "right", "kitti": "c_1"}.get(kind)
        paths = [disp_path] + ([disp_path.replace({"kitti": "c_0"}.get(kind, "left"), other)] if right_disp and other else [])
        for name, path in zip(("disp", "disp_right"), paths, strict=False):
            sample[name] = _openstereo_disparity(kind, path)
        if kind == "middlebury":
            with Image.open(left.replace("im0.png", "mask0nocc.png")) as mask:
                sample["occ_mask"] = np.array(mask.convert("L"), dtype=np.float32) != 255.0
        samples.append(sample)
    return samples


def _openstereo_disparity(kind: str, path: str) -> np.ndarray:
    if kind == "crestereo":
        return cv2.imread(path, cv2.IMREAD_UNCHANGED).astype(np.float32) / 32
    if kind == "kitti":
        with Image.open(path) as image:
            return np.array(image, dtype=np.float32) / 256.0
    disp = read_pfm(Path(path)).astype(np.float32)
    assert not np.isnan(disp).any()
    if kind == "middlebury":
        disp[disp == np.inf] = 0
    return disp


STTR = "https://github.com/mli0603/stereo-transformer/blob/44703b01d59c8accff1d396ec842c3d1b9a8fb9a/dataset"


def sttr_flyingthings(datadir: str) -> list[dict[str, np.ndarray]]:
    """STTR's SceneFlowFlyingThingsDataset(datadir, 'train') ({STTR}/scene_flow.py#L69-L150): the
    folders of ``frame_finalpass/TRAIN/`` and theirs, every entry of their ``left/``, sorted
    (natsorted there: the same order for mfsgen's zero-padded names), paired by position with the
    sorted entries of ``occlusion/TRAIN/left/``; the right view, the right occlusion and the PFMs by
    replacing ``left`` by ``right`` and ``frame_finalpass`` by ``disparity``, ``.png`` by ``.pfm`` in
    the whole path; masks ``astype(bool)``. Then its ``augment`` ({STTR}/preprocess.py#L73-L107),
    without a transformation: ``disp`` above the width or below 0 set to 0, ``occ_mask`` widened by
    the left pixels with x - d < 0 and ``disp`` 0 there (the training target, 0 = none)."""
    directory = os.path.join(datadir, "frame_finalpass", "TRAIN")
    folders = [os.path.join(directory, s, q) for s in os.listdir(directory) for q in os.listdir(os.path.join(directory, s))]
    lefts = sorted(os.path.join(f, "left", name) for f in folders for name in os.listdir(os.path.join(f, "left")))
    occlusion = os.path.join(datadir, "occlusion", "TRAIN", "left")
    masks = sorted(os.path.join(occlusion, name) for name in os.listdir(occlusion))
    samples = []
    for left, occ_left in zip(lefts, masks, strict=True):
        right = left.replace("left", "right")
        arrays = {}
        for name, path in (
            ("left", left),
            ("right", right),
            ("occ_mask", occ_left),
            ("occ_mask_right", occ_left.replace("left", "right")),
        ):
            with Image.open(path) as image:
                arrays[name] = np.array(image)
        sample = {"path": left, "left": arrays["left"][..., :3], "right": arrays["right"][..., :3]}
        sample |= {"occ_mask": arrays["occ_mask"].astype(bool), "occ_mask_right": arrays["occ_mask_right"].astype(bool)}
        disp = read_pfm(Path(left.replace("frame_finalpass", "disparity").replace(".png", ".pfm"))).copy()
        width = disp.shape[-1]
        disp[(disp > width) | (disp < 0)] = 0
        occ = sample["occ_mask"] | (np.arange(width)[None] - disp < 0)
        disp[occ] = 0
        samples.append(sample | {"disp": disp, "trained_occ": occ})
    return samples


def sttr_middlebury(datadir: str) -> list[dict[str, np.ndarray]]:
    """STTR's Middlebury2014Dataset(datadir, 'train') ({STTR}/middlebury.py#L17-L116): every entry
    of datadir is a scene (natsorted) holding im0.png, im1.png, disp0GT.pfm, disp1GT.pfm,
    mask0nocc.png and mask1nocc.png, all opened; the occlusion masks are ``== 128``."""
    samples = []
    for scene in sorted(os.listdir(datadir)):
        folder = Path(datadir, scene)
        arrays = {}
        for name in ("im0.png", "im1.png", "mask0nocc.png", "mask1nocc.png"):
            with Image.open(folder / name) as image:
                arrays[name] = np.array(image)
        samples.append(
            {
                "path": str(folder / "im0.png"),
                "left": arrays["im0.png"][..., :3],
                "right": arrays["im1.png"][..., :3],
                "occ_mask": arrays["mask0nocc.png"] == 128,
                "occ_mask_right": arrays["mask1nocc.png"] == 128,
                "disp": read_pfm(folder / "disp0GT.pfm"),
                "disp_right": read_pfm(folder / "disp1GT.pfm"),
            }
        )
    return samples
