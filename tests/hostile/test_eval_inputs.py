"""Hostile evaluation inputs (issue 31, items 9 and 10): prediction headers that declare more than
the file holds, inference sizes that cannot be allocated, calib.txt ranges that are not numbers,
predictions and ground truth without a single usable value. Each gets its own message and exit
code 1 (2 for a spec), never a traceback, never an allocation the file cannot back, and never a
silent score."""

from __future__ import annotations

import io
import struct
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from click.testing import CliRunner
from numpy.lib import format as npy_format
from onnx import TensorProto, helper, numpy_helper

from mfsgen.cli import main
from mfsgen.common.codecs import encode_exr, encode_pfm
from mfsgen.depth.spec import ModelSpecError
from mfsgen.evaluation.evaluate import evaluate
from mfsgen.evaluation.scenes import write_middlebury_scene
from mfsgen.evaluation.stereo_model import StereoSpec
from tests.evaluation.benchmark_folders import write_eth3d, write_kitti

WIDTH, HEIGHT = 40, 20


@pytest.fixture
def scene(tmp_path: Path) -> Path:
    """A Middlebury root with one scene, ``Scene``: ground truth 5 px everywhere, ndisp 5."""
    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8) for _ in range(2))
    write_middlebury_scene(tmp_path / "mb" / "Scene", left, right, np.full((HEIGHT, WIDTH), 5.0, np.float32))
    return tmp_path / "mb"


def _eval(root: Path, *args: str, benchmark: str = "middlebury"):
    result = CliRunner().invoke(
        main, ["eval", "--benchmark", benchmark, "--root", str(root), "--split", "all", "--no-progress", *args]
    )
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    return result


def _npy_header(shape: tuple[int, ...], descr: str = "<f4", data: bytes = b"") -> bytes:
    buffer = io.BytesIO()
    npy_format.write_array_header_1_0(buffer, {"descr": descr, "fortran_order": False, "shape": shape})
    return buffer.getvalue() + data


# --- item 9: .npy headers and the inference size ---------------------------------------------------


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (_npy_header((90000, 90000), data=b"\0" * 64), "declares 90000x90000 pixels, above the 268435456"),
        (_npy_header((1, 90000, 90000)), "declares 90000x90000 pixels"),
        (_npy_header((2**40, 2**40)), "above the 268435456 a map may have"),
        (
            _npy_header((HEIGHT, WIDTH), "<f8", b"\0" * 100),
            "truncated: the header declares (20, 40) float64 (6400 bytes), the file holds 100",
        ),
        (_npy_header((-HEIGHT, WIDTH)), "expected a 2-D real-valued array, got float32 with shape (-20, 40)"),
        (_npy_header((2, 1, HEIGHT, WIDTH)), "with shape (2, 1, 20, 40)"),  # (1, 1, H, W) is a map (H, W)
        (_npy_header((HEIGHT, WIDTH), "|O"), "got object"),
        (_npy_header((HEIGHT, WIDTH), "<U4"), "got <U4"),
        (b"\x93NUMPY\x03\x00\x04\x00\x00\x00{}  ", "unsupported .npy format version 3.0"),
        (b"not an npy file", "the magic string is not correct"),
    ],
)
def test_npy_headers_are_checked_before_anything_is_allocated(scene, tmp_path, content, message):
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "Scene.npy").write_bytes(content)
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1 and "Scene.npy: " in result.output and message in result.output, result.output


def test_an_exr_header_declaring_too_many_pixels_is_refused_before_decoding(scene, tmp_path):
    data = bytearray(encode_exr(np.full((HEIGHT, WIDTH), 5.0, np.float32)))
    window = data.index(b"dataWindow\0box2i\0") + len(b"dataWindow\0box2i\0") + 4
    data[window : window + 16] = struct.pack("<iiii", 0, 0, 89999, 89999)
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "Scene.exr").write_bytes(bytes(data))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1 and "its header declares 90000x90000 pixels, above the 268435456" in result.output


def test_a_valid_npy_prediction_still_scores(scene, tmp_path):
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "Scene.npy", np.asfortranarray(np.full((1, HEIGHT, WIDTH), 5.0, np.float64)))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 0, result.output


def _stereo_onnx(path: Path, shape=(1, 3, "h", "w"), numerator: float = 0.0) -> Path:
    """A two-input network whose disparity is ``numerator / 0`` everywhere (NaN for 0, else ±inf),
    at the input's size."""
    zero = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
    numerator_tensor = numpy_helper.from_array(np.array(numerator, np.float32), "numerator")
    axes = numpy_helper.from_array(np.array([1], np.int64), "axes")
    nodes = [
        helper.make_node("Add", ["left", "right"], ["both"]),
        helper.make_node("ReduceMean", ["both", "axes"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["zeros"]),
        helper.make_node("Add", ["zeros", "numerator"], ["top"]),
        helper.make_node("Div", ["top", "zero"], ["disparity"]),
    ]
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, list(shape)) for name in ("left", "right")]
    output = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, None)
    graph = helper.make_graph(nodes, "stereo", inputs, [output], [zero, numerator_tensor, axes])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("size", ["[100000, 100000]", "[640, 9000]"])
