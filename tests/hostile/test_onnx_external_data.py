"""A model whose weights live in other files (ONNX external data) reads them from inside its own
folder only: a location leading out (``../``, absolute, a link, a sparse tensor's) fails the
model's load in one line, and none of the outside file's bytes reach a session."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from onnx import SparseTensorProto, TensorProto, helper

from mfsgen.onnx import runtime
from mfsgen.onnx.tensors import ModelSpecError

WEIGHTS = np.arange(4, dtype=np.float32)


def _external(location: str) -> TensorProto:
    tensor = TensorProto(name="w", data_type=TensorProto.FLOAT, dims=[4], data_location=TensorProto.EXTERNAL)
    tensor.external_data.add(key="location", value=location)
    return tensor


def _model(path: Path, location: str, *, sparse: bool = False) -> Path:
    """``y = x + w`` with ``w``'s four floats at ``location`` (as the file names it)."""
    dense, sparse_ones = [_external(location)], []
    if sparse:
        values = SparseTensorProto(
            dims=[4], values=dense.pop(), indices=helper.make_tensor("i", TensorProto.INT64, [4], range(4))
        )
        sparse_ones.append(values)
    io = [helper.make_tensor_value_info(name, TensorProto.FLOAT, [4]) for name in ("x", "y")]
    graph = helper.make_graph(
        [helper.make_node("Add", ["x", "w"], ["y"])], "g", io[:1], io[1:], dense, sparse_initializer=sparse_ones
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    path.write_bytes(model.SerializeToString())
    return path


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path]:
    models, outside = tmp_path / "models", tmp_path / "private"
    models.mkdir(), outside.mkdir()
    WEIGHTS.tofile(outside / "secret.bin")
    WEIGHTS.tofile(models / "weights.bin")
    (models / "link.bin").symlink_to(outside / "secret.bin")
    return models, outside


def test_external_data_inside_the_models_folder_loads(folders):
    models, _ = folders
    for sparse in (False, True):
        session = runtime.create_session(
            _model(models / f"ok{sparse}.onnx", "weights.bin", sparse=sparse), ["CPUExecutionProvider"], 1
        )
        np.testing.assert_array_equal(session.run(None, {"x": np.zeros(4, np.float32)})[0], WEIGHTS)


@pytest.mark.parametrize(
    ("location", "sparse"),
    [("../private/secret.bin", False), ("ABSOLUTE", False), ("link.bin", False), ("../private/secret.bin", True)],
)
def test_external_data_leading_out_of_the_models_folder_is_refused(folders, location, sparse):
    models, outside = folders
    location = str(outside / "secret.bin") if location == "ABSOLUTE" else location
    model = _model(models / "hostile.onnx", location, sparse=sparse)
    with pytest.raises(ModelSpecError, match=f"onnxruntime cannot load {model}"):
        runtime.create_session(model, ["CPUExecutionProvider"], 1)


def test_an_onnx_runtime_that_reads_outside_files_is_refused(monkeypatch):
    monkeypatch.setattr(runtime.ort, "__version__", "1.23.2")
    with pytest.raises(
        ModelSpecError, match=r"onnxruntime 1\.23\.2 loads a model's external data from outside its folder.*1\.27"
    ):
        runtime.create_session(Path(os.devnull), ["CPUExecutionProvider"], 1)
    runtime.check_runtime_version("1.27.0")
    runtime.check_runtime_version("1.32.0.dev20261201")
