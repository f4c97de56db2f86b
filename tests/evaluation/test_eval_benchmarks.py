"""Benchmark and prediction readers on folders laid out as the benchmarks ship them."""

from __future__ import annotations

import shutil
import struct

import cv2
import numpy as np
import pytest

from mfsgen.common.codecs import decode_pfm, encode_exr, encode_pfm
from mfsgen.evaluation.benchmarks import (
    ETH3D_TRAINING,
    KITTI2012_VAL,
    KITTI2015_VAL,
    MIDDLEBURY_TRAINING,
    BenchmarkError,
    get_benchmark,
)
from mfsgen.evaluation.predictions import (
    PredictionError,
    find_prediction,
    read_prediction,
)
from tests.evaluation.benchmark_folders import (
    SIZE,
    write_eth3d,
    write_kitti,
    write_middlebury,
)


def assert_truth(image, disparity, nonoccluded):
    truth = image.ground_truth()
    np.testing.assert_array_equal(truth.valid, np.isfinite(disparity))
    np.testing.assert_allclose(truth.disparity[truth.valid], disparity[np.isfinite(disparity)], rtol=0, atol=1e-6)
    assert np.isnan(truth.disparity[~truth.valid]).all()
    np.testing.assert_array_equal(truth.nonoccluded, nonoccluded & np.isfinite(disparity))


def test_encode_pfm_writes_the_bytes_middlebury_ships():
    values = np.array([[1.0, 2.0], [3.0, np.inf]], np.float32)
    expected = b"Pf\n2 2\n-1\n" + struct.pack("<4f", 3.0, np.inf, 1.0, 2.0)  # bottom row first
    assert encode_pfm(values) == expected
    np.testing.assert_array_equal(decode_pfm(expected), values)


@pytest.mark.parametrize("year", [2015, 2012])
def test_kitti_validation_split_reads_uint16_disparities(tmp_path, year):
    indices = KITTI2015_VAL if year == 2015 else KITTI2012_VAL
    truths = write_kitti(tmp_path, year, [*indices, 0, 2])  # two training pairs outside the split
    bench = get_benchmark(f"kitti{year}")
    images = bench.images(tmp_path, "val")
    assert [im.name for im in images] == [f"{i:06d}_10" for i in indices]
    assert len(bench.images(tmp_path / "training", "all")) == len(indices) + 2  # the root may be training/
    assert_truth(images[0], *truths[images[0].name])
    assert images[0].read_left().shape == (SIZE[1], SIZE[0], 3)


