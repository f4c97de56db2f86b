"""`mfsgen eval`: OpenCV's StereoSGBM on the real Middlebury Motorcycle pair, checked against an
independent computation; usage errors; a tiny two-input ONNX network."""

from __future__ import annotations

import json

import cv2
import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from onnx import TensorProto, helper, numpy_helper
from skimage.data import stereo_motorcycle

from mfsgen.cli import main
from mfsgen.common.codecs import encode_pfm
from mfsgen.common.confined import sha256_file
from mfsgen.evaluation.scenes import motorcycle, write_middlebury_scene
from mfsgen.evaluation.stereo_model import StereoModel, StereoSpec
from mfsgen.onnx.tensors import ModelSpecError
from tests.evaluation.benchmark_folders import write_kitti
from tests.helpers.onnx_models import make_flow_stereo_like


def sgbm(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """OpenCV semi-global matching, the "network": (H, W) float32 px, unmatched pixels 0."""
    matcher = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=80, blockSize=5, P1=8 * 3 * 25, P2=32 * 3 * 25,
        uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    grey = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (left, right)]
    return np.maximum(matcher.compute(*grey).astype(np.float32) / 16.0, 0.0)


def occluded_by_brute_force(disparity: np.ndarray) -> np.ndarray:
    """Left pixels that another pixel further right covers in the right view, or that leave it."""
    height, width = disparity.shape
    occluded = np.zeros((height, width), bool)
    for y in range(height):
        d = disparity[y]
        target = np.where(np.isfinite(d), np.arange(width) - np.nan_to_num(d), np.inf)
        for x in range(width):
            occluded[y, x] = target[x] < 0 or bool((target[x + 1 :] <= target[x]).any())
    return occluded & np.isfinite(disparity)


@pytest.fixture(scope="module")
def motorcycle_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("motorcycle")
    left, right, truth = stereo_motorcycle()
    prediction = sgbm(left, right)
    (tmp / "pred").mkdir()
    (tmp / "pred/Motorcycle.pfm").write_bytes(encode_pfm(prediction))
    motorcycle(tmp / "middlebury")
    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "middlebury", "--root", str(tmp / "middlebury"), "--pred", str(tmp / "pred"),
         "--split", "all", "--out", str(tmp / "out"), "--error-maps", "--no-progress"],
    )  # fmt: skip
    return tmp, truth, prediction, result


def test_sgbm_on_motorcycle_matches_an_independent_computation(motorcycle_run):
    tmp, truth, prediction, result = motorcycle_run
    assert result.exit_code == 0, result.output
    assert "Motorcycle" in result.stdout and "bad2_all" in result.stdout
    assert "protocol devkit (MiddEval3 SDK evaldisp.cpp)" in result.stdout
    report = json.loads((tmp / "out/middlebury_metrics.json").read_text())
    assert report["protocol"] == "devkit" and report["rules"]["source"] == "MiddEval3 SDK evaldisp.cpp"
    figures = report["images"][0]
    valid = np.isfinite(truth)  # scikit-image marks pixels without ground truth with inf
    ndisp = int(next(line for line in (tmp / "middlebury/Motorcycle/calib.txt").read_text().splitlines() if "ndisp" in line)[6:])
    prediction = np.clip(prediction, 0, ndisp)  # evaldisp clips to the scene's disparity range
    error = np.abs(prediction - truth)[valid]
    assert figures["pixels_all"] == valid.sum()
    assert figures["epe_all"] == pytest.approx(error.mean(), rel=1e-5)
    for tau in (0.5, 1, 2, 4):
        assert figures[f"bad{tau:g}_all"] == pytest.approx(100 * (error > tau).mean(), rel=1e-9)
    noc = valid & ~occluded_by_brute_force(truth)
    error_noc = np.abs(prediction - truth)[noc]
    assert figures["pixels_noc"] == noc.sum()
    assert figures["epe_noc"] == pytest.approx(error_noc.mean(), rel=1e-5)
    assert figures["bad2_noc"] == pytest.approx(100 * (error_noc > 2).mean(), rel=1e-9)
    assert "d1_all" not in figures  # KITTI's metric only
    csv = (tmp / "out/middlebury_metrics.csv").read_text().splitlines()
    assert csv[0].startswith("image,epe_all,bad0.5_all,bad1_all") and csv[1].startswith("Motorcycle,")
    error_map = cv2.imread(str(tmp / "out/error_maps/Motorcycle.png"))
    assert error_map.shape == truth.shape + (3,)


