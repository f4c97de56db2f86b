"""The crestereo layout, OpenStereo's split lists and unimatch's Middlebury 2014 reader, each read
by a port of the loader's own file finding and decoding (tests/loaders/formats.py) and compared
with open_dataset's values for every sample; and an export format from a module outside mfsgen/."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.export import export
from mfsgen.loaders.exports.base import right_disparity
from mfsgen.loaders.exports.sceneflow import NO_DISPARITY
from mfsgen.loaders.reader import open_dataset
from tests.helpers.shards import build_output
from tests.loaders.formats import (
    crestereo_dataset,
    openstereo_dataset,
    read_png,
    run_with_optional_members,
    unimatch_crestereo,
    unimatch_middlebury2014,
)

# JPEG at quality 100, 4:4:4: the views differ from the shards' PNGs by a few grey levels.
JPEG_MAX, JPEG_MEAN = 8, 1.0
# CREStereo's disparity PNGs hold round(32 d)
CRESTEREO_STEP = 1 / 32


@pytest.fixture(scope="module")
def output(tmp_path_factory):
    """A real output with both optional members (occ.png, disp_right.exr), and its samples."""
    root = run_with_optional_members(tmp_path_factory.mktemp("optional"), count=3)
    return root, {sample["key"]: sample for sample in open_dataset(root)}


@pytest.fixture(scope="module")
def crestereo(output, tmp_path_factory):
    dest = tmp_path_factory.mktemp("export") / "CREStereo"
    summary = export(output[0], dest, "crestereo", progress=False)
    assert summary["written"] == len(output[1]) and not summary["notes"]
    return dest


def key_of(path: str) -> str:
    """The sample key of an exported file: its scene folder (Middlebury) or its name's first part."""
    name = Path(path).name
    return Path(path).parent.name.removesuffix("-perfect") if name.startswith("im") else name.split("_")[0].split(".")[0]


def check_views(found: dict, sample: dict, jpeg: bool) -> None:
    for view in ("left", "right"):
        error = np.abs(np.asarray(found[view], np.float64) - sample[view])
        if jpeg:
            assert error.max() <= JPEG_MAX and error.mean() < JPEG_MEAN, (view, error.max(), error.mean())
        else:
            assert error.max() == 0, view


def check_crestereo_disparity(stored: np.ndarray, truth: np.ndarray) -> None:
    """round(32 d) / 32, 0 where the output has no disparity (the right view's holes)."""
    valid = np.isfinite(truth) & (truth > 0)
    np.testing.assert_allclose(stored[valid], truth[valid], atol=CRESTEREO_STEP / 2 + 1e-6)
    assert (stored[~valid] == 0).all()


def check_found(found: list[dict], samples: dict, per_sample: int = 1) -> dict:
    """Every sample found (`per_sample` times), none twice more, nothing else; returns found by key."""
    keys = [key_of(item["path"]) for item in found]
    assert sorted(keys) == sorted(list(samples) * per_sample)
    return {key_of(item["path"]): item for item in found}


def test_crestereo_s_own_loader_finds_every_sample_with_its_values(output, crestereo):
    _, samples = output
    for key, found in check_found(crestereo_dataset(str(crestereo)), samples).items():
        check_views(found, samples[key], jpeg=True)
        check_crestereo_disparity(found["disp"], samples[key]["disparity"])
        check_crestereo_disparity(found["disp_right"], samples[key]["disparity_right"])


def test_unimatch_s_crestereo_dataset_finds_every_sample_with_its_values(output, crestereo):
    _, samples = output
    for key, found in check_found(unimatch_crestereo(str(crestereo)), samples).items():
        check_views(found, samples[key], jpeg=True)
        check_crestereo_disparity(found["disp"], samples[key]["disparity"])


def test_openstereo_s_crestereo_dataset_reads_the_split_list(output, crestereo):
    _, samples = output
    found = openstereo_dataset("crestereo", str(crestereo), str(crestereo / "openstereo_train.txt"))
    for key, item in check_found(found, samples).items():
        check_views(item, samples[key], jpeg=True)
        check_crestereo_disparity(item["disp"], samples[key]["disparity"])
        check_crestereo_disparity(item["disp_right"], samples[key]["disparity_right"])


