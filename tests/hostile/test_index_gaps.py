"""Index rows edited to lack what every row a run writes has (a failed row's error, a row's
dataset or shard) are a bad_row of `mfsgen verify` and one error line of the commands that count
rows by them (stats, merge) or name files by them (export), a row of extra views among rows
without is drawn by `mfsgen preview`, and a row recording a view or member it locates no bytes of
is one line naming it: each was a traceback (AttributeError, TypeError, KeyError)."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.merge import MergeError, merge
from mfsgen.runner.run import run
from mfsgen.shards import index as index_stage
from mfsgen.shards.verify import verify_output
from tests.hostile.test_links import _raw


def _edit_first_row(out: Path, **changes: object) -> None:
    """Change the first row of the index and of its shard's parquet alike, each with a fresh
    digest of its rows (as anyone can write one): the records still agree."""
    for path in (out / "index.parquet", out / "shards" / "000000.parquet"):
        rows = index_stage.read_parquet(str(path)).to_pylist()
        index_stage.write_table(index_stage.rows_to_table([{**rows[0], **changes}, *rows[1:]]), str(path))


def _bad_rows(out: Path) -> list[str]:
    return [p.detail for p in verify_output(str(out)).problems if p.kind == "bad_row"]


def test_a_failed_row_without_its_error_is_a_bad_row(out):
    _edit_first_row(out, status="failed")
    assert "a failed row names no error" in _bad_rows(out)


def test_a_row_without_its_dataset_is_a_bad_row_and_stops_stats_in_one_line(out, tmp_path):
    _edit_first_row(out, dataset=None)
    assert "the row names no dataset" in _bad_rows(out)
    result = CliRunner().invoke(main, ["stats", str(out), "--no-pixels", "-o", str(tmp_path / "s.png")])
    assert result.exit_code == 1 and "row 000000000: the row names no dataset: run `mfsgen verify" in result.stderr, result.output


def test_merge_refuses_a_part_with_a_row_without_its_dataset(tmp_path):
    parts = []
    for name in ("a", "b"):
        run(manifest_module.validate(_raw(tmp_path / name, tmp_path / name / "out")), progress=False)
        parts.append(tmp_path / name / "out")
    _edit_first_row(parts[0], dataset=None)
    with pytest.raises(MergeError, match="row 000000000: the row names no dataset"):
        merge(parts, tmp_path / "merged")


@pytest.mark.parametrize("command", ["stats", "export", "merge"])
def test_a_row_without_its_shard_is_a_bad_row_and_stops_stats_export_and_merge_in_one_line(out, tmp_path, command):
    """A TypeError in export (int(None)) and merge (None < int) before."""
    _edit_first_row(out, shard=None)
    assert "the row names no shard" in _bad_rows(out)
    other = tmp_path / "b" / "out"
    if command == "merge":
        run(manifest_module.validate(_raw(tmp_path / "b", other)), progress=False)
    args = {
        "stats": ["stats", str(out), "--no-pixels", "-o", str(tmp_path / "s.png")],
        "export": ["export", str(out), str(tmp_path / "dest"), "--format", "kitti", "--no-progress"],
        "merge": ["merge", str(out), str(other), "--out", str(tmp_path / "m"), "--no-progress"],
    }[command]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and "row 000000000: the row names no shard: run `mfsgen verify" in result.stderr, result.output


def test_preview_draws_a_row_with_extra_views_among_rows_without(out, tmp_path):
    """A sample's extra view read only where all samples have it (folders of several pipelines
    read as one): a KeyError for a view only one row has."""
    row = pq.read_table(out / "index.parquet").to_pylist()[0]
    _edit_first_row(out, view1_offset=row["left_offset"], view1_size=row["left_size"], view1_sha256=row["left_sha256"])
    _edit_first_row(out, view1_baseline=2.0)
    result = CliRunner().invoke(main, ["preview", str(out), "-o", str(tmp_path / "p.png"), "--count", "3"])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("command", ["preview", "export"])
def test_a_view_baseline_without_its_member_is_one_line_naming_the_sample(out, tmp_path, command):
    """A view slot whose baseline a row records but whose members it locates none of (a KeyError
    'view5' in preview; export wrote the other views)."""
    _edit_first_row(out, view5_baseline=3.0)
    args = {
        "preview": ["preview", str(out), "-o", str(tmp_path / "p.png"), "--count", "3"],
        "export": ["export", str(out), str(tmp_path / "dest"), "--format", "kitti", "--no-progress"],
    }[command]
    result = CliRunner().invoke(main, args)
    expected = "sample 000000000: member 000000000.view5.png in shards/000000.tar: its index row records view 5's baseline"
    assert result.exit_code == 1 and expected in result.stderr, result.output


def test_preview_of_a_row_without_a_standard_members_location_is_one_line_naming_it(out, tmp_path):
    """A KeyError 'covered' before: the sample was read with the members it locates only."""
    _edit_first_row(out, mask_offset=None)
    result = CliRunner().invoke(main, ["preview", str(out), "-o", str(tmp_path / "p.png"), "--count", "3"])
    assert result.exit_code == 1 and "member 000000000.mask.png in" in result.stderr, result.output
    assert "no location in its index row" in result.stderr


def test_a_row_recording_a_view_its_provenance_does_not_is_a_bad_row(tmp_path):
    """verify compared only the view columns the provenance records: a row's baseline of another
    view passed it (no problems), and readers looked for that view."""
    run(manifest_module.validate(_raw(tmp_path / "a", tmp_path / "a" / "out")), progress=False)
    _edit_first_row(tmp_path / "a" / "out", view1_baseline=3.0)
    assert _bad_rows(tmp_path / "a" / "out") == [
        "the index row disagrees with 000000000.json: view1_baseline is 3.0, its provenance records None"
    ]