def test_half_resolution_predictions_are_rescaled(motorcycle_run):
    tmp, truth, prediction, _ = motorcycle_run
    half = cv2.resize(prediction, (prediction.shape[1] // 2, prediction.shape[0] // 2), interpolation=cv2.INTER_AREA)
    (tmp / "half").mkdir()
    np.save(tmp / "half/Motorcycle.npy", half / 2)
    command = ["eval", "--benchmark", "middlebury", "--root", str(tmp / "middlebury"), "--pred", str(tmp / "half"),
               "--split", "all", "--out", str(tmp / "half_out"), "--no-progress"]  # fmt: skip
    result = CliRunner().invoke(main, command)  # 370x250 is not exactly half of 741x500: the SDK refuses it
    assert result.exit_code == 1 and "the prediction is 370x250 but the ground truth is 741x500" in result.stderr
    result = CliRunner().invoke(main, [*command, "--protocol", "paper"])
    assert result.exit_code == 0, result.output
    assert "protocol paper" in result.stdout
    figures = json.loads((tmp / "half_out/middlebury_metrics.json").read_text())["images"][0]
    valid = np.isfinite(truth)
    upsampled = cv2.resize(half / 2, truth.shape[::-1], interpolation=cv2.INTER_LINEAR) * (741 / half.shape[1])
    expected = np.abs(upsampled - truth)[valid].mean()
    assert figures["epe_all"] == pytest.approx(expected, rel=1e-5)  # resized, values doubled back
    assert abs(figures["epe_all"] - np.abs(prediction - truth)[valid].mean()) < 1.0


def test_usage_and_input_errors(tmp_path, motorcycle_run):
    tmp = motorcycle_run[0]
    base = ["eval", "--benchmark", "middlebury", "--root", str(tmp / "middlebury")]
    cli = CliRunner()
    for extra in ([], ["--pred", str(tmp / "pred"), "--model", __file__], ["--pred", str(tmp / "pred"), "--error-maps"]):
        result = cli.invoke(main, base + extra)
        assert result.exit_code == 2
        assert result.stderr.startswith("mfsgen: error: ")
    assert cli.invoke(main, [*base[:2], "kitti2016", *base[3:], "--pred", str(tmp / "pred")]).exit_code == 2
    # a --model's output is resized to the image: --pred-padding was ignored
    result = cli.invoke(main, [*base, "--model", __file__, "--pred-padding", "top-right"])
    assert result.exit_code == 2 and "--pred-padding crops the padding of --pred files" in result.stderr
    # the paper's split needs all 15 scenes: the first missing file is named
    result = cli.invoke(main, base + ["--pred", str(tmp / "pred")])
    assert result.exit_code == 1
    assert "missing" in result.stderr and "Adirondack/im0.png" in result.stderr
    (tmp_path / "empty").mkdir()
    result = cli.invoke(main, base + ["--pred", str(tmp_path / "empty"), "--split", "all"])
    assert result.exit_code == 1
    assert "no prediction for 'Motorcycle'" in result.stderr


# ---------------------------------------------------------------------------------------------
# ONNX stereo networks
# ---------------------------------------------------------------------------------------------


def stereo_onnx(
    path, *, names=("left", "right"), shape=("n", 3, "h", "w"), extra_input=False, reshape=None, flow=False, pyramid=False
):
    """disparity = left[:, 0] + 2 * right[:, 0] of the normalised inputs, at the input size
    (reshaped to ``reshape``, which only fits inputs of that size, when given). flow: the output is
    ``flow_up`` = −disparity, as RAFT-Stereo's. pyramid: a coarse-to-fine list, ``coarse`` (half the
    disparity) before the ``disparity``."""
    pick = numpy_helper.from_array(np.array([1, 0, 0], np.float32).reshape(1, 3, 1, 1), "pick")
    two = numpy_helper.from_array(np.array(2.0, np.float32), "two")
    axis = numpy_helper.from_array(np.array([1], np.int64), "axis")
    nodes = [
        helper.make_node("Conv", [names[0], "pick"], ["l0"]),
        helper.make_node("Conv", [names[1], "pick"], ["r0"]),
        helper.make_node("Mul", ["r0", "two"], ["r2"]),
        helper.make_node("Add", ["l0", "r2"], ["sum"]),
        helper.make_node("Squeeze", ["sum", "axis"], ["squeezed"]),
        helper.make_node("Reshape", ["squeezed", "shape"], ["disparity"]) if reshape else
        helper.make_node("Identity", ["squeezed"], ["disparity"]),
    ]  # fmt: skip
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, list(shape)) for n in names]
    if extra_input:
        inputs.append(helper.make_tensor_value_info("extra", TensorProto.FLOAT, [1]))
    outputs = [helper.make_tensor_value_info("disparity", TensorProto.FLOAT, None)]
    if flow:
        nodes.append(helper.make_node("Neg", ["disparity"], ["flow_up"]))
        outputs = [helper.make_tensor_value_info("flow_up", TensorProto.FLOAT, None)]
    if pyramid:
        nodes.append(helper.make_node("Div", ["disparity", "two"], ["coarse"]))
        outputs.insert(0, helper.make_tensor_value_info("coarse", TensorProto.FLOAT, None))
    shape_tensor = numpy_helper.from_array(np.array(reshape or [0], np.int64), "shape")
    graph = helper.make_graph(nodes, "stereo", inputs, outputs, [pick, two, axis, shape_tensor])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


