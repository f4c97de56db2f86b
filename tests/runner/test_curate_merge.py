"""`mfsgen merge` of curated output folders: parts curated alike keep their curation (the merged
folder passes `mfsgen verify`, every curate column and score kept, filed under the merged index
and content digest); parts curated otherwise, or some not at all, are refused; `mfsgen curate`
scores a merged folder and refuses to regenerate it (it has no run manifest)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner.curate import CurateError, CurateSettings, curate
from mfsgen.runner.merge import MergeError, merge
from mfsgen.shards.curation import CURATE_COLUMNS, read_scores, sample_digest
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.verify import verify_output
from tests.runner import test_curate as base
from tests.runner.test_curate import copy, median_limit
from tests.runner.test_curate_workflow import counting

# the four-sample run, its --tiny network, its scores (round 0) and a curation with one round
made, scored, regenerated = base.made, base.scored, base.regenerated


def rows(out: Path) -> list[dict]:
    return pq.read_table(out / "index.parquet").to_pylist()


def problems(out: Path) -> list[str]:
    return [str(problem) for problem in verify_output(out).problems]


@pytest.fixture(scope="module")
def alike(made, scored, regenerated):
    """Two parts curated with the same settings: `regenerated` (rounds 0 and 1) and a copy of
    `scored` given the same --max (which scores nothing again)."""
    second = Path(shutil.copytree(scored, made[0] / "alike"))
    curate(second, CurateSettings(str(made[1]), max=median_limit(scored), rounds=0), threads=1)
    return [regenerated[0], second]


def test_a_merge_of_parts_curated_alike_keeps_every_curate_column_and_passes_verify(alike, tmp_path):
    merged = tmp_path / "merged"
    merge(alike, merged)
    assert problems(merged) == []
    parts_rows = [row for part in alike for row in rows(part)]
    assert [{name: row[name] for name in CURATE_COLUMNS} for row in rows(merged)] == [
        {name: row[name] for name in CURATE_COLUMNS} for row in parts_rows
    ]
    assert {row["curate_round"] for row in parts_rows} == {0, 1}  # both rounds' scores are carried
    done = json.loads((merged / "curate" / "done.json").read_text())
    first = json.loads((alike[0] / "curate" / "done.json").read_text())
    assert done["settings"] == first["settings"]
    assert done["scored"] == 8 and done["kept"] == sum(row["curate_keep"] for row in parts_rows)
    assert [entry["round"] for entry in done["rounds"]] == [0, 1]
    assert (merged / "curate" / "settings.json").read_bytes() == (alike[0] / "curate" / "settings.json").read_bytes()


def test_a_merged_folders_scores_are_its_parts_under_the_merged_index_and_digest(alike, tmp_path):
    merged = tmp_path / "merged"
    merge(alike, merged)
    mine = read_scores(OutputLayout(str(merged)))
    theirs = [(read_scores(OutputLayout(str(part))), row) for part in alike for row in rows(part)]
    assert len(mine) == len(theirs) == 8
    assert {row["key"] for row in rows(merged)} != {original["key"] for _, original in theirs}
    for row, (scores, original) in zip(rows(merged), theirs, strict=True):
        # a json member records its sample's key: the second part's samples are other content
        assert (sample_digest(row) != sample_digest(original)) == (row["key"] != original["key"])
        assert mine[(row["index"], sample_digest(row))] == scores[(original["index"], sample_digest(original))]


def test_curate_on_a_merged_curated_folder_scores_nothing_again(made, alike, tmp_path, monkeypatch):
    merged = tmp_path / "merged"
    merge(alike, merged)
    calls = counting(monkeypatch)
    summary = curate(merged, CurateSettings(str(made[1]), max=median_limit(alike[1])), threads=1)
    assert not calls and summary["scored"] == 8
    assert problems(merged) == []


def test_a_merge_refuses_parts_curated_otherwise_or_not_at_all_in_one_line(made, scored, regenerated, tmp_path):
    merged = tmp_path / "merged"
    with pytest.raises(MergeError, match=r"were curated with other settings \(max 60\.0 vs [0-9.]+\): "):
        merge([scored, regenerated[0]], merged)
    with pytest.raises(MergeError, match=r"curated \(`mfsgen curate`\) but .*run not: a merged folder has one curation"):
        merge([scored, made[0] / "run"], merged)
    refused = CliRunner().invoke(main, ["merge", str(made[0] / "run"), str(scored), "--out", str(merged), "--no-progress"])
    assert refused.exit_code == 1 and len(refused.output.strip().splitlines()) == 1, refused.output
    assert not merged.exists()  # refused before anything is written


def test_curate_scores_a_merged_folder_and_refuses_to_regenerate_it(made, scored, tmp_path):
    merged = tmp_path / "merged"
    merge([made[0] / "run", copy(made, "plain")], merged)
    network = str(made[1])
    refused = CliRunner().invoke(main, ["curate", str(merged), "--model", network, "--rounds", "1"])
    assert refused.exit_code == 1 and len(refused.output.strip().splitlines()) == 1, refused.output
    assert "is a merged folder (`mfsgen merge`)" in refused.output and "curate the parts with --rounds" in refused.output
    with pytest.raises(CurateError, match="can only be scored"):
        curate(merged, CurateSettings(network, rounds=1), threads=1)
    assert not (merged / "curate").exists()
    assert curate(merged, CurateSettings(network), threads=1)["scored"] == 8
    assert problems(merged) == []
    # the same network on the same pairs: each part's samples get the scores the run's got
    assert [row["curate_bad2"] for row in rows(merged)] == [row["curate_bad2"] for row in rows(scored)] * 2


def test_a_damaged_merged_folder_is_refused_saying_to_merge_again_not_to_rerun(made, tmp_path):
    """A merged folder has no manifest to finish it with `mfsgen run`: it is made again from its parts."""
    from mfsgen.runner.curate import UnfinishedOutputError

    merged = tmp_path / "merged"
    merge([made[0] / "run", copy(made, "damaged")], merged)
    (merged / "shards" / "000000_stats.json").unlink()
    with pytest.raises(UnfinishedOutputError, match="first") as refused:
        curate(merged, CurateSettings(str(made[1])), threads=1)
    assert "Merge its parts again (`mfsgen merge`) and check it" in str(refused.value)