@pytest.mark.parametrize(
    ("fmt", "kind", "lists"),
    [
        ("sceneflow", "sceneflow", ["openstereo_train_cleanpass.txt", "openstereo_train_finalpass.txt"]),
        ("kitti", "kitti", ["openstereo_train.txt"]),
        ("middlebury", "middlebury", ["openstereo_train_F.txt"]),
    ],
)
def test_openstereo_reads_the_split_lists_of_other_formats(output, tmp_path, fmt, kind, lists):
    root, samples = output
    export(root, tmp_path / fmt, fmt, progress=False)
    for name in lists:
        found = openstereo_dataset(kind, str(tmp_path / fmt), str(tmp_path / fmt / name), right_disp=kind != "middlebury")
        for key, item in check_found(found, samples).items():
            sample = samples[key]
            check_views(item, sample, jpeg=False)
            if kind == "kitti":
                np.testing.assert_allclose(item["disp"], sample["disparity"], atol=0.5 / 256 + 1e-6)
                np.testing.assert_allclose(item["disp_right"], sample["disparity_right"], atol=0.5 / 256 + 1e-6)
            else:
                np.testing.assert_array_equal(item["disp"], sample["disparity"])
            if kind == "sceneflow":  # 1e9 where the right view has none (0 in the member)
                right = sample["disparity_right"]
                np.testing.assert_array_equal(item["disp_right"], np.where(right > 0, right, NO_DISPARITY))
            if kind == "middlebury":
                np.testing.assert_array_equal(item["occ_mask"], sample["occluded"])


def test_openstereo_s_kitti_dataset_with_use_noc_reads_both_non_occluded_disparities(output, tmp_path):
    """KittiDataset with USE_NOC and RETURN_RIGHT_DISP reads disp_noc_0 and, by replacing 'c_0'
    with 'c_1' in that path, disp_noc_1 (OpenStereo's kitti_dataset.py#L23-L38,
    https://github.com/XiandaGuo/OpenStereo/blob/23d71c92e33ad1f80dfc42bf29f5c6a914d38769/stereo/datasets)."""
    root, samples = output
    export(root, tmp_path / "kitti", "kitti", progress=False)
    found = openstereo_dataset("kitti", str(tmp_path / "kitti"), str(tmp_path / "kitti" / "openstereo_train.txt"), use_noc=True)
    for key, item in check_found(found, samples).items():
        sample = samples[key]
        visible = ~sample["occluded"]
        assert (item["disp"][sample["occluded"]] == 0).all()
        np.testing.assert_allclose(item["disp"][visible], sample["disparity"][visible], atol=0.5 / 256 + 1e-6)
        # the right view's pixels with a disparity are all seen by the left view: disp_noc_1 is disp_occ_1
        np.testing.assert_allclose(item["disp_right"], sample["disparity_right"], atol=0.5 / 256 + 1e-6)


def test_openstereo_middlebury_lists_name_each_level_s_own_files(output, tmp_path):
    root, samples = output
    export(root, tmp_path / "mb", "middlebury", progress=False)
    for level in "HQ":
        found = openstereo_dataset("middlebury", str(tmp_path / "mb"), str(tmp_path / "mb" / f"openstereo_train_{level}.txt"))
        for key, item in check_found(found, samples).items():
            assert f"training{level}/" in item["path"]
            assert item["disp"].shape == item["left"].shape[:2] == item["occ_mask"].shape
            assert item["disp"].shape[1] == round(samples[key]["disparity"].shape[1] * {"H": 0.5, "Q": 0.25}[level])


def test_unimatch_s_middlebury2014_takes_only_scenes_for_scenes(output, tmp_path):
    root, samples = output
    dest = tmp_path / "Middlebury2014"
    export(root, dest, "middlebury2014", progress=False)
    found = unimatch_middlebury2014(str(dest / "train"))  # its data_dir holds the scene folders
    for item in found:
        sample = samples[key_of(item["path"])]
        check_views(item, sample, jpeg=False)
        np.testing.assert_array_equal(item["disp"], sample["disparity"])
    check_found(found, samples, per_sample=3)  # im1, im1E, im1L: one rendering, hard-linked
    scene = dest / "train" / f"{next(iter(samples))}-perfect"
    assert os.path.samefile(scene / "im1E.png", scene / "im1.png") and os.path.samefile(scene / "im1L.png", scene / "im1.png")