def constant_pair(width=40, height=20, left=51, right=102):
    return np.full((height, width, 3), left, np.uint8), np.full((height, width, 3), right, np.uint8)


def test_stereo_model_runs_at_the_inference_size_and_rescales(tmp_path):
    model = StereoModel(stereo_onnx(tmp_path / "s.onnx"), StereoSpec(normalisation="none"))
    left, right = constant_pair()
    # 0.2 + 2 * 0.4 = 1 px at 1280 px wide -> 40 / 1280 px on the 40 px wide image
    disparity = model.predict(left, right, (1280, 768))
    assert disparity.shape == (20, 40)
    np.testing.assert_allclose(disparity, 40 / 1280, rtol=1e-5)
    np.testing.assert_allclose(model.predict(left, right, (80, 40)), 0.5, rtol=1e-5)
    swapped = StereoModel(tmp_path / "s.onnx", StereoSpec(normalisation="none", left="right", right="left"))
    np.testing.assert_allclose(swapped.predict(left, right, (40, 20)), 0.4 + 2 * 0.2, rtol=1e-5)
    sized = StereoModel(tmp_path / "s.onnx", StereoSpec(normalisation="none", size=(20, 10)))
    np.testing.assert_allclose(sized.predict(left, right, (1280, 768)), 2.0, rtol=1e-5)