def test_kitti_all_pairs_skip_files_not_named_as_kitti_names_them(tmp_path):
    # data_scene_flow.zip's other folders, and what macOS and unpacking leave behind
    write_kitti(tmp_path, 2015, [0, 4])
    for folder in ("disp_occ_1", "disp_noc_1", "obj_map", "viz_flow_occ"):
        (tmp_path / "training" / folder).mkdir()
        cv2.imwrite(str(tmp_path / "training" / folder / "000000_10.png"), np.zeros((SIZE[1], SIZE[0]), np.uint8))
    (tmp_path / "training/image_2/._000000_10.png").write_bytes(b"\0\5\x16\7Mac OS X")  # AppleDouble
    (tmp_path / "training/image_2/.DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (tmp_path / "training/image_2/000000_10 (copy)_10.png").write_bytes(b"")
    (tmp_path / "README.txt").write_text("KITTI")
    images = get_benchmark("kitti2015").images(tmp_path, "all")
    assert [im.name for im in images] == ["000000_10", "000004_10"]


def test_kitti_pairs_of_any_number_of_digits_are_found(tmp_path):
    """`mfsgen export --format kitti` names pairs by the 9-digit sample key: a held-out synthetic
    set evaluates (it was 'found no image pairs')."""
    write_kitti(tmp_path, 2015, [0, 4])
    for path in sorted((tmp_path / "training").glob("*/0000*_10.png")):
        path.rename(path.with_name(f"000{path.name}"))
    images = get_benchmark("kitti2015").images(tmp_path, "all")
    assert [im.name for im in images] == ["000000000_10", "000000004_10"]


def test_kitti_missing_file_is_named(tmp_path):
    write_kitti(tmp_path, 2015, KITTI2015_VAL)
    (tmp_path / "training/disp_noc_0/000049_10.png").unlink()
    with pytest.raises(BenchmarkError, match="missing .*disp_noc_0/000049_10.png"):
        get_benchmark("kitti2015").images(tmp_path)


def test_kitti_rejects_an_8_bit_disparity(tmp_path):
    write_kitti(tmp_path, 2015, [1])
    path = tmp_path / "training/disp_occ_0/000001_10.png"
    cv2.imwrite(str(path), np.ones((SIZE[1], SIZE[0]), np.uint8))
    image = get_benchmark("kitti2015").images(tmp_path, "all")[0]
    with pytest.raises(BenchmarkError, match="uint16"):
        image.ground_truth()


def test_middlebury_fifteen_training_scenes(tmp_path):
    truths = write_middlebury(tmp_path, MIDDLEBURY_TRAINING)
    bench = get_benchmark("middlebury")
    for root in (tmp_path, tmp_path / "trainingQ"):  # MiddEval3/ or MiddEval3/trainingQ
        images = bench.images(root)
        assert [im.name for im in images] == list(MIDDLEBURY_TRAINING)
    assert len(MIDDLEBURY_TRAINING) == 15 and "MotorcycleE" in MIDDLEBURY_TRAINING
    image = next(im for im in images if im.name == "Motorcycle")
    assert_truth(image, *truths["Motorcycle"])  # 128 (occluded) is valid but not non-occluded


def test_middlebury_incomplete_download_and_ambiguous_root(tmp_path):
    write_middlebury(tmp_path, MIDDLEBURY_TRAINING)
    (tmp_path / "trainingQ/Piano/mask0nocc.png").unlink()
    with pytest.raises(BenchmarkError, match="missing .*trainingQ/Piano/mask0nocc.png"):
        get_benchmark("middlebury").images(tmp_path)
    (tmp_path / "trainingQ/Piano/im0.png").unlink()  # all: the pairs that are there, with their GT
    assert len(get_benchmark("middlebury").images(tmp_path, "all")) == 14
    write_middlebury(tmp_path, ["Teddy"], resolution="H")
    with pytest.raises(BenchmarkError, match="trainingH, trainingQ"):
        get_benchmark("middlebury").images(tmp_path, "all")


def test_middlebury_root_may_be_where_the_archives_unpack(tmp_path):
    # MiddEval3-data-F.zip and MiddEval3-GT0-F.zip unpack to MiddEval3/trainingF (and testF)
    write_middlebury(tmp_path / "MiddEval3", ["Teddy", "Piano"], resolution="F")
    (tmp_path / "MiddEval3/testF/Australia").mkdir(parents=True)
    (tmp_path / "MiddEval3/trainingF/.DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (tmp_path / "MiddEval3/official_train.txt").write_text("Teddy\nPiano\n")
    for root in (tmp_path, tmp_path / "MiddEval3", tmp_path / "MiddEval3/trainingF"):
        assert [im.name for im in get_benchmark("middlebury").images(root, "all")] == ["Piano", "Teddy"]
    (tmp_path / "MiddEval3/trainingF/Teddy/disp0GT.pfm").unlink()  # the GT0 archive not unpacked
    with pytest.raises(BenchmarkError, match=r"missing .*Teddy/disp0GT.pfm \(incomplete download\? It comes with .*GT0-F.zip"):
        get_benchmark("middlebury").images(tmp_path, "all")


@pytest.mark.parametrize("split", ["val", "all"])
def test_middlebury_2014_dataset_scenes_are_named_as_such(tmp_path, split):
    # vision.middlebury.edu/stereo/data/scenes2014: Adirondack-perfect/ with disp0.pfm, no mask
    for scene in ("Adirondack-perfect", "Adirondack-imperfect"):
        (tmp_path / scene).mkdir()
        for name in ("im0.png", "im1.png", "im1E.png", "im1L.png"):
            cv2.imwrite(str(tmp_path / scene / name), np.zeros((6, 12, 3), np.uint8))
        (tmp_path / scene / "disp0.pfm").write_bytes(encode_pfm(np.ones((6, 12), np.float32)))
        (tmp_path / scene / "calib.txt").write_text("width=12\nheight=6\nndisp=40\n")
    named = r"holds Middlebury 2014 dataset scenes \(Adirondack-imperfect/disp0.pfm\), not MiddEval3"
    with pytest.raises(BenchmarkError, match=named):
        get_benchmark("middlebury").images(tmp_path, split)


def test_middlebury_calib_size_must_match(tmp_path):
    write_middlebury(tmp_path, ["Teddy"])
    calib = tmp_path / "trainingQ/Teddy/calib.txt"
    calib.write_text(calib.read_text().replace(f"width={SIZE[0]}", "width=99"))
    with pytest.raises(BenchmarkError, match="width=99"):
        get_benchmark("middlebury").images(tmp_path, "all")[0].ground_truth()


def test_eth3d_training_scenes(tmp_path):
    truths = write_eth3d(tmp_path, ETH3D_TRAINING)
    images = get_benchmark("eth3d").images(tmp_path)
    assert len(images) == 27
    assert_truth(images[3], *truths[images[3].name])
    assert images[3].read_left().shape == (SIZE[1], SIZE[0], 3)  # grayscale PNG -> RGB
    (tmp_path / "two_view_training_gt/forest_2s/disp0GT.pfm").unlink()
    with pytest.raises(BenchmarkError, match="missing .*two_view_training_gt/forest_2s/disp0GT.pfm"):
        get_benchmark("eth3d").images(tmp_path)
    for scene in (tmp_path / "two_view_training_gt").iterdir():
        for path in scene.iterdir():
            path.unlink()
        scene.rmdir()
    (tmp_path / "two_view_training_gt").rmdir()
    with pytest.raises(BenchmarkError, match="missing .*two_view_training_gt "):
        get_benchmark("eth3d").images(tmp_path)


@pytest.mark.parametrize("root", ["ETH3D", "ETH3D/two_view_training"])
def test_eth3d_archives_unpacked_into_one_folder(tmp_path, root):
    # the 7z archives hold bare scene folders: both unpacked into two_view_training/ put the
    # ground truth beside the images
    truths = write_eth3d(tmp_path / "ETH3D", ["delivery_area_1l", "electro_1l"])
    for scene in truths:
        for path in (tmp_path / "ETH3D/two_view_training_gt" / scene).iterdir():
            path.rename(tmp_path / "ETH3D/two_view_training" / scene / path.name)
        (tmp_path / "ETH3D/two_view_training_gt" / scene).rmdir()
    (tmp_path / "ETH3D/two_view_training_gt").rmdir()
    images = get_benchmark("eth3d").images(tmp_path / root, "all")
    assert [im.name for im in images] == ["delivery_area_1l", "electro_1l"]
    assert_truth(images[1], *truths["electro_1l"])
    (tmp_path / "ETH3D/two_view_training/electro_1l/mask0nocc.png").unlink()
    with pytest.raises(BenchmarkError, match="missing .*electro_1l/mask0nocc.png .*It comes with two_view_training_gt.7z"):
        get_benchmark("eth3d").images(tmp_path / root, "all")
    for scene in truths:
        (tmp_path / "ETH3D/two_view_training" / scene / "disp0GT.pfm").unlink()
    with pytest.raises(BenchmarkError, match="missing .*two_view_training_gt .*two_view_training_gt.7z"):
        get_benchmark("eth3d").images(tmp_path / root, "all")


def test_eth3d_root_may_be_the_image_folder_beside_the_truth(tmp_path):
    truths = write_eth3d(tmp_path, ["forest_1s"])
    images = get_benchmark("eth3d").images(tmp_path / "two_view_training", "all")
    assert_truth(images[0], *truths["forest_1s"])


def test_prediction_formats(tmp_path):
    values = np.array([[0.5, 17.25], [100.0, 3.0]], np.float32)
    (tmp_path / "a.pfm").write_bytes(encode_pfm(values))
    (tmp_path / "b.exr").write_bytes(encode_exr(values))
    np.save(tmp_path / "c.npy", values[None])
    cv2.imwrite(str(tmp_path / "d.png"), (values * 256).astype(np.uint16))
    for name in ("a.pfm", "b.exr", "c.npy", "d.png"):
        np.testing.assert_array_equal(read_prediction(tmp_path / name), values)
    cv2.imwrite(str(tmp_path / "e.png"), values.astype(np.uint8))
    with pytest.raises(PredictionError, match="e.png: .*uint16"):
        read_prediction(tmp_path / "e.png")
    (tmp_path / "f.txt").write_text("1")
    with pytest.raises(PredictionError, match="unsupported"):
        read_prediction(tmp_path / "f.txt")


def test_predictions_are_found_by_image_name(tmp_path):
    (tmp_path / "Teddy").mkdir()
    (tmp_path / "Teddy/disp0MyMethod.pfm").write_bytes(encode_pfm(np.zeros((1, 1), np.float32)))
    (tmp_path / "000001_10.png").write_bytes(b"")
    assert find_prediction(tmp_path, "Teddy").name == "disp0MyMethod.pfm"
    # the MiddEval3 SDK's sparse twin is no second prediction; another method's map is
    (tmp_path / "Teddy/disp0MyMethod_s.pfm").write_bytes(b"")
    assert find_prediction(tmp_path, "Teddy").name == "disp0MyMethod.pfm"
    (tmp_path / "Teddy/disp0Other_s.pfm").write_bytes(b"")
    with pytest.raises(PredictionError, match="several predictions"):
        find_prediction(tmp_path, "Teddy")
    assert find_prediction(tmp_path, "000001_10").name == "000001_10.png"
    with pytest.raises(PredictionError, match="no prediction for 'Piano'"):
        find_prediction(tmp_path, "Piano")
    (tmp_path / "000001_10.npy").write_bytes(b"")
    with pytest.raises(PredictionError, match="several predictions"):
        find_prediction(tmp_path, "000001_10")


def test_kitti_2012_falls_back_to_the_grayscale_pair_when_the_colour_one_is_incomplete(tmp_path):
    """colored_0/ without colored_1/ (a partial download) was taken, and every right image was
    missing, though image_0/ and image_1/ were there."""
    write_kitti(tmp_path, 2012, [0, 1])
    training = tmp_path / "training"
    for side in ("0", "1"):
        (training / f"colored_{side}").rename(training / f"image_{side}")
    (training / "colored_0").mkdir()
    images = get_benchmark("kitti2012").images(tmp_path, "all")
    assert [image.left.parent.name for image in images] == ["image_0", "image_0"]
    assert [image.right.parent.name for image in images] == ["image_1", "image_1"]
    (training / "image_1").rename(training / "elsewhere")
    with pytest.raises(BenchmarkError, match=r"has colored_0/ without colored_1/; image_0/ without image_1/: it needs"):
        get_benchmark("kitti2012").images(tmp_path, "all")
    for folder in ("colored_0", "image_0"):
        shutil.rmtree(training / folder)
    with pytest.raises(BenchmarkError, match=r"has none of colored_0/ and colored_1/ or image_0/ and image_1/"):
        get_benchmark("kitti2012").images(tmp_path, "all")


def test_a_kitti_folder_without_its_non_occluded_truth_says_where_it_comes_from(tmp_path):
    write_kitti(tmp_path, 2015, [0])
    shutil.rmtree(tmp_path / "training" / "disp_noc_0")
    with pytest.raises(
        BenchmarkError, match=r"No disp_noc_0/ at all: `mfsgen export --format kitti` writes it from an output's occ.png"
    ):
        get_benchmark("kitti2015").images(tmp_path, "all")
