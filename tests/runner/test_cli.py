"""The command line: exit codes, messages on stderr, and a real run through the console entry."""

from __future__ import annotations

import json

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from tests.helpers.photos import write_photos


@pytest.fixture
def cli():
    return CliRunner()


def write_manifest(path, raw):
    path.write_text(json.dumps(raw))  # JSON is valid YAML
    return path


def test_bad_manifest_exits_2_and_names_the_key(cli, tmp_path):
    path = write_manifest(
        tmp_path / "m.yaml",
        {"name": "t", "inputs": [{"path": "x"}], "output": {"dir": "o"}, "synthesis": {"max_disparity": [225, 50]}},
    )
    for command in ("run", "validate"):
        result = cli.invoke(main, [command, str(path)])
        assert result.exit_code == 2
        assert "synthesis.max_disparity" in result.stderr
        assert result.stdout == ""


def test_usage_errors_exit_2(cli, tmp_path):
    assert cli.invoke(main, ["run", str(tmp_path / "missing.yaml")]).exit_code == 2
    path = write_manifest(tmp_path / "m.yaml", {"name": "t", "inputs": [{"path": "x"}], "output": {"dir": "o"}})
    assert cli.invoke(main, ["run", str(path), "--n-jobs", "0"]).exit_code == 2
    assert cli.invoke(main, ["run", str(path), "--n-jobs", "-3"]).exit_code == 2
    assert cli.invoke(main, ["run", str(path), "--jobs", "0"]).exit_code == 2  # export's and verify's name: one more name for it
    assert cli.invoke(main, ["run", str(path), "--limit", "0"]).exit_code == 2


def test_validate_prints_the_resolved_manifest(cli, tmp_path):
    write_photos(tmp_path, 1)  # an input that lists no image is a problem
    path = write_manifest(tmp_path / "m.yaml", {"name": "t", "inputs": [{"path": str(tmp_path)}], "output": {"dir": "o"}})
    result = cli.invoke(main, ["validate", str(path)])
    assert result.exit_code == 0, result.stderr
    assert "samples_per_shard: 1000" in result.stdout
    assert result.stderr.startswith("mfsgen: WARNING: depth model 'builtin' is a weight-free heuristic")  # as a run says


def test_validate_fails_for_missing_inputs_and_unpulled_models(cli, tmp_path, monkeypatch):
    from mfsgen.depth import zoo

    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "cache"))
    write_photos(tmp_path, 1)
    raw = {
        "name": "t",
        "inputs": [{"path": str(tmp_path)}, {"path": str(tmp_path / "nowhere")}],
        "output": {"dir": "o"},
        "depth": {"model": "depth_anything_v2_small"},
    }
    result = cli.invoke(main, ["validate", str(write_manifest(tmp_path / "m.yaml", raw))])
    assert result.exit_code == 1
    assert "model: depth_anything_v2_small" in result.stdout  # the resolved manifest is still printed
    assert f"inputs[1].path: {tmp_path / 'nowhere'} does not exist" in result.stderr
    assert "inputs[0]" not in result.stderr
    assert "zoo model 'depth_anything_v2_small' is not downloaded" in result.stderr
    assert "mfsgen models pull depth_anything_v2_small" in result.stderr
    pulled = zoo.model_file("depth_anything_v2_small")
    pulled.parent.mkdir(parents=True)
    pulled.write_bytes(b"onnx")
    raw["inputs"] = raw["inputs"][:1]
    unverified = cli.invoke(main, ["validate", str(write_manifest(tmp_path / "m.yaml", raw))])  # loaded as a run does
    assert unverified.exit_code == 1 and "has no recorded checksum" in unverified.stderr, unverified.output
    raw["depth"] = {"model": str(tmp_path / "mine.onnx"), "spec": {"normalisation": "none", "output_kind": "depth"}}
    missing_file = cli.invoke(main, ["validate", str(write_manifest(tmp_path / "m.yaml", raw))])
    assert missing_file.exit_code == 1 and f"depth.model: file not found: {tmp_path / 'mine.onnx'}" in missing_file.stderr
    no_depth = {"name": "t", "pipeline": "affine", "inputs": [{"path": str(tmp_path)}]}  # no depth step
    assert cli.invoke(main, ["validate", str(write_manifest(tmp_path / "m.yaml", no_depth))]).exit_code == 0


def test_run_level_error_exits_1(cli, tmp_path):
    path = write_manifest(
        tmp_path / "m.yaml",
        {"name": "t", "inputs": [{"path": str(tmp_path / "nowhere")}], "output": {"dir": str(tmp_path / "o")}},
    )
    result = cli.invoke(main, ["run", str(path), "--no-progress"])
    assert result.exit_code == 1
    assert "no such folder" in result.stderr


