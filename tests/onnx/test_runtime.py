"""The ONNX layer's runtime: installed distributions, providers, sessions, pass or inline mode."""

from __future__ import annotations

import importlib.metadata
import pickle
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mfsgen.depth.onnx_model import load_depth_model
from mfsgen.onnx import runtime
from mfsgen.onnx.network import resolve_mode
from tests.helpers import onnx_models as om

MIDAS_SPEC = {"normalisation": "none", "output_kind": "inverse_depth"}


@pytest.fixture(scope="module")
def midas(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return om.make_midas_small_like(tmp_path_factory.mktemp("onnx") / "midas.onnx")


def test_two_onnx_runtimes_side_by_side_are_warned_about(midas: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def lookup(installed: set[str]):
        def version(name: str) -> str:
            if name not in installed:
                raise importlib.metadata.PackageNotFoundError(name)
            return "1.20.0"

        return version

    assert runtime.installed_runtimes(lookup({"onnxruntime"})) == ["onnxruntime"]
    assert runtime.runtime_conflict(["onnxruntime"]) is None
    both = runtime.installed_runtimes(lookup({"onnxruntime", "onnxruntime-gpu", "numpy"}))
    assert both == ["onnxruntime", "onnxruntime-gpu"]
    message = runtime.runtime_conflict(both)
    assert message is not None and "pip uninstall -y onnxruntime onnxruntime-gpu && pip install onnxruntime-gpu" in message
    assert "CPUExecutionProvider" in message  # what is left
    monkeypatch.setattr(runtime, "installed_runtimes", lambda: both)
    runtime.warn_about_runtimes.cache_clear()
    with pytest.warns(RuntimeWarning, match="installed side by side"):
        load_depth_model({"model": str(midas), "spec": MIDAS_SPEC})
    runtime.warn_about_runtimes.cache_clear()


def test_packaging_installs_exactly_one_onnx_runtime() -> None:
    project = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]

    def runtimes(requirements: list[str]) -> list[str]:
        names = [re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower() for r in requirements]
        return [n for n in names if n in runtime.RUNTIME_DISTRIBUTIONS]

    # `pip install .` works as it is (CPU); no extra brings a second runtime beside it
    assert runtimes(project["dependencies"]) == ["onnxruntime"]
    extras = project["optional-dependencies"]
    assert all(runtimes(extras[name]) == [] for name in extras)


def test_auto_mode_is_a_pass_on_an_accelerator_only() -> None:
    assert resolve_mode("auto", ["CPUExecutionProvider"]) == "inline"
    assert all(resolve_mode("auto", [p, "CPUExecutionProvider"]) == "pass" for p in runtime.ACCELERATOR_PROVIDERS)
    assert resolve_mode("pass", ["CPUExecutionProvider"]) == "pass"
    assert resolve_mode("inline", ["CUDAExecutionProvider"]) == "inline"
    with pytest.raises(ValueError, match="auto, inline or pass"):
        resolve_mode("gpu", ["CPUExecutionProvider"])


def test_a_network_is_pickled_without_its_session_and_reopens_it(midas: Path) -> None:
    model = load_depth_model({"model": str(midas), "spec": MIDAS_SPEC}, threads=1)
    image = np.tile(np.arange(64, dtype=np.uint8)[:, None, None], (1, 80, 3))
    before = runtime.sessions_created()
    copy = pickle.loads(pickle.dumps(model))
    assert copy._session is None and runtime.sessions_created() == before  # nothing opened to unpickle
    np.testing.assert_array_equal(copy.predict([image])[0].depth, model.predict([image])[0].depth)
    assert runtime.sessions_created() == before + 1 and copy.providers == ["CPUExecutionProvider"]


# What a clone without git-lfs leaves for a model (a Hugging Face repository's model.onnx).
LFS_POINTER = b"version https://git-lfs.github.com/spec/v1\noid sha256:" + b"4d" * 32 + b"\nsize 99190736\n"
NOT_A_MODEL = [
    pytest.param(b"", "is empty (0 bytes; a download cut short?): download the model again", id="empty"),
    pytest.param(LFS_POINTER, "is a Git LFS pointer, not the model: run git lfs pull in its repository", id="lfs"),
]


@pytest.mark.parametrize(("content", "message"), NOT_A_MODEL)
def test_a_session_of_an_empty_file_or_a_git_lfs_pointer_says_what_the_file_is(
    tmp_path: Path, content: bytes, message: str
) -> None:
    path = tmp_path / "model.onnx"
    path.write_bytes(content)
    with pytest.raises(runtime.ModelSpecError, match=re.escape(f"{path} {message}")):
        runtime.create_session(path, ["CPUExecutionProvider"], 1)
