"""The zoo registry is data (mfsgen/depth/data/zoo.yaml): read at import, every entry checked, and
a model is installed by hand on a machine without internet (issue 32's messages)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from mfsgen.depth import zoo
from mfsgen.depth.onnx_model import load_depth_model
from mfsgen.onnx.tensors import ModelSpecError
from mfsgen.synthesis.inpaint_model import InpaintModelSettings, load_inpaint_model
from tests.helpers import onnx_models as om


def test_the_registry_is_the_data_file_shipped_with_the_package() -> None:
    setup = (Path(__file__).parents[2] / "setup.py").read_text()
    assert '"mfsgen.depth.data": ["*.onnx", "*.yaml"]' in setup  # the wheel ships it (test_pipelines' install runs it)
    assert zoo.ZOO_FILE.parent.name == "data" and zoo.ZOO_FILE.parent.parent.name == "depth" and zoo.ZOO_FILE.suffix == ".yaml"
    text = zoo.ZOO_FILE.read_text()
    assert all(f"- name: {name}\n" in text for name in [*zoo.ZOO, *zoo.INPAINT_ZOO])
    assert {e.task for e in zoo.ZOO.values()} == {"depth"} and {e.task for e in zoo.INPAINT_ZOO.values()} == {"inpaint"}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("depth: []\n", "must have the sections depth, inpaint"),
        ("depth: {}\ninpaint: []\n", "depth must be a list of entries"),
        ("depth: [midas]\ninpaint: []\n", r"depth\[0\]: must be a mapping"),
        ("depth: [{name: m}]\ninpaint: []\n", r"zoo.yaml: depth\[0\]: 'description' is a required property"),
        (
            "depth: []\ninpaint: [{name: m, description: d, url: 'http://x', sha256: null, licence: MIT,"
            " non_commercial: false, homepage: h, spec: {}}]\n",
            r"inpaint\[0\]\.url: 'http://x' does not match",
        ),
    ],
)
def test_a_malformed_zoo_file_names_the_entry_and_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "zoo.yaml"
    path.write_text(text)
    with pytest.raises(ModelSpecError, match=message):
        zoo._read_zoo(path)


def test_a_depth_entry_is_checked_against_model_spec(tmp_path: Path) -> None:
    path = tmp_path / "zoo.yaml"
    path.write_text(
        "depth:\n  - {name: m, description: d, url: 'https://x', sha256: null, licence: MIT, non_commercial: false,\n"
        "     homepage: h, spec: {normalisation: nope, output_kind: depth}}\ninpaint: []\n"
    )
    with pytest.raises(ModelSpecError, match=r"depth\[0\]\.spec\.normalisation: 'nope' is not one of"):
        zoo._read_zoo(path)


def test_a_missing_model_file_is_file_not_found(tmp_path: Path) -> None:
    missing = tmp_path / "models" / "depth.onnx"
    with pytest.raises(ModelSpecError, match=f"^depth.model: file not found: {missing}$"):
        load_depth_model({"model": str(missing), "spec": {"normalisation": "none", "output_kind": "depth"}})
    with pytest.raises(ModelSpecError, match="unknown depth model 'midas_v21_smal': did you mean 'midas_v21_small'"):
        load_depth_model("midas_v21_smal")
    with pytest.raises(ModelSpecError, match=f"^synthesis.inpaint_model.model: file not found: {missing}$"):
        load_inpaint_model(InpaintModelSettings(model=str(missing), spec={"normalisation": "none"}))


def test_a_zoo_model_not_downloaded_says_how_to_place_it_by_hand(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "cache"))
    path = tmp_path / "cache" / "models" / "depth_anything_v2_small.onnx"
    with pytest.raises(zoo.ModelNotPulledError) as depth:
        load_depth_model("depth_anything_v2_small")
    for part in (str(path), "MFSGEN_MODEL_MIRROR", zoo.ZOO["depth_anything_v2_small"].url, "--set depth.model=builtin"):
        assert part in str(depth.value)
    with pytest.raises(zoo.ModelNotPulledError, match="--set synthesis.fill=inpaint") as inpaint:
        load_inpaint_model(InpaintModelSettings(model="migan"))
    assert str(tmp_path / "cache" / "models" / "migan.onnx") in str(inpaint.value)
    monkeypatch.setenv("MFSGEN_OFFLINE", "1")
    with pytest.raises(zoo.DownloadError, match=f"downloads are off .*copy it to {path}.*MFSGEN_MODEL_MIRROR"):
        zoo.pull("depth_anything_v2_small", progress=False)


def test_a_file_placed_by_hand_is_checked_and_kept_without_a_download(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = om.make_midas_small_like(tmp_path / "made.onnx").read_bytes()
    digest = hashlib.sha256(model).hexdigest()
    published = zoo.ZooEntry("test_midas", "test", "https://127.0.0.1:9/none.onnx", digest, "MIT", False, "h", {})
    monkeypatch.setenv("MFSGEN_OFFLINE", "1")  # any download attempt would fail
    path = zoo.model_file("test_midas", tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(model)
    assert zoo.pull(published, tmp_path, progress=False) == path
    assert zoo.verified_model_path(published, tmp_path) == (path, digest)
    other = zoo.ZooEntry("other", "test", "https://127.0.0.1:9/none.onnx", "0" * 64, "MIT", False, "h", {})
    zoo.model_file("other", tmp_path).write_bytes(model)  # not the published file
    with pytest.raises(zoo.DownloadError, match="not the published 0000.*: removed it; .*downloads are off"):
        zoo.pull(other, tmp_path, progress=False)
    assert not zoo.model_file("other", tmp_path).exists()  # removed, never used


def test_adding_a_model_is_one_entry_in_the_data_file(tmp_path: Path) -> None:
    path = tmp_path / "zoo.yaml"
    path.write_text(
        zoo.ZOO_FILE.read_text().replace(
            "\ninpaint:\n",
            "\n  - name: my_midas\n    description: a model of my own\n    url: https://example.org/my_midas.onnx\n"
            "    sha256: null\n    licence: MIT\n    non_commercial: false\n    homepage: https://example.org\n"
            "    spec: {output_kind: inverse_depth, normalisation: none, size: {policy: fixed, size: [64, 64]}}\n"
            "\ninpaint:\n",
        )
    )
    read = zoo._read_zoo(path)
    assert list(read["depth"]) == [*zoo.ZOO, "my_midas"] and read["inpaint"] == zoo.INPAINT_ZOO
    entry = read["depth"]["my_midas"]
    assert entry.task == "depth" and entry.size_bytes is None and "fixed 64x64" in zoo.describe(entry, tmp_path)