def test_stereo_model_signature_errors(tmp_path):
    with pytest.raises(ModelSpecError, match="two image inputs"):
        StereoModel(stereo_onnx(tmp_path / "a.onnx", extra_input=True))
    fixed = stereo_onnx(tmp_path / "b.onnx", shape=(1, 3, 16, 32))
    assert StereoModel(fixed).inference_size((1280, 768)) == (32, 16)
    with pytest.raises(ModelSpecError, match="fixed at 32x16"):
        StereoModel(fixed, StereoSpec(size=(64, 32)))
    with pytest.raises(ModelSpecError, match="spec.left 'l' is not an input"):
        StereoModel(fixed, StereoSpec(left="l"))
    with pytest.raises(ModelSpecError, match="spec: unknown key 'normalization' \\(allowed: layout, left"):
        StereoSpec.from_dict({"normalization": "none"})
    with pytest.raises(ModelSpecError, match="spec.size\\[1\\]: 0 is less than the minimum of 1"):
        StereoSpec.from_dict({"size": [64, 0]})
    assert StereoSpec.from_dict({"size": [64, 32], "layout": "nhwc"}) == StereoSpec(layout="nhwc", size=(64, 32))
    rigid = StereoModel(stereo_onnx(tmp_path / "c.onnx", reshape=[1, 16, 32]))
    left, right = constant_pair()
    assert rigid.predict(left, right, (32, 16)).shape == (20, 40)
    with pytest.raises(ValueError, match="c.onnx failed on a 64x32 input") as caught:
        rigid.predict(left, right, (64, 32))
    assert "multiple of 32" not in str(caught.value)
    # a size whose sides do not divide by the usual feature stride: the error says which size to try
    with pytest.raises(ValueError, match=r"40x20 is not a multiple of 32 a side.*try the spec's size: \[64, 32\]"):
        rigid.predict(left, right, (40, 20))


def test_a_flow_style_output_is_read_with_spec_sign_negative(tmp_path):
    left, right = constant_pair()
    flow = stereo_onnx(tmp_path / "flow.onnx", flow=True)
    negative = StereoModel(flow, StereoSpec(normalisation="none", sign="negative"))
    np.testing.assert_allclose(negative.predict(left, right, (40, 20)), 1.0, rtol=1e-5)
    assert StereoSpec.from_dict({"sign": "negative"}).sign == "negative"
    with pytest.raises(ModelSpecError, match="spec.sign"):
        StereoSpec.from_dict({"sign": "-1"})
    # read as disparity it is all negative, which the devkits would clip to 0 or call holes
    write_middlebury_scene(tmp_path / "mb/Scene", left, right, np.full((20, 40), 1.0, np.float32))
    plain = stereo_onnx(tmp_path / "s.onnx")
    for model, sign, fix in ((flow, "positive", "negative"), (plain, "negative", "positive")):
        (tmp_path / "spec.yaml").write_text(f"normalisation: none\nsign: {sign}\n")
        result = CliRunner().invoke(
            main,
            ["eval", "--benchmark", "middlebury", "--root", str(tmp_path / "mb"), "--model", str(model),
             "--spec", str(tmp_path / "spec.yaml"), "--split", "all", "--no-progress"],
        )  # fmt: skip
        assert result.exit_code == 1, result.output
        assert f"Scene: {model}: the disparity read from the network (spec.sign '{sign}') is mostly negative" in result.stderr
        assert f"set spec.sign '{fix}'" in result.stderr


@pytest.mark.parametrize("names", [("right", "left"), ("img_right", "img_left"), ("image1", "image2")])
def test_inputs_named_left_and_right_are_fed_by_name_in_any_order(tmp_path, names):
    # disparity = first input's value + 2 x the second's: 0.2 + 2 * 0.4 when the left image is fed first
    model = StereoModel(stereo_onnx(tmp_path / "s.onnx", names=names), StereoSpec(normalisation="none"))
    by_name = names[0] != "image1"
    assert (model.spec.left, model.spec.right) == ((names[1], names[0]) if by_name else names)
    expected = 0.4 + 2 * 0.2 if by_name else 0.2 + 2 * 0.4
    np.testing.assert_allclose(model.predict(*constant_pair(), (40, 20)), expected, rtol=1e-5)


def test_a_float16_network_is_fed_and_read_in_float16(tmp_path):
    # disparity = mean over channels of left + right, every tensor float16 (a `model.half()` export)
    axes = numpy_helper.from_array(np.array([1], np.int64), "axes")
    graph = helper.make_graph(
        [helper.make_node("Add", ["left", "right"], ["both"]),
         helper.make_node("ReduceMean", ["both", "axes"], ["disparity"], keepdims=0)], "half",
        [helper.make_tensor_value_info(n, TensorProto.FLOAT16, [1, 3, "h", "w"]) for n in ("left", "right")],
        [helper.make_tensor_value_info("disparity", TensorProto.FLOAT16, [1, "h", "w"])], [axes],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, tmp_path / "half.onnx")
    network = StereoModel(tmp_path / "half.onnx", StereoSpec(normalisation="none"))
    assert network.bound.dtype is np.float16
    disparity = network.predict(*constant_pair(), (40, 20))
    assert disparity.dtype == np.float32
    np.testing.assert_allclose(disparity, 0.2 + 0.4, rtol=1e-3)