def test_run_prints_where_the_output_is(cli, tmp_path):
    write_photos(tmp_path / "photos", 2)
    path = write_manifest(
        tmp_path / "m.yaml",
        {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "output": {"dir": str(tmp_path / "o")}},
    )
    result = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1"])
    assert result.exit_code == 0, result.stderr
    assert f"output: {tmp_path / 'o'}" in result.stdout
    assert "2 samples, 0 failed" in result.stdout
    assert "builtin" in result.stderr  # the built-in model always warns


def test_help_explains_commands(cli):
    result = cli.invoke(main, ["--help"])
    assert result.exit_code == 0
    for command in ("run", "validate", "models"):
        assert command in result.stdout


def test_models_list_and_inspect(cli):
    from mfsgen.depth.builtin import MODEL_PATH

    listing = cli.invoke(main, ["models", "list"])
    assert listing.exit_code == 0
    for name in ("midas_v21_small", "midas_v21_large", "depth_anything_v2_small", "dpt_hybrid", "metric3d_v2_small"):
        assert name in listing.stdout
    assert "NON-COMMERCIAL" in listing.stdout
    inspected = cli.invoke(main, ["models", "inspect", "--json", str(MODEL_PATH)])
    assert inspected.exit_code == 0
    assert json.loads(inspected.stdout)["inputs"]


def test_models_pull_of_an_unknown_model_is_a_usage_error(cli, tmp_path):
    result = cli.invoke(main, ["models", "pull", "no_such_model", "--cache-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert "no_such_model" in result.stderr


def test_models_inspect_of_a_non_onnx_file_fails_clearly(cli, tmp_path):
    path = tmp_path / "x.onnx"
    path.write_bytes(b"not a model")
    result = cli.invoke(main, ["models", "inspect", str(path)])
    assert result.exit_code == 1 and "mfsgen: error:" in result.stderr


@pytest.mark.parametrize("arguments", [["-v", "models", "list"], ["models", "list", "-v"], ["models", "-v", "list"]])
def test_verbose_works_before_and_after_the_subcommand(cli, arguments):
    import logging

    assert cli.invoke(main, ["models", "list"]).exit_code == 0
    assert logging.getLogger("mfsgen").level == logging.WARNING
    result = cli.invoke(main, arguments)
    assert result.exit_code == 0, result.output
    assert logging.getLogger("mfsgen").level == logging.INFO


def test_every_command_accepts_verbose(cli):
    def walk(command, path):
        yield path, command
        for name, sub in getattr(command, "commands", {}).items():
            yield from walk(sub, [*path, name])

    for path, command in walk(main, []):
        assert any(p.name == "verbose" for p in command.params), path


def test_models_list_has_a_header_sizes_and_licences(cli, tmp_path):
    from mfsgen.depth import zoo

    unknown = next(e.name for e in zoo.list_models() if e.size_bytes is None)
    pulled = zoo.model_file(unknown, tmp_path)
    pulled.parent.mkdir(parents=True)
    pulled.write_bytes(b"x" * 2_500_000)
    result = cli.invoke(main, ["models", "list", "--cache-dir", str(tmp_path)])
    assert result.exit_code == 0
    lines = result.stdout.splitlines()
    assert lines[0] == zoo.describe_header() and lines[0].split()[:2] == ["name", "inference"]
    rows = {line.split()[0]: line for line in lines[1:]}
    assert set(rows) == set(zoo.ZOO) | set(zoo.INPAINT_ZOO)
    assert " inpainting " in rows["lama"]
    assert " 2 MB " in rows[unknown] and " pulled " in rows[unknown]  # no known size: the file's
    assert " 99 MB " in rows["depth_anything_v2_small_hf"] and "not pulled" in rows["depth_anything_v2_small_hf"]
    assert "NON-COMMERCIAL CC-BY-NC-4.0" in rows["depth_anything_v2_base"]
    assert "NON-COMMERCIAL" not in rows["midas_v21_large"] and rows["midas_v21_large"].endswith("MIT")


def test_models_inspect_refuses_a_stereo_graph(cli, tmp_path):
    from mfsgen.depth.spec import ModelSpec, ModelSpecError, bind_spec
    from mfsgen.onnx.runtime import create_session
    from mfsgen.onnx.tensors import signature
    from tests.helpers.onnx_models import make_stereo_like

    stereo = make_stereo_like(tmp_path / "raft.onnx")
    result = cli.invoke(main, ["models", "inspect", str(stereo)])
    assert result.exit_code == 1 and result.stdout == ""
    assert "looks like a stereo matching model" in result.stderr and "'left'" in result.stderr
    session = create_session(stereo, ["CPUExecutionProvider"], 1)
    spec = ModelSpec.from_dict({"normalisation": "imagenet", "output_kind": "disparity"})
    with pytest.raises(ModelSpecError, match="looks like a stereo matching model"):  # so does loading it
        bind_spec(spec, signature(session.get_inputs()), signature(session.get_outputs()))


def test_models_inspect_prints_a_spec_block_that_binds(cli, tmp_path):
    import yaml

    from mfsgen.depth.spec import ModelSpec, bind_spec
    from mfsgen.onnx.runtime import create_session
    from mfsgen.onnx.tensors import signature
    from tests.helpers.onnx_models import (
        make_depth_anything_like,
        make_midas_large_like,
    )

    dynamic = make_depth_anything_like(tmp_path / "da.onnx")
    result = cli.invoke(main, ["models", "inspect", str(dynamic)])
    assert result.exit_code == 0, result.stderr
    assert "dynamic height/width, so the spec needs size" in result.stdout
    block = yaml.safe_load(result.stdout.split("# paste into the manifest (check the notes above):")[1])
    assert block["depth"]["model"] == str(dynamic)
    spec = block["depth"]["spec"]
    assert spec["size"] == {"policy": "multiple", "short_side": 518, "multiple": 14}  # its patch size
    session = create_session(dynamic, ["CPUExecutionProvider"], 1)
    bind_spec(ModelSpec.from_dict(spec), signature(session.get_inputs()), signature(session.get_outputs()))
    fixed = cli.invoke(main, ["models", "inspect", str(make_midas_large_like(tmp_path / "m.onnx"))])
    assert "needs size" not in fixed.stdout and "baked in: imagenet (inputs 0-1)" in fixed.stdout
    spec = yaml.safe_load(fixed.stdout.split("check the notes above):")[1])["depth"]["spec"]
    assert spec["input"] == "0" and spec["normalisation"] == "none"  # a quoted tensor name stays a string
    assert spec["size"] == {"policy": "fixed", "size": [384, 384]}
    as_json = json.loads(cli.invoke(main, ["models", "inspect", "--json", str(dynamic)]).stdout)
    assert as_json["dynamic_size"] and as_json["suggested_spec"] == block["depth"]["spec"]


def test_out_satisfies_a_manifest_without_output(cli, tmp_path):
    write_photos(tmp_path / "photos", 1)
    path = write_manifest(tmp_path / "m.yaml", {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}]})
    assert cli.invoke(main, ["validate", str(path)]).exit_code == 0
    missing = cli.invoke(main, ["run", str(path), "--no-progress"])
    assert missing.exit_code == 2 and "output.dir" in missing.stderr and "--out" in missing.stderr
    result = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1", "--out", str(tmp_path / "o")])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "o" / "index.parquet").is_file()