def test_no_export_leaves_a_file_where_a_loader_lists_samples(output, tmp_path):
    """Every folder a loader lists (scene folders, shard groups) holds only samples' files or folders."""
    root, samples = output
    listed = {
        "crestereo": ("*",),
        "middlebury": ("training*",),
        "middlebury2014": ("train",),
        "kitti": ("training/*",),
        "sceneflow": ("frames_*/TRAIN/*/*/*",),
        "foundationstereo": ("*/dataset/data/*/*",),
        "sttr": ("frame_finalpass/TRAIN/*/*/*", "occlusion/TRAIN/*"),  # STTR pairs the two listings by position
    }
    for fmt, patterns in listed.items():
        dest = tmp_path / fmt
        export(root, dest, fmt, progress=False)
        for folder in (path for pattern in patterns for path in dest.glob(pattern) if path.is_dir()):
            for entry in folder.iterdir():
                assert key_of(str(entry / "im0.png" if entry.is_dir() else entry)) in samples or entry.suffix == ".zip", entry


def test_the_computed_right_disparity_is_the_synthesis_warp_s(output):
    """right_disparity() from the left view and disparity equals the stored disp_right.exr (exact precision)."""
    _, samples = output
    for sample in samples.values():
        discontinuity = sample["provenance"]["settings"]["discontinuity"]
        computed = right_disparity(sample["left"], sample["disparity"], discontinuity)
        stored = sample["disparity_right"]
        np.testing.assert_array_equal(np.nan_to_num(computed, nan=0.0), stored)


def test_crestereo_without_right_disparity_computes_it_for_crestereo_s_loader(tmp_path):
    built = build_output(tmp_path / "plain", n=3)
    summary = export(built.root, tmp_path / "cre", "crestereo", progress=False)
    assert summary["written"] == 3
    assert len(summary["notes"]) == 1 and "computed from the left one" in summary["notes"][0]
    assert "run its manifest with --set 'encode.optional_members=[disp_right.exr]' into another --out" in summary["notes"][0]
    samples = {sample["key"]: sample for sample in open_dataset(built.root)}
    for key, found in check_found(crestereo_dataset(str(tmp_path / "cre")), samples).items():
        sample = samples[key]
        check_crestereo_disparity(found["disp"], sample["disparity"])
        expected = right_disparity(sample["left"], sample["disparity"], sample["provenance"]["settings"]["discontinuity"])
        check_crestereo_disparity(found["disp_right"], np.nan_to_num(expected, nan=0.0))
        assert (found["disp_right"] > 0).mean() > 0.5


def test_an_export_format_from_a_module_outside_mfsgen(output, tmp_path):
    root, samples = output
    dest = tmp_path / "flat"
    fmt = "tests.loaders.custom_format:PerSampleFolders"
    result = CliRunner().invoke(main, ["export", str(root), "--format", fmt, str(dest), "--no-progress", "--jobs", "2"])
    assert result.exit_code == 0, result.output
    assert (dest / "samples.txt").read_text().split() == sorted(samples)
    for key, sample in samples.items():
        np.testing.assert_array_equal(read_png(dest / key / "left.png"), sample["left"])
        stored = cv2.imread(str(dest / key / "disparity_x64.png"), cv2.IMREAD_UNCHANGED) / 64.0
        np.testing.assert_allclose(stored, sample["disparity"], atol=1 / 128 + 1e-6)
    again = CliRunner().invoke(main, ["export", str(root), "--format", fmt, str(dest), "--no-progress"])
    assert again.exit_code == 0 and f"0 samples written, {len(samples)} already complete" in again.output
    bad = CliRunner().invoke(main, ["export", str(root), "--format", "tests.loaders.custom_format:Nothing", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "cannot be imported" in bad.output
    # a format's record names it by its class, whatever `name` it gives itself: one named "kitti"
    # resumed a KITTI export's DEST, the two layouts mixed under the record "kitti"
    kitti = tmp_path / "kitti"
    assert CliRunner().invoke(main, ["export", str(root), "--format", "kitti", str(kitti), "--no-progress"]).exit_code == 0
    mixed = ["export", str(root), "--format", "tests.loaders.custom_format:NamedLikeKitti", str(kitti), "--no-progress"]
    refused = CliRunner().invoke(main, mixed)
    assert refused.exit_code == 1 and "holds a kitti export of" in refused.output, refused.output
    assert not any(kitti.glob("*/left.png"))
    assert json.loads((dest / "mfsgen_export.json").read_text())["format"] == fmt
