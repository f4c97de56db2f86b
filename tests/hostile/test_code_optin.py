"""A pipeline file can name code (``module:Class`` steps): it is imported only when the user's
own manifest, command line or environment allows its module, never because a pipeline file or
an output folder's manifest.resolved.yaml names it (docs/ARCHITECTURE.md, "Adding a step")."""

from __future__ import annotations

import json
import sys

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.pipeline import read_pipeline
from mfsgen.runner.registry import ALLOW_IMPORT_ENV
from tests.helpers.photos import write_photos

# A step module that leaves a mark when imported (its code ran), and a pipeline that names it.
MODULE = """
from pathlib import Path
Path(__file__).with_name("imported.mark").write_text("ran")

from dataclasses import dataclass

from mfsgen.common.steps import SampleStep


@dataclass(frozen=True)
class NoSettings:
    pass


class Noop(SampleStep):
    name = "noop"
    Settings = NoSettings
    needs = ("image",)

    def __init__(self, settings):
        pass

    def process(self, sample):
        pass
"""
PIPELINE = {"description": "names code", "steps": ["images", {"{module}:Noop": {}}, "depth", "synthesis", "encode"]}


@pytest.fixture
def code(tmp_path, monkeypatch):
    """A folder with a fresh step module (an unused name, so imports of other tests do not hide
    it), importable from sys.path, and the pipeline naming it."""
    module = f"user_steps_{tmp_path.name.replace('-', '_')}"
    (tmp_path / f"{module}.py").write_text(MODULE)
    pipeline = {**PIPELINE, "steps": [s if isinstance(s, str) else {f"{module}:Noop": {}} for s in PIPELINE["steps"]]}
    (tmp_path / "p.yaml").write_text(json.dumps(pipeline))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv(ALLOW_IMPORT_ENV, raising=False)
    yield module
    sys.modules.pop(module, None)


def write_manifest(tmp_path, **extra):
    write_photos(tmp_path / "photos", 1)
    raw = {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "output": {"dir": str(tmp_path / "out")}}
    raw["pipeline"] = str(tmp_path / "p.yaml")
    path = tmp_path / "m.yaml"
    path.write_text(json.dumps({**raw, **extra}))
    return path


def imported(tmp_path) -> bool:
    return (tmp_path / "imported.mark").exists()


@pytest.mark.parametrize("command", ["validate", "run"])
def test_a_pipeline_file_alone_imports_nothing(tmp_path, code, command):
    result = CliRunner().invoke(main, [command, str(write_manifest(tmp_path))])
    assert result.exit_code == 2, result.output
    assert not imported(tmp_path)
    assert f"allow_import: [{code}]" in result.stderr and f"--allow-import {code}" in result.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("how", ["manifest", "flag", "environment", "package"])
def test_the_users_opt_in_imports_the_step(tmp_path, code, how, monkeypatch):
    extra = {"allow_import": [code]} if how == "manifest" else {}
    arguments = ["--allow-import", code] if how == "flag" else []
    if how == "environment":
        monkeypatch.setenv(ALLOW_IMPORT_ENV, f"other, {code}")
    path = write_manifest(tmp_path, **extra)
    if how == "package":  # a package allows its submodules
        package = tmp_path / "lab"
        package.mkdir()
        (package / "__init__.py").write_text("")
        (package / "steps.py").write_text(MODULE)
        steps = ["images", "lab.steps:Noop", "depth", "synthesis", "encode"]
        (tmp_path / "p.yaml").write_text(json.dumps({**PIPELINE, "steps": steps}))
        arguments = ["--allow-import", "lab"]
        (package / "imported.mark").unlink(missing_ok=True)
    result = CliRunner().invoke(main, ["validate", str(path), *arguments])
    for name in ("lab.steps", "lab"):
        sys.modules.pop(name, None)
    assert result.exit_code == 0, result.stderr
    assert "p.yaml: images -> noop -> depth" in result.stdout
    assert imported(tmp_path / "lab" if how == "package" else tmp_path)


def test_another_module_allowed_does_not_allow_this_one(tmp_path, code):
    result = CliRunner().invoke(main, ["validate", str(write_manifest(tmp_path, allow_import=[f"{code}_other", "user"]))])
    assert result.exit_code == 2 and not imported(tmp_path)


def test_an_output_folders_record_allows_nothing(tmp_path, code):
    """curate reads OUT/manifest.resolved.yaml: an allow_import written there is not the user's."""
    path = write_manifest(tmp_path, allow_import=[code])
    with pytest.raises(manifest_module.ManifestError, match="allow_import"):
        manifest_module.load(path, own=False)
    assert not imported(tmp_path)
    resolved = manifest_module.load(path)  # the user's own manifest allows it
    assert imported(tmp_path)
    assert "allow_import" not in manifest_module.dump(resolved)  # so an output's record never carries it


def test_reading_or_listing_a_pipeline_imports_nothing(tmp_path, code):
    steps = read_pipeline(tmp_path / "p.yaml").steps
    assert [entry for entry, _ in steps][1] == f"{code}:Noop"
    (tmp_path / "q.yaml").write_text(json.dumps({"extends": "p", "settings": {"noop": {}}}))
    with pytest.raises(ValueError, match="allow_import"):
        read_pipeline(tmp_path / "q.yaml")
    assert CliRunner().invoke(main, ["pipelines", "list"]).exit_code == 0
    assert not imported(tmp_path)


@pytest.mark.parametrize("entry", ["..x:Y", ":Y", "x:", "x..y:Z", "x:Y:Z", ".x:Y", "x:Y.Z", "x y:Z", "x:1Y"])
def test_a_malformed_import_path_is_a_clear_usage_error(tmp_path, code, entry):
    (tmp_path / "p.yaml").write_text(json.dumps({**PIPELINE, "steps": ["images", entry, "depth", "synthesis", "encode"]}))
    path = write_manifest(tmp_path, allow_import=["x"])
    for command in ("validate", "run"):
        result = CliRunner().invoke(main, [command, str(path)])
        assert result.exit_code == 2, (entry, result.output)
        assert result.exception is None or isinstance(result.exception, SystemExit)
        assert "not a well-formed import path" in result.stderr and repr(entry) in result.stderr


@pytest.mark.parametrize("how", ["pipeline", "set"])
def test_a_synthesis_method_by_import_path_is_code_too(tmp_path, code, how):
    method = f"{code}:METHOD"
    steps = ["images", "depth", {"synthesis": {"method": method}} if how == "pipeline" else "synthesis", "encode"]
    (tmp_path / "p.yaml").write_text(json.dumps({**PIPELINE, "steps": steps}))
    arguments = ["--set", f"synthesis.method={method}"] if how == "set" else []
    for command in ("validate", "run"):
        result = CliRunner().invoke(main, [command, str(write_manifest(tmp_path)), *arguments])
        assert result.exit_code == 2, result.output
        assert f"synthesis.method {method!r} is code from module {code!r}" in result.stderr
    assert not imported(tmp_path)
