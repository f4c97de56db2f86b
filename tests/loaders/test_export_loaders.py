"""`mfsgen export` read by the published stereo loaders, with only their root argument set.

torchvision, RAFT-Stereo and IGEV-Stereo cannot be imported here (torchvision pins one torch
build; the others are research repositories), so each loader's paths are restated from its source
(glob patterns and path rewrites, with links to the lines) and the export is checked to satisfy
them: the loader finds every sample (never 0), the files it pairs belong together, and the values
it would read are the output's (pixels identical, disparities exact in PFM, within 1/512 px in
KITTI's 16-bit PNG, validity masks right).
"""

from __future__ import annotations

import os
from glob import glob
from pathlib import Path

import numpy as np
import pytest

from mfsgen.loaders.export import ExportError, export
from mfsgen.loaders.exports.base import right_disparity
from mfsgen.loaders.exports.sceneflow import NO_DISPARITY
from mfsgen.loaders.reader import open_dataset
from tests.loaders.formats import read_pfm, read_png, run_with_optional_members

TORCHVISION = "https://github.com/pytorch/vision/blob/v0.29.1/torchvision/datasets/_stereo_matching.py"
RAFT = "https://github.com/princeton-vl/RAFT-Stereo/blob/6068c1a26f84f8132de10f60b2bc0ce61568e085/core"
IGEV = "https://github.com/gangweix/IGEV/blob/4a3d937aab788b3ff3ed49b7b5c81340ab46a5eb/IGEV-Stereo/core"
PSMNET = "https://github.com/JiaRenChang/PSMNet/blob/87ac9093afbf6545c093bd9d26c5ffd66e49a7b8/dataloader"


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    """A real output with both optional members, and its samples as the reader decodes them."""
    root = run_with_optional_members(tmp_path_factory.mktemp("optional"))
    dataset = open_dataset(root)
    return root, {sample["key"]: sample for sample in dataset}


def pairs(left_pattern: str, right_pattern: str) -> list[tuple[str, str]]:
    """torchvision's `_scan_pairs` rule ({TORCHVISION}#L70-L90): both sorted globs non-empty and as long."""
    left, right = sorted(glob(left_pattern)), sorted(glob(right_pattern))
    assert left and right and len(left) == len(right), (left_pattern, len(left), right_pattern, len(right))
    return list(zip(left, right, strict=True))


def key_of(path: str) -> str:
    """The sample key a file belongs to: its name (Scene Flow, KITTI's *_10) or its scene folder (Middlebury)."""
    path = Path(path)
    if path.stem.startswith(("im0", "im1", "disp0", "disp1")):
        return path.parent.name.removesuffix("-perfect")
    return path.stem.removesuffix("_10")


# --- torchvision ------------------------------------------------------------------------------


def torchvision_sceneflow(root: Path, pass_name: str = "clean") -> list[tuple[str, ...]]:
    """SceneFlowStereo(root, variant="FlyingThings3D", pass_name): {TORCHVISION}#L886-L911.
    root/SceneFlow/FlyingThings3D/<pass>/*/*/*/{left,right}/*.png with
    root/.../disparity/*/*/*/{left,right}/*.pfm."""
    base = root / "SceneFlow" / "FlyingThings3D"
    passes = {"clean": ["frames_cleanpass"], "final": ["frames_finalpass"], "both": ["frames_cleanpass", "frames_finalpass"]}
    samples = []
    for name in passes[pass_name]:
        images = pairs(str(base / name / "*/*/*/left/*.png"), str(base / name / "*/*/*/right/*.png"))
        disparities = pairs(str(base / "disparity/*/*/*/left/*.pfm"), str(base / "disparity/*/*/*/right/*.pfm"))
        assert len(images) == len(disparities)
        samples += [(*image, *disparity) for image, disparity in zip(images, disparities, strict=True)]
    return samples


def torchvision_kitti2015(root: Path) -> list[tuple[str, ...]]:
    """Kitti2015Stereo(root, split="train"): {TORCHVISION}#L336-L343, disparity PNG / 256 (#L353)."""
    base = root / "Kitti2015" / "training"
    images = pairs(str(base / "image_2/*.png"), str(base / "image_3/*.png"))
    disparities = pairs(str(base / "disp_occ_0/*.png"), str(base / "disp_occ_1/*.png"))
    assert len(images) == len(disparities)
    return [(*image, *disparity) for image, disparity in zip(images, disparities, strict=True)]


