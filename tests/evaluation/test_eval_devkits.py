"""`mfsgen eval --protocol devkit` against line-by-line ports of the official programs
(tests/evaluation/devkit_ports.py), edge cases included; `--protocol paper`; size rules."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from mfsgen.common.codecs import encode_pfm
from mfsgen.evaluation import devkits
from mfsgen.evaluation.benchmarks import BenchmarkError, get_benchmark
from mfsgen.evaluation.evaluate import evaluate, folder_predictor
from mfsgen.evaluation.protocol import crop_padding
from mfsgen.evaluation.scenes import write_middlebury_scene
from tests.evaluation import devkit_ports as port
from tests.evaluation.benchmark_folders import SIZE, write_eth3d, write_kitti


def sparse(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Random disparities with the holes interpolateBackground treats differently: scattered
    pixels, runs at both borders, whole rows at the top, in the middle and at the bottom."""
    values = rng.uniform(0.5, 60, shape).astype(np.float32)
    values[rng.random(shape) < 0.3] = np.nan
    values[1, :3] = values[2, -4:] = np.nan
    values[0] = values[shape[0] // 2] = values[-1] = np.nan
    return values


@pytest.mark.parametrize("seed", range(6))
def test_interpolate_background_matches_the_devkit(seed):
    rng = np.random.default_rng(seed)
    values = sparse(rng, (9, 17))
    expected = port.kitti_interpolate_background(np.where(np.isnan(values), -1, values))
    np.testing.assert_array_equal(devkits.interpolate_background(values), expected)
    assert (expected[values.shape[0] // 2] == -1).all()  # a missing row between filled rows stays invalid


def test_interpolate_background_of_an_empty_map_is_all_invalid():
    empty = np.full((3, 4), np.nan, np.float32)
    np.testing.assert_array_equal(devkits.interpolate_background(empty), port.kitti_interpolate_background(np.full((3, 4), -1)))


def write_png_predictions(folder, truths, rng, zero_fraction=0.03) -> None:
    """Noisy KITTI PNG predictions with ~3 % zeros (= no estimate) and a zero top row."""
    folder.mkdir()
    for name, (truth, _) in truths.items():
        prediction = np.clip(np.nan_to_num(truth, nan=20.0) + rng.normal(0, 4, truth.shape), 0.5, 200)
        raw = np.round(prediction * 256).astype(np.uint16)
        raw[(rng.random(raw.shape) < zero_fraction)] = 0
        raw[0] = 0
        cv2.imwrite(str(folder / f"{name}.png"), raw)


def kitti_maps(root, folder, name, pred):
    read = lambda path: port.kitti_read(cv2.imread(str(path), cv2.IMREAD_UNCHANGED))  # noqa: E731
    ipol = port.kitti_interpolate_background(read(pred / f"{name}.png"))
    return read(root / "training" / folder / f"{name}.png"), ipol


def test_kitti2015_d1_pooled_as_the_devkit_with_zeros_in_predictions(tmp_path):
    rng = np.random.default_rng(0)
    truths = write_kitti(tmp_path / "kitti", 2015, [1, 3, 6], high=160.0)
    write_png_predictions(tmp_path / "pred", truths, rng)
    report = evaluate("kitti2015", tmp_path / "kitti", folder_predictor(tmp_path / "pred"), split="all")
    assert report["protocol"] == "devkit" and report["rules"]["summary"] == "pooled"
    for region, folder in (("all", "disp_occ_0"), ("noc", "disp_noc_0")):
        maps = [kitti_maps(tmp_path / "kitti", folder, name, tmp_path / "pred") for name in truths]
        assert report["pooled"][f"d1_{region}"] == pytest.approx(port.kitti2015_pooled_d1(maps), abs=1e-9)
    image = report["images"][0]
    raw = cv2.imread(str(tmp_path / "pred/000001_10.png"), cv2.IMREAD_UNCHANGED)
    valid = np.isfinite(truths["000001_10"][0])
    assert image["invalid_all"] == pytest.approx(100 * (raw[valid] == 0).mean())  # 100 − the devkit's density
    with pytest.raises(ValueError, match="000001_10: the prediction has .* pixels without a finite disparity"):
        evaluate("kitti2015", tmp_path / "kitti", folder_predictor(tmp_path / "pred"), split="all", protocol="paper")


def test_kitti2012_grayscale_folders_and_per_image_means(tmp_path):
    rng = np.random.default_rng(1)
    truths = write_kitti(tmp_path / "kitti", 2012, [3, 6])
    training = tmp_path / "kitti/training"
    for colour, grey in (("colored_0", "image_0"), ("colored_1", "image_1")):  # the grayscale download
        (training / grey).mkdir()
        for path in (training / colour).iterdir():
            cv2.imwrite(str(training / grey / path.name), cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
        shutil.rmtree(training / colour)
    for folder in ("disp_occ", "disp_noc"):  # one image with far fewer ground-truth pixels
        path = training / folder / "000006_10.png"
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        raw[2:] = 0
        cv2.imwrite(str(path), raw)
    write_png_predictions(tmp_path / "pred", truths, rng)
    bench = get_benchmark("kitti2012")
    assert bench.images(tmp_path / "kitti", "all")[0].read_left().shape == (SIZE[1], SIZE[0], 3)
    report = evaluate(bench, tmp_path / "kitti", folder_predictor(tmp_path / "pred"), split="all")
    assert report["thresholds"] == [2, 3, 4, 5] and not report["d1"] and "d1_all" not in report["mean"]
    for region, folder in (("all", "disp_occ"), ("noc", "disp_noc")):
        maps = [kitti_maps(tmp_path / "kitti", folder, name, tmp_path / "pred") for name in truths]
        out, avg = port.kitti2012_stat_mean(maps)
        for tau in (2, 3, 4, 5):
            assert report["mean"][f"bad{tau}_{region}"] == pytest.approx(out[tau - 1], abs=1e-9)
        assert report["mean"][f"epe_{region}"] == pytest.approx(avg, rel=1e-5)
    assert report["pooled"]["bad3_all"] != pytest.approx(report["mean"]["bad3_all"])  # pooling is not the 2012 devkit's
    # a float prediction with negative values: the devkit only sees them as the 0s its PNG writer makes of them
    values = rng.uniform(-20, 40, (SIZE[1], SIZE[0])).astype(np.float32)
    figures = evaluate(bench, tmp_path / "kitti", lambda image: values, split="all")["images"][0]
    gt, _ = kitti_maps(tmp_path / "kitti", "disp_occ", "000003_10", tmp_path / "pred")
    ipol = port.kitti_interpolate_background(np.where(values < 0, -1, values))
    assert figures["bad2_all"] == pytest.approx(100 * port.kitti2012_image(gt, ipol)[0][1], abs=1e-9)
    assert figures["invalid_all"] == pytest.approx(100 * (values[gt >= 0] < 0).mean())
    shutil.rmtree(training / "image_0")
    with pytest.raises(BenchmarkError, match="has image_1/ without image_0/: it needs colored_0/ and colored_1/ or image_0/"):
        bench.images(tmp_path / "kitti", "all")


def middlebury_scene(root, rng, ndisp=32):
    """A 16x8 scene (so that 8x4 and 4x2 are its half and quarter) with ndisp set."""
    truth = rng.uniform(1, 30, (8, 16)).astype(np.float32)
    truth[0, :2] = np.inf
    left = rng.integers(0, 256, (8, 16, 3), dtype=np.uint8)
    write_middlebury_scene(root / "Scene", left, left, truth)
    calib = root / "Scene/calib.txt"
    calib.write_text(calib.read_text().replace(f"ndisp={30}", f"ndisp={ndisp}"))
    return truth, cv2.imread(str(root / "Scene/mask0nocc.png"), cv2.IMREAD_UNCHANGED)


@pytest.mark.parametrize("scale", [1, 2, 4])
def test_middlebury_matches_evaldisp_clipping_upsampling_and_holes(tmp_path, scale):
    rng = np.random.default_rng(scale)
    truth, mask = middlebury_scene(tmp_path, rng)
    prediction = (rng.uniform(-5, 45, (8 // scale, 16 // scale)) / scale).astype(np.float32)
    prediction.flat[[1, 5]] = np.inf  # holes
    prediction.flat[3] = -np.inf  # valid for evaldisp: clipped to 0
    report = evaluate("middlebury", tmp_path, lambda image: prediction, split="all")
    figures = report["images"][0]
    for tau in (0.5, 1, 2, 4):
        for region, region_mask in (("all", None), ("noc", mask)):
            sdk = port.evaldisp(prediction, truth, region_mask, tau, 32 // scale)
            assert figures[f"bad{tau:g}_{region}"] == pytest.approx(sdk["bad"], abs=1e-9)
            assert figures[f"invalid_{region}"] == pytest.approx(sdk["invalid"], abs=1e-9)
            assert figures[f"epe_{region}"] == pytest.approx(sdk["avgErr"], rel=1e-5)
    assert figures["invalid_all"] > 0


def test_middlebury_sizes_the_sdk_refuses(tmp_path):
    truth, _ = middlebury_scene(tmp_path, np.random.default_rng(0))
    for shape in ((4, 7), (8, 16)[::-1], (3, 8)):  # 7x4 is no divisor, 8x16 transposed
        with pytest.raises(ValueError, match=f"prediction is {shape[1]}x{shape[0]} but the ground truth is 16x8"):
            evaluate("middlebury", tmp_path, lambda image, s=shape: np.ones(s, np.float32), split="all")
        with pytest.raises(ValueError, match="not another shape"):  # the paper's resize refuses them too
            evaluate("middlebury", tmp_path, lambda image, s=shape: np.ones(s, np.float32), split="all", protocol="paper")
    half = np.where(np.isfinite(truth), truth, 0)[::2, ::2] / 2
    report = evaluate("middlebury", tmp_path, lambda image: half, split="all", protocol="paper")
    resized = cv2.resize(half, (16, 8), interpolation=cv2.INTER_LINEAR) * 2  # the paper's resize and width rescale
    valid = np.isfinite(truth)
    assert report["rules"]["sizes"] == "resize"
    assert report["images"][0]["epe_all"] == pytest.approx(np.abs(resized - truth)[valid].mean(), rel=1e-5)
    with pytest.raises(ValueError, match="has none"):  # no ndisp: evaldisp's clip cannot be applied
        calib = tmp_path / "Scene/calib.txt"
        calib.write_text("\n".join(line for line in calib.read_text().splitlines() if not line.startswith("ndisp")))
        evaluate("middlebury", tmp_path, lambda image: truth, split="all")


def test_eth3d_matches_the_two_view_evaluation(tmp_path):
    truths = write_eth3d(tmp_path, ["delivery_area_1l"])
    truth, _ = truths["delivery_area_1l"]
    rng = np.random.default_rng(3)
    prediction = (np.nan_to_num(truth, nan=5.0) + rng.normal(0, 1.5, truth.shape)).astype(np.float32)
    prediction.flat[[4, 9, 20, 30]] = [-0.7, np.nan, 13.0, -np.inf]  # negative (kept), NaN, > width 12, -inf
    report = evaluate("eth3d", tmp_path, lambda image: prediction, split="all")
    figures = report["images"][0]
    gt = np.where(np.isfinite(truth), truth, np.inf)
    mask = cv2.imread(str(tmp_path / "two_view_training_gt/delivery_area_1l/mask0nocc.png"), cv2.IMREAD_UNCHANGED)
    for region, nocc in (("all", False), ("noc", True)):
        sdk = port.eth3d_metrics(nocc, prediction, gt, mask)
        assert figures[f"invalid_{region}"] == pytest.approx(100 * (1 - sdk["coverage"]), abs=1e-9)
        assert figures[f"epe_{region}"] == pytest.approx(sdk["avgerr"], rel=1e-5)
        for tau in (0.5, 1, 2, 4):
            assert figures[f"bad{tau:g}_{region}"] == pytest.approx(100 * sdk[f"bad_{tau:g}"], abs=1e-9)


def test_paper_protocol_counts_an_error_of_exactly_tau_as_bad(tmp_path):
    truths = write_kitti(tmp_path / "kitti", 2015, [1])
    truth = np.nan_to_num(truths["000001_10"][0]) + 1.0  # exactly 1 px off (multiples of 1/256 are exact)
    devkit = evaluate("kitti2015", tmp_path / "kitti", lambda image: truth, split="all")
    paper = evaluate("kitti2015", tmp_path / "kitti", lambda image: truth, split="all", protocol="paper")
    assert devkit["images"][0]["bad1_all"] == 0.0 and paper["images"][0]["bad1_all"] == 100.0


def test_padded_predictions_are_cropped_only_when_told(tmp_path):
    truths = write_kitti(tmp_path / "kitti", 2015, [1])
    truth = np.nan_to_num(truths["000001_10"][0], nan=7.0)
    padded = np.full((SIZE[1] + 2, SIZE[0] + 4), 99.0, np.float32)  # PSMNet: padding on the top and the right
    padded[2:, : SIZE[0]] = truth
    with pytest.raises(ValueError, match="prediction is 16x8 but the ground truth is 12x6"):
        evaluate("kitti2015", tmp_path / "kitti", lambda image: padded, split="all")
    cropped = evaluate("kitti2015", tmp_path / "kitti", lambda image: padded, split="all", padding="top-right")
    assert cropped["images"][0]["epe_all"] == 0.0 and cropped["padding"] == "top-right"
    grid = np.arange(6 * 7, dtype=np.float32).reshape(6, 7)
    np.testing.assert_array_equal(crop_padding(grid, (4, 3), "centre"), grid[1:4, 1:5])  # RAFT-Stereo's split
    np.testing.assert_array_equal(crop_padding(grid, (4, 3), "bottom-right"), grid[:3, :4])
    with pytest.raises(ValueError, match="smaller than the ground truth"):
        crop_padding(grid, (8, 3), "centre")


def test_pfm_ground_truth_and_predictions_with_crlf_headers(tmp_path):
    truth, _ = middlebury_scene(tmp_path, np.random.default_rng(5))
    lf = tmp_path / "Scene/disp0GT.pfm"
    reference = evaluate("middlebury", tmp_path, lambda image: truth, split="all")
    body = lf.read_bytes()
    header_end = body.index(b"\n", body.index(b"\n", 3) + 1) + 1  # after the scale line
    crlf = body[:header_end].replace(b"\n", b"\r\n") + body[header_end:]
    lf.write_bytes(crlf)
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred/Scene.pfm").write_bytes(crlf)
    report = evaluate("middlebury", tmp_path, folder_predictor(tmp_path / "pred"), split="all")
    assert report["images"][0]["epe_all"] == 0.0
    assert report["images"] == reference["images"]
    assert encode_pfm(truth) == body