def test_several_outputs_need_spec_output(tmp_path):
    pyramid = stereo_onnx(tmp_path / "p.onnx", pyramid=True)
    # the first output is the coarse one: no default, the spec names the finest
    with pytest.raises(ModelSpecError, match=r"several outputs, \['coarse', 'disparity'\]; set spec.output"):
        StereoModel(pyramid, StereoSpec(normalisation="none"))
    model = StereoModel(pyramid, StereoSpec(normalisation="none", output="disparity"))
    np.testing.assert_allclose(model.predict(*constant_pair(), (40, 20)), 1.0, rtol=1e-5)


def stacked_stereo_onnx(path, layout="nchw"):
    """One input ``stereo`` of 6 channels (left's 3, then right's): disparity = channel 0 + 2 *
    channel 3, as `stereo_onnx` gives from two inputs."""
    shape = [1, 6, "h", "w"] if layout == "nchw" else [1, "h", "w", 6]
    pick = numpy_helper.from_array(np.array([1, 0, 0, 2, 0, 0], np.float32).reshape(1, 6, 1, 1), "pick")
    axis = numpy_helper.from_array(np.array([1], np.int64), "axis")
    first = [helper.make_node("Transpose", ["stereo"], ["planar"], perm=[0, 3, 1, 2])] if layout == "nhwc" else []
    nodes = [
        *first,
        helper.make_node("Conv", ["planar" if first else "stereo", "pick"], ["picked"]),
        helper.make_node("Squeeze", ["picked", "axis"], ["disparity"]),
    ]
    graph = helper.make_graph(
        nodes, "stacked", [helper.make_tensor_value_info("stereo", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("disparity", TensorProto.FLOAT, None)], [pick, axis],
    )  # fmt: skip
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_one_six_channel_input_takes_the_left_image_then_the_right(tmp_path, layout):
    """DispNet-style exports stack the two images on the channel axis, left first: it was refused."""
    model = StereoModel(stacked_stereo_onnx(tmp_path / "six.onnx", layout), StereoSpec(normalisation="none"))
    assert model.bound.stacked and model.spec.layout == layout
    left, right = constant_pair()
    np.testing.assert_allclose(model.predict(left, right, (40, 20)), 0.2 + 2 * 0.4, rtol=1e-5)
    np.testing.assert_allclose(model.predict(right, left, (40, 20)), 0.4 + 2 * 0.2, rtol=1e-5)  # the order matters
    with pytest.raises(ModelSpecError, match=r"spec names \['l'\], but the graph's one input is 'stereo'"):
        StereoModel(tmp_path / "six.onnx", StereoSpec(left="l"))


def test_a_stereo_flow_output_is_refused_at_load(tmp_path):
    with pytest.raises(
        ModelSpecError, match=r"output 'flow' \[1, 2, 'h', 'w'\] \(tensor\(float\)\) is not one .*set spec.output"
    ):
        StereoModel(make_flow_stereo_like(tmp_path / "flow.onnx"))


def test_eval_model_command(tmp_path):
    left, right = constant_pair()
    truth = np.full((20, 40), 40 / 1280, np.float32)
    truth[:, -1] = 1.0  # 1 − 40 / 1280 px off: bad at no τ ≥ 1, one column of 40 in EPE
    write_middlebury_scene(tmp_path / "mb/Scene", left, right, truth)
    (tmp_path / "spec.yaml").write_text("normalisation: none\n")
    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "middlebury", "--root", str(tmp_path / "mb"), "--model", str(stereo_onnx(tmp_path / "s.onnx")),
         "--spec", str(tmp_path / "spec.yaml"), "--split", "all", "--out", str(tmp_path / "out"), "--no-progress"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    figures = json.loads((tmp_path / "out/middlebury_metrics.json").read_text())["images"][0]
    assert figures["epe_all"] == pytest.approx((1 - 40 / 1280) / 40, rel=1e-4)
    assert figures["bad1_all"] == 0.0
    stacked = stacked_stereo_onnx(tmp_path / "six.onnx")  # the same network with its inputs stacked: the same figures
    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "middlebury", "--root", str(tmp_path / "mb"), "--model", str(stacked),
         "--spec", str(tmp_path / "spec.yaml"), "--split", "all", "--out", str(tmp_path / "six"), "--no-progress"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "six/middlebury_metrics.json").read_text())["images"][0] == figures
    (tmp_path / "bad.yaml").write_text("normalisation: weird\n")
    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "middlebury", "--root", str(tmp_path / "mb"), "--model", str(tmp_path / "s.onnx"),
         "--spec", str(tmp_path / "bad.yaml")],
    )  # fmt: skip
    assert result.exit_code == 2 and "normalisation" in result.stderr