# Middlebury2014Stereo.splits["train"] ({TORCHVISION}#L433-L444): the train folder must hold an
# entry starting with one of these ({TORCHVISION}#L516-L522).
MIDDLEBURY2014_TRAIN = ("Adirondack", "Jadeplant", "Motorcycle", "Piano", "Pipes", "Playroom", "Playtable", "Recycle")
MIDDLEBURY2014_TRAIN += ("Shelves", "Vintage")


def torchvision_middlebury2014(root: Path) -> list[tuple[str, ...]]:
    """Middlebury2014Stereo(root, split="train", calibration="perfect"): {TORCHVISION}#L509-L541."""
    base = root / "Middlebury2014" / "train"
    assert base.exists()
    assert any(entry.startswith(s) for entry in os.listdir(base) for s in MIDDLEBURY2014_TRAIN)
    images = pairs(str(base / "*-perfect/im0.png"), str(base / "*-perfect/im1.png"))
    disparities = pairs(str(base / "*-perfect/disp0.pfm"), str(base / "*-perfect/disp1.pfm"))
    return [(*image, *disparity) for image, disparity in zip(images, disparities, strict=True)]


def torchvision_middlebury_disparity(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Middlebury2014Stereo._read_disparity ({TORCHVISION}#L570-L577): |d|, inf -> 0, valid d > 0."""
    disparity = np.abs(read_pfm(Path(path))).copy()
    disparity[disparity == np.inf] = 0
    return disparity, disparity > 0


# --- RAFT-Stereo and IGEV-Stereo --------------------------------------------------------------


def raft_style_sceneflow(things: Path, dstype: str) -> list[tuple[str, str, str]]:
    """FlyingThings3D as RAFT-Stereo ({RAFT}/stereo_datasets.py#L141-L143) and IGEV-Stereo
    ({IGEV}/stereo_datasets.py#L144-L146) list it: <things>/<dstype>/TRAIN/*/*/left/*.png, the
    right image by replacing 'left' with 'right' in the whole path, the disparity by replacing
    dstype with 'disparity' and '.png' with '.pfm'. RAFT's <things> is root/FlyingThings3D,
    IGEV's is its root."""
    lefts = sorted(glob(str(things / dstype / "TRAIN/*/*/left/*.png")))
    return [(p, p.replace("left", "right"), p.replace(dstype, "disparity").replace(".png", ".pfm")) for p in lefts]


def raft_kitti(root: Path) -> list[tuple[str, str, str]]:
    """KITTI(root="datasets/KITTI"): {RAFT}/stereo_datasets.py#L251-L253."""
    lists = [sorted(glob(str(root / "training" / sub / "*_10.png"))) for sub in ("image_2", "image_3", "disp_occ_0")]
    assert len({len(items) for items in lists}) == 1
    return list(zip(*lists, strict=True))


def igev_kitti(root_15: Path) -> list[tuple[str, str, str]]:
    """KITTI of IGEV-Stereo ({IGEV}/stereo_datasets.py#L254-L262): hard-coded roots; with
    ``root_15`` patched to the export (and ``root_12`` to a folder without KITTI 2012) it lists
    root_15/training/{image_2,image_3,disp_occ_0}/*_10.png."""
    return raft_kitti(root_15)


def psmnet_kitti2015(filepath: str) -> list[tuple[str, str, str]]:
    """PSMNet's KITTIloader2015.dataloader(filepath) ({PSMNET}/KITTIloader2015.py#L19-L31): the
    names in filepath + 'image_2/' containing '_10', the first 160 for training, the rest for
    validation; paths by string concatenation (filepath ends with a slash)."""
    names = [name for name in os.listdir(filepath + "image_2/") if name.find("_10") > -1]
    return [(filepath + "image_2/" + n, filepath + "image_3/" + n, filepath + "disp_occ_0/" + n) for n in names]


def raft_middlebury(root: Path, split: str) -> list[tuple[str, str, str]]:
    """Middlebury(root="datasets/Middlebury", split): {RAFT}/stereo_datasets.py#L272-L277: the
    scenes of root/MiddEval3/trainingF/* that official_train.txt lists, read from training<split>."""
    names = [os.path.basename(p) for p in glob(str(root / "MiddEval3/trainingF/*"))]
    listed = (root / "MiddEval3/official_train.txt").read_text().splitlines()
    names = [n for n in names if any(s in n.split("/") for s in listed)]
    samples = [
        tuple(str(root / "MiddEval3" / f"training{split}" / n / f) for f in ("im0.png", "im1.png", "disp0GT.pfm")) for n in names
    ]
    assert samples
    return sorted(samples)


def igev_middlebury(root: Path, split: str) -> list[tuple[str, str, str]]:
    """Middlebury(root="/data/Middlebury", split) of IGEV-Stereo ({IGEV}/stereo_datasets.py#L273-L283):
    scene names from root/trainingH/*, files from root/training<split>/<name>."""
    names = [os.path.basename(p) for p in glob(str(root / "trainingH/*"))]
    samples = [tuple(str(root / f"training{split}" / n / f) for f in ("im0.png", "im1.png", "disp0GT.pfm")) for n in names]
    assert samples
    return sorted(samples)


def middlebury_disparity(path: str) -> tuple[np.ndarray, np.ndarray]:
    """readDispMiddlebury of both ({RAFT}/utils/frame_utils.py#L156-L164, {IGEV}/utils/frame_utils.py#L156-L164):
    disp0GT.pfm, valid = mask0nocc.png == 255 (the file must exist and have a 255)."""
    nocc = Path(path.replace("disp0GT.pfm", "mask0nocc.png"))
    assert nocc.exists()
    valid = read_png(nocc) == 255
    assert valid.any()
    return read_pfm(Path(path)), valid


# --- checks -----------------------------------------------------------------------------------


def check_pair(samples: dict, left: str, right: str) -> dict:
    """The two images are the left and right view of one sample; returns that sample."""
    sample = samples[key_of(left)]
    assert key_of(right) == key_of(left)
    np.testing.assert_array_equal(read_png(Path(left)), sample["left"])
    np.testing.assert_array_equal(read_png(Path(right)), sample["right"])
    return sample


def test_sceneflow_is_found_by_torchvision_raft_and_igev(output, tmp_path):
    root, samples = output
    things = tmp_path / "SceneFlow" / "FlyingThings3D"  # torchvision's root is tmp_path
    export(root, things, "sceneflow", progress=False)
    for pass_name in ("clean", "final", "both"):
        found = torchvision_sceneflow(tmp_path, pass_name)
        assert len(found) == len(samples) * (2 if pass_name == "both" else 1)
        for left, right, disparity, disparity_right in found:
            sample = check_pair(samples, left, right)
            assert key_of(disparity) == key_of(disparity_right) == sample["key"]
            np.testing.assert_array_equal(np.abs(read_pfm(Path(disparity))), sample["disparity"])
            right = sample["disparity_right"]  # 1e9 where the right view has none (0 in the member)
            np.testing.assert_array_equal(np.abs(read_pfm(Path(disparity_right))), np.where(right > 0, right, NO_DISPARITY))
    # RAFT-Stereo: root/FlyingThings3D, default dstype frames_cleanpass; IGEV-Stereo: root itself, frames_finalpass
    for things_root, dstype in ((things, "frames_cleanpass"), (things, "frames_finalpass")):
        found = raft_style_sceneflow(things_root, dstype)
        assert len(found) == len(samples)
        for left, right, disparity in found:
            sample = check_pair(samples, left, right)
            np.testing.assert_array_equal(read_pfm(Path(disparity)), sample["disparity"])
            assert (read_pfm(Path(disparity)) < 512).all()  # RAFT's validity rule
    # IGEV also adds Monkaa and Driving from the same root ({IGEV}/stereo_datasets.py#L165, #L180): nothing there
    assert not glob(str(things / "frames_finalpass/TRAIN/*/left/*.png"))
    assert not glob(str(things / "frames_finalpass/TRAIN/*/*/*/left/*.png"))
    # the clean pass is the final pass's files, hard-linked
    clean, final = found[0][0].replace("frames_finalpass", "frames_cleanpass"), found[0][0]
    assert os.path.samefile(clean, final)


def test_kitti_is_found_by_torchvision_raft_and_igev(output, tmp_path):
    root, samples = output
    dest = tmp_path / "Kitti2015"  # torchvision's root is tmp_path; RAFT's and IGEV's root_15 the export
    export(root, dest, "kitti", progress=False)
    for left, right, disparity, disparity_right in torchvision_kitti2015(tmp_path):
        sample = check_pair(samples, left, right)
        for path, truth in ((disparity, sample["disparity"]), (disparity_right, sample["disparity_right"])):
            stored = read_png(Path(path)) / 256.0  # torchvision's reader
            np.testing.assert_allclose(stored, truth, atol=0.5 / 256 + 1e-6)
            np.testing.assert_array_equal(stored > 0, truth > 0)  # right view: 0 = no disparity, in both
    for lister in (raft_kitti, igev_kitti, lambda root: psmnet_kitti2015(f"{root}/training/")):
        found = lister(dest)
        assert len(found) == len(samples)
        for left, right, disparity in found:
            sample = check_pair(samples, left, right)
            np.testing.assert_allclose(read_png(Path(disparity)) / 256.0, sample["disparity"], atol=0.5 / 256 + 1e-6)


def test_middlebury2014_is_found_by_torchvision(output, tmp_path):
    root, samples = output
    export(root, tmp_path / "Middlebury2014", "middlebury2014", progress=False)
    found = torchvision_middlebury2014(tmp_path)
    assert len(found) == len(samples)
    for left, right, disparity, disparity_right in found:
        sample = check_pair(samples, left, right)
        values, valid = torchvision_middlebury_disparity(disparity)
        np.testing.assert_array_equal(values, sample["disparity"])
        assert valid.all()
        values, valid = torchvision_middlebury_disparity(disparity_right)
        np.testing.assert_array_equal(values, sample["disparity_right"])
        np.testing.assert_array_equal(valid, sample["disparity_right"] > 0)


def test_middlebury_is_found_by_raft_and_igev_at_every_level(output, tmp_path):
    root, samples = output
    dest = tmp_path / "MiddEval3"  # RAFT-Stereo's root is tmp_path, IGEV-Stereo's the export
    export(root, dest, "middlebury", progress=False)
    for split, factor in (("F", 1), ("H", 2), ("Q", 4)):
        raft, igev = raft_middlebury(tmp_path, split), igev_middlebury(dest, split)
        assert raft == igev and len(raft) == len(samples)
        for left, right, disparity in raft:
            sample = samples[key_of(left)]
            values, valid = middlebury_disparity(disparity)
            assert np.isfinite(values[valid]).all()  # every pixel the loss sees has a disparity
            height, width = sample["disparity"].shape
            assert values.shape == (round(height / factor), round(width / factor))
            if factor == 1:
                np.testing.assert_array_equal(read_png(Path(left)), sample["left"])
                np.testing.assert_array_equal(read_png(Path(right)), sample["right"])
                np.testing.assert_array_equal(values, sample["disparity"])
                np.testing.assert_array_equal(valid, ~sample["occluded"])
                continue
            # a downsampled level: the disparity is the full one scaled by 1/factor
            full = sample["disparity"][factor // 2 :: factor, factor // 2 :: factor][: values.shape[0], : values.shape[1]]
            interior = valid[: full.shape[0], : full.shape[1]]
            error = np.abs(values[: full.shape[0], : full.shape[1]] - full / factor)[interior]
            assert np.median(error) < 0.25 and valid.mean() > 0.5
            image = read_png(Path(left)).astype(float)
            assert image.shape[:2] == values.shape
            assert np.abs(image.mean() - sample["left"].mean()) < 1.0


def test_without_the_right_disparity_member_it_is_computed_and_the_loaders_find_every_sample(tmp_path):
    from tests.helpers.shards import build_output

    built = build_output(tmp_path / "plain", n=2)  # written without optional members
    samples = {sample["key"]: sample for sample in open_dataset(built.root)}
    summary = export(built.root, tmp_path / "Middlebury2014", "middlebury2014", progress=False)
    assert summary["written"] == 2 and len(summary["notes"]) == 1
    assert "computed" in summary["notes"][0] and "'encode.optional_members=[disp_right.exr]'" in summary["notes"][0]
    assert len(torchvision_middlebury2014(tmp_path)) == 2
    export(built.root, tmp_path / "SceneFlow" / "FlyingThings3D", "sceneflow", progress=False)
    for left, right, disparity, disparity_right in torchvision_sceneflow(tmp_path):
        sample = check_pair(samples, left, right)
        np.testing.assert_array_equal(read_pfm(Path(disparity)), sample["disparity"])
        discontinuity = sample["provenance"]["settings"]["discontinuity"]
        computed = right_disparity(sample["left"], sample["disparity"], discontinuity)
        np.testing.assert_array_equal(read_pfm(Path(disparity_right)), np.nan_to_num(computed, nan=NO_DISPARITY))
    export(built.root, tmp_path / "Kitti2015", "kitti", progress=False)
    assert len(torchvision_kitti2015(tmp_path)) == 2


def test_an_unknown_format_is_refused(tmp_path):
    from tests.helpers.shards import build_output

    built = build_output(tmp_path / "plain", n=1)
    with pytest.raises(ExportError, match="unknown export format 'pfm'; formats: sceneflow, kitti"):
        export(built.root, tmp_path / "x", "pfm", progress=False)
    with pytest.raises(ExportError, match="for one of your own; did you mean `kitti`"):
        export(built.root, tmp_path / "x", "KITTI", progress=False)  # letter case, or kitti2015