def test_an_inference_size_beyond_the_bound_is_a_spec_error(scene, tmp_path, size):
    (tmp_path / "spec.yaml").write_text(f"size: {size}\n")
    result = _eval(scene, "--model", str(_stereo_onnx(tmp_path / "s.onnx")), "--spec", str(tmp_path / "spec.yaml"))
    assert result.exit_code == 2 and "is greater than the maximum of 8192" in result.output, result.output


def test_a_graph_fixed_at_a_huge_size_is_refused(scene, tmp_path):
    model = _stereo_onnx(tmp_path / "s.onnx", shape=(1, 3, 100000, 100000))
    result = _eval(scene, "--model", str(model))
    assert result.exit_code == 1 and "fixed at 100000x100000, above 8192 px a side" in result.output, result.output


# --- item 10: calib.txt, non-finite and complex predictions, empty ground truth -------------------


@pytest.mark.parametrize("ndisp", ["nan", "-5", "0", "inf", "-inf"])
def test_calib_ndisp_must_be_a_positive_finite_number(scene, tmp_path, ndisp):
    calib = scene / "Scene" / "calib.txt"
    calib.write_text(calib.read_text().replace("ndisp=5", f"ndisp={ndisp}"))
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "Scene.npy", np.full((HEIGHT, WIDTH), 55.0, np.float32))  # 50 px off
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1, result.output
    assert f"calib.txt: ndisp='{ndisp}' is not a positive finite number of pixels" in result.output


@pytest.mark.parametrize(("value", "kind"), [(np.nan, "npy"), (np.inf, "pfm"), (np.nan, "pfm")])
def test_a_prediction_without_any_value_is_refused(scene, tmp_path, value, kind):
    (tmp_path / "pred").mkdir()
    prediction = np.full((HEIGHT, WIDTH), value, np.float32)
    if kind == "npy":
        np.save(tmp_path / "pred" / "Scene.npy", prediction)
    else:
        (tmp_path / "pred" / "Scene.pfm").write_bytes(encode_pfm(prediction))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1, result.output
    assert "Scene: the prediction has no value at any of the 800 pixels with ground truth (0 of its 800" in result.output


def test_eth3d_predictions_all_out_of_range_are_refused(tmp_path):
    write_eth3d(tmp_path / "eth3d", ["delivery_area_1l"])
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "delivery_area_1l.npy", np.full((6, 12), 1e6, np.float32))  # beyond ± the width
    result = _eval(tmp_path / "eth3d", "--pred", str(tmp_path / "pred"), benchmark="eth3d")
    assert result.exit_code == 1 and "the prediction has no value at any of the" in result.output, result.output


@pytest.mark.parametrize("numerator", [0.0, 1.0])
def test_a_network_that_outputs_only_nan_or_inf_is_refused(scene, tmp_path, numerator):
    model = _stereo_onnx(tmp_path / "s.onnx", numerator=numerator)
    result = _eval(scene, "--model", str(model))
    assert result.exit_code == 1 and "Scene: the prediction has no value at any of the 800 pixels" in result.output, result.output


def test_complex_predictions_are_refused(scene, tmp_path):
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "Scene.npy", np.full((HEIGHT, WIDTH), 5 + 1j, np.complex64))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1 and "Scene.npy: a map is real-valued, got complex complex64" in result.output
    with pytest.raises(ValueError, match="Scene: a prediction is real-valued disparity, got complex128"):
        evaluate("middlebury", scene, lambda image: np.full((HEIGHT, WIDTH), 5 + 0j), split="all")


@pytest.mark.parametrize("fill", [np.nan, np.inf])
def test_ground_truth_without_a_single_pixel_is_refused(scene, tmp_path, fill):
    (scene / "Scene" / "disp0GT.pfm").write_bytes(encode_pfm(np.full((HEIGHT, WIDTH), fill, np.float32)))
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "Scene.npy", np.full((HEIGHT, WIDTH), 5.0, np.float32))
    result = _eval(scene, "--pred", str(tmp_path / "pred"))
    assert result.exit_code == 1 and "disp0GT.pfm: no pixel has ground truth" in result.output, result.output


def test_kitti_ground_truth_of_zeros_only_is_refused(tmp_path):
    write_kitti(tmp_path / "kitti", 2015, [0])
    for folder in ("disp_occ_0", "disp_noc_0"):
        assert cv2.imwrite(str(tmp_path / "kitti/training" / folder / "000000_10.png"), np.zeros((6, 12), np.uint16))
    (tmp_path / "pred").mkdir()
    np.save(tmp_path / "pred" / "000000_10.npy", np.full((6, 12), 5.0, np.float32))
    result = _eval(tmp_path / "kitti", "--pred", str(tmp_path / "pred"), benchmark="kitti2015")
    assert result.exit_code == 1 and "disp_occ_0/000000_10.png: no pixel has ground truth" in result.output, result.output


def test_curate_reads_the_same_bounded_spec(tmp_path):
    # `mfsgen curate --spec` builds its network's spec with StereoSpec.from_dict too
    with pytest.raises(ModelSpecError, match=r"spec.size\[\d\]: 100000 is greater than the maximum of 8192"):
        StereoSpec.from_dict({"size": [100000, 100000]})
    assert StereoSpec.from_dict({"size": [8192, 8192]}).size == (8192, 8192)
