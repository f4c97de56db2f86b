"""JSON that mfsgen reads but may not have written (issue 31, the records): an output folder's
run.json, summary.json and shard stats, an export's record in DEST. Arrays nested 200000 deep
(Python's parser raises RecursionError, past every ``except ValueError``) and JSON of another
type are refused by name, or passed over, with an ``mfsgen: error:`` line, never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from tests.helpers.onnx_models import make_stereo_like
from tests.hostile.test_links import _raw, finished  # noqa: F401 (a fixture)

DEEP = "[" * 200_000 + "]" * 200_000
NOT_JSON = {"deep": DEEP, "a list": "[1]"}


def _cli(*args: str):
    result = CliRunner().invoke(main, list(args))
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result


@pytest.fixture
def out(tmp_path, finished) -> Path:  # noqa: F811
    return Path(shutil.copytree(finished, tmp_path / "out"))


@pytest.mark.parametrize("content", NOT_JSON.values(), ids=NOT_JSON.keys())
def test_a_rerun_names_a_run_json_it_did_not_write(tmp_path, finished, out, content):  # noqa: F811
    (out / "run.json").write_text(content)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(json.dumps(_raw(finished.parent, out)))
    result = _cli("run", str(manifest), "--no-progress")
    assert result.exit_code == 1 and f"{out / 'run.json'} is not a run record mfsgen writes" in result.stderr, result.output


@pytest.mark.parametrize("content", NOT_JSON.values(), ids=NOT_JSON.keys())
def test_a_rerun_passes_over_a_summary_it_did_not_write(tmp_path, finished, out, content):  # noqa: F811
    (out / "summary.json").write_text(content)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(json.dumps(_raw(finished.parent, out)))  # the run's own inputs: nothing to redo
    result = _cli("run", str(manifest), "--no-progress")
    assert result.exit_code == 0, result.output
    assert isinstance(json.loads((out / "summary.json").read_text()), dict)


@pytest.mark.parametrize("name", ["run.json", "summary.json", "shards/000000_stats.json"])
def test_verify_and_curate_refuse_records_nested_too_deeply(tmp_path, out, name):
    (out / name).write_text(DEEP)
    assert _cli("verify", str(out), "--no-progress").exit_code == 1
    model = make_stereo_like(tmp_path / "stereo.onnx")
    result = _cli("curate", str(out), "--model", str(model), "--threads", "1")
    assert result.exit_code in (0, 1, 2) and "Traceback" not in result.output  # summary.json: curate does not read it


@pytest.mark.parametrize("content", [*NOT_JSON.values(), "{bad"], ids=[*NOT_JSON.keys(), "not json"])
def test_export_names_a_record_in_dest_it_did_not_write(tmp_path, out, content):
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "mfsgen_export.json").write_text(content)
    result = _cli("export", str(out), "--format", "kitti", str(dest), "--no-progress")
    assert result.exit_code == 1, result.output
    assert f"{dest / 'mfsgen_export.json'} is not an export record mfsgen writes" in result.stderr


def test_export_reads_no_more_of_a_record_in_dest_than_a_record_holds(tmp_path, out):
    """A sparse file at the record's name was read whole (of 40 GiB: a MemoryError traceback)."""
    dest = tmp_path / "dest"
    dest.mkdir()
    with open(dest / "mfsgen_export.json", "wb") as handle:
        handle.truncate(300 * 2**20)
    result = _cli("export", str(out), "--format", "kitti", str(dest), "--no-progress")
    assert result.exit_code == 1, result.output
    assert f"{dest / 'mfsgen_export.json'} is not an export record mfsgen writes" in result.stderr
    assert "holds more than 268435456 bytes" in result.stderr
