"""Issue 32's curation workflow: score, look at the scores, then regenerate the worst with
`--rounds 1 --max X`. The scores depend on the model and its spec only, so another `--max` or
`--rounds` reuses them; another spec starts a new curation; `curate_keep` keeps the samples the
bound fails out of the loaders."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from mfsgen.loaders.reader import open_dataset
from mfsgen.loaders.stats import compute_stats
from mfsgen.runner import curate as curate_module
from mfsgen.runner.curate import CurateSettings, curate
from mfsgen.shards import index as index_stage
from mfsgen.shards.verify import verify_output
from tests.runner import test_curate as base
from tests.runner.test_curate import ROOT, copy, median_limit

# the four-sample run, its --tiny network and its scores
made, scored = base.made, base.scored


def counting(monkeypatch) -> list[int]:
    """How many samples the network scores from now on."""
    calls: list[int] = []
    score = curate_module.Scorer.score

    def counted(self, *args):
        calls.append(1)
        return score(self, *args)

    monkeypatch.setattr(curate_module.Scorer, "score", counted)
    return calls


def test_score_look_then_regenerate_the_worst(made, scored, monkeypatch, caplog):
    out = copy(made, "workflow")
    network = str(made[1])
    command = [sys.executable, "-m", "mfsgen.cli", "curate", str(out), "--model", network, "--threads", "1"]
    first = subprocess.run(command, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, check=False)
    assert first.returncode == 0, first.stderr
    assert "round 0: 4 samples from the run" in first.stdout
    limit = median_limit(scored)
    assert compute_stats(out, pixels=False, keep=[f"curate_bad2<={limit!r}"])["kept"][f"curate_bad2<={limit!r}"] == 2
    calls = counting(monkeypatch)
    summary = curate(out, CurateSettings(network, max=limit, rounds=1), threads=1)
    assert len(calls) == 2  # the round-0 scores are reused: only the two samples made again are scored
    assert [entry["samples"] for entry in summary["rounds"]] == [2, 2]
    rows = pq.read_table(out / "index.parquet").to_pylist()
    kept = [row["key"] for row in rows if row["curate_keep"]]
    assert len(kept) == summary["kept"] and all(row["curate_keep"] == (row["curate_bad2"] <= limit) for row in rows)
    # the samples still above the bound stay out of the loaders
    loaded = open_dataset(out, where=pc.field("curate_keep"))
    assert [loaded.key(i) for i in range(len(loaded))] == kept
    # another bound: nothing scored again, what is kept follows it
    calls.clear()
    loose = curate(out, CurateSettings(network, max=100.0, rounds=1), threads=1)
    assert not calls and loose["kept"] == 4
    assert verify_output(out).ok
    # another spec is another curation: it says so and scores everything again
    with caplog.at_level(logging.WARNING, logger="mfsgen"):
        curate(out, CurateSettings(network, spec={"size": [64, 32]}), threads=1)
    assert "starting a new curation" in caplog.text and len(calls) == 4
    assert verify_output(out).ok


def test_a_finished_round_keeps_its_bound(made, scored, monkeypatch, caplog):
    out = copy(made, "bound")
    network, limit = str(made[1]), median_limit(scored)
    curate(out, CurateSettings(network, max=limit, rounds=1), threads=1)
    before = pq.read_table(out / "index.parquet").column("seed").to_pylist()
    calls = counting(monkeypatch)
    with caplog.at_level(logging.WARNING, logger="mfsgen"):
        summary = curate(out, CurateSettings(network, max=0.0, rounds=1), threads=1)
    # round 1 was made against --max limit: it is not redone, the new bound only decides what is kept
    assert "round 1 made its samples again above bad2" in caplog.text
    assert not calls and pq.read_table(out / "index.parquet").column("seed").to_pylist() == before
    assert summary["kept"] == sum(r["curate_bad2"] <= 0 for r in pq.read_table(out / "index.parquet").to_pylist())


def test_an_output_written_before_the_new_curate_columns_verifies_and_curates(made):
    out = copy(made, "older")
    added = ["curate_invalid", "curate_keep"]
    for path in [out / "index.parquet", *sorted((out / "shards").glob("*.parquet"))]:
        older = pq.read_table(path).drop_columns(added).replace_schema_metadata(None)
        signed = older.replace_schema_metadata({index_stage.ROWS_DIGEST_KEY: index_stage.rows_digest(older).encode()})
        pq.write_table(signed, path)  # as the version before wrote it: its own columns, their digest
    assert verify_output(out).ok
    assert curate(out, CurateSettings(str(made[1])), threads=1)["scored"] == 4
    assert verify_output(out).ok and "curate_keep" in pq.read_schema(out / "index.parquet").names


def test_rounds_refuse_a_depth_network_other_than_the_run_s(made, scored):
    """A model file replaced at the manifest's path since the run: the samples made again would be
    another network's (the run itself refuses such a resume)."""
    import json

    from mfsgen.runner.curate import CurateError

    out = copy(made, "other_network")
    record = json.loads((out / "run.json").read_text())
    assert set(record["models"]) == {"depth"}
    (out / "run.json").write_text(json.dumps(record | {"models": {"depth": "0" * 64}}))
    with pytest.raises(CurateError, match=r"holds a run whose depth network was the file of SHA-256 000000000000\.\.\."):
        curate(out, CurateSettings(str(made[1]), max=median_limit(scored), rounds=1), threads=1)
    assert not list((out / "curate").glob("round1/*.tar"))