def test_a_limit_trial_does_not_replace_a_finished_run(cli, tmp_path):
    write_photos(tmp_path / "photos", 3)
    out = tmp_path / "o"
    raw = {"name": "t", "inputs": [{"path": str(tmp_path / "photos")}], "output": {"dir": str(out), "samples_per_shard": 2}}
    path = write_manifest(tmp_path / "m.yaml", raw)
    assert cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1"]).exit_code == 0
    files = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    trial = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1", "--limit", "1"])
    assert trial.exit_code == 1
    assert "finished run of 3 images" in trial.stderr and "--overwrite" in trial.stderr
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == files  # nothing touched
    again = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1"])  # the full run resumes
    assert again.exit_code == 0 and "0 of 2 shards processed" in again.stdout
    replaced = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1", "--limit", "1", "--overwrite"])
    assert replaced.exit_code == 0 and "1 samples, 0 failed" in replaced.stdout
    trial_again = cli.invoke(main, ["run", str(path), "--no-progress", "--n-jobs", "1", "--limit", "1"])
    assert trial_again.exit_code == 0, trial_again.stderr  # resuming the trial itself is fine


def test_progress_under_loky_moves_per_batch_and_no_progress_logs_lines(cli, tmp_path, monkeypatch):
    from mfsgen.common import progress

    monkeypatch.setattr(progress, "LOG_INTERVAL", 0.0)  # a line for every update
    write_photos(tmp_path / "photos", 6)
    raw = {
        "name": "t",
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "o"), "samples_per_shard": 3},
        "executor": {"backend": "loky", "n_jobs": 2},
        "depth": {"batch_size": 1},
    }
    result = cli.invoke(main, ["run", str(write_manifest(tmp_path / "m.yaml", raw)), "--no-progress"])
    assert result.exit_code == 0, result.stderr
    lines = [line for line in result.stderr.splitlines() if "images/s" in line]
    counts = [int(line.split()[1].split("/")[0]) for line in lines]
    assert counts == sorted(counts) and counts[-1] == 6 and all(line.split()[1].endswith("/6") for line in lines)
    assert any(count % 3 for count in counts), counts  # counts between shard boundaries: per batch