def test_motorcycle_folder_is_a_middlebury_scene(tmp_path):
    root = motorcycle(tmp_path)
    mask = cv2.imread(str(root / "Motorcycle/mask0nocc.png"), cv2.IMREAD_UNCHANGED)
    truth = stereo_motorcycle()[2]
    assert set(np.unique(mask)) == {0, 128, 255}
    np.testing.assert_array_equal(mask == 0, ~np.isfinite(truth))
    assert (root / "Motorcycle/calib.txt").read_text().startswith("width=741\nheight=500\n")
    assert cv2.imread(str(root / "Motorcycle/im1.png")).shape == (500, 741, 3)


def test_kitti_predictions_as_16_bit_png_report_d1(tmp_path):
    truths = write_kitti(tmp_path / "kitti", 2015, [1, 3], high=160.0)
    (tmp_path / "pred").mkdir()
    for name, (truth, _) in truths.items():
        prediction = np.nan_to_num(truth) + 4.0  # 4 px off everywhere: bad-3, D1 only where truth < 80 px
        cv2.imwrite(str(tmp_path / "pred" / f"{name}.png"), np.round(prediction * 256).astype(np.uint16))
    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "kitti2015", "--root", str(tmp_path / "kitti"), "--pred", str(tmp_path / "pred"),
         "--split", "all", "--out", str(tmp_path / "out"), "--no-progress"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "out/kitti2015_metrics.json").read_text())
    assert [image["name"] for image in report["images"]] == ["000001_10", "000003_10"]
    for image in report["images"]:
        truth = truths[image["name"]][0]
        assert image["epe_all"] == pytest.approx(4.0, abs=1e-3)
        assert image["bad3_all"] == 100.0
        d1 = 100 * (truth[np.isfinite(truth)] < 80).mean()
        assert 20 < d1 < 80 and image["d1_all"] == pytest.approx(d1)
    assert "d1_noc" in (tmp_path / "out/kitti2015_metrics.csv").read_text().splitlines()[0]


def test_a_stereo_model_with_external_data_is_recorded_with_its_weights(tmp_path):
    """The SHA-256 eval reports and curation keys its scores by covers the weights kept beside
    the graph (external data), as for depth models: other weights are another model."""
    graph = onnx.load(stereo_onnx(tmp_path / "s.onnx"))
    onnx.save(graph, tmp_path / "s.onnx", save_as_external_data=True, location="s.onnx_data", size_threshold=10)
    # (only the 12-byte "pick" weights go outside: shape inference reads the small int tensors)
    data = tmp_path / "s.onnx_data"
    first = StereoModel(tmp_path / "s.onnx", StereoSpec(normalisation="none"))
    assert first.sha256 != sha256_file(tmp_path / "s.onnx")
    data.write_bytes(data.read_bytes()[::-1])  # other weights, the same graph file
    assert StereoModel(tmp_path / "s.onnx", StereoSpec(normalisation="none")).sha256 != first.sha256
