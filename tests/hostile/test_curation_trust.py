"""Curation checks what it trusts (issue 31, items 3, 4, 5 and 8).

A shard that `mfsgen run` made again, or a row `--retry-failed` turned ok, is scored again and
never gets the scores or round of other content; `verify` compares `curate_round` with the
provenance and the scores with the curation's records. A network that gives NaN or ±inf keeps
nothing. Curate refuses an output it cannot trust (exit 2) and re-signs nothing. A killed
curation's temporaries are removed by the next one (links left alone) and reported by `verify`.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from onnx import TensorProto, helper, numpy_helper

from mfsgen.common.storage import Storage
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.curate import CurateSettings, Curation, UnfinishedOutputError, curate
from mfsgen.runner.run import run
from mfsgen.runner.safety import UnsafeOutputError
from mfsgen.shards import index as index_stage
from mfsgen.shards.curation import SCORES_SCHEMA
from mfsgen.shards.layout import UnsafePathError
from mfsgen.shards.verify import verify_output
from tests.runner import test_curate as base
from tests.runner.test_curate import ROOT, copy, median_limit, tree

# the four-sample run, its --tiny network, its scores and its round of regeneration
made, scored, regenerated = base.made, base.scored, base.regenerated


def rows(out: Path) -> dict[str, dict]:
    return {row["key"]: row for row in pq.read_table(out / "index.parquet").to_pylist()}


def problems(out: Path, kind: str) -> list[str]:
    return [str(problem) for problem in verify_output(out).problems if problem.kind == kind]


def rerun(out: Path, *, retry_failed: bool = False) -> None:
    manifest = manifest_module.load(out / "manifest.resolved.yaml")
    run(manifest.with_output(str(out)), retry_failed=retry_failed, progress=False)


def curate_cli(out: Path, model: Path, *extra: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "mfsgen.cli", "curate", str(out), "--model", str(model), "--threads", "1", *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=120, check=False)


def resign(path: Path, change) -> None:
    """Rewrite a parquet index with ``change`` applied to its rows and a fresh digest (what the
    earlier curation did to stale rows)."""
    table = index_stage.read_table(str(path))
    compression = index_stage.SHARD_INDEX_COMPRESSION if path.parent.name == "shards" else index_stage.INDEX_COMPRESSION
    index_stage.write_table(index_stage.rows_to_table([change(row) for row in table.to_pylist()]), str(path), compression)


def test_a_remade_shard_is_scored_again_and_made_again_as_before(made, scored, regenerated):
    out = Path(shutil.copytree(regenerated[0], made[0] / "remade"))
    before = rows(out)
    for name in ("000000.tar", "000000.parquet", "000000_stats.json"):
        (out / "shards" / name).unlink()
    rerun(out)  # what the docs advise for a damaged shard: the run's own samples again
    remade = rows(out)
    assert all(remade[key]["curate_round"] is None for key in ("000000000", "000000001"))
    assert verify_output(out).ok
    # the earlier curation then wrote its old scores and rounds onto the new samples: verify says so
    stale = {key: {name: value for name, value in row.items() if name.startswith("curate_")} for key, row in before.items()}
    resign(out / "index.parquet", lambda row: row | stale[row["key"]])
    found = problems(out, "bad_row")
    assert any("curate_round is 1, its provenance records 0" in text for text in found), found
    assert any("disagrees with the curation's score of its content" in text for text in found), found
    # the same curation again: the remade samples are scored, those above the bound made again, as before
    summary = curate(out, CurateSettings(str(made[1]), max=median_limit(scored), rounds=1), threads=1)
    assert summary["scored"] == 4
    made_again, first = tree(out / "shards"), tree(regenerated[0] / "shards")
    assert {name: made_again[name] for name in first if "_stats" not in name} == {
        name: digest for name, digest in first.items() if "_stats" not in name
    }  # the stats record the run's timings
    assert rows(out) == rows(regenerated[0])
    assert verify_output(out).ok


def test_a_row_retry_failed_turned_ok_is_scored(made, tmp_path):
    photos = tmp_path / "photos"
    shutil.copytree(made[0] / "photos", photos)
    good = (photos / "photo_03.jpg").read_bytes()
    (photos / "photo_03.jpg").write_bytes(b"not a jpeg")
    raw = {
        "name": "cur",
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(tmp_path / "run"), "samples_per_shard": 2},
        "executor": {"backend": "sequential"},
    }
    out = tmp_path / "run"
    assert run(manifest_module.validate(raw, assignments=["images.max_long_side=320"]), progress=False)["failed"] == 1
    curate(out, CurateSettings(str(made[1])), threads=1)
    assert rows(out)["000000003"]["curate_bad2"] is None
    (photos / "photo_03.jpg").write_bytes(good)
    rerun(out, retry_failed=True)
    summary = curate(out, CurateSettings(str(made[1])), threads=1)
    assert summary["scored"] == 4
    fixed = rows(out)["000000003"]
    assert fixed["status"] == "ok" and fixed["curate_round"] == 0 and np.isfinite(fixed["curate_bad2"])
    assert verify_output(out).ok


def broken_stereo(path: Path, kind: str) -> Path:
    """A stereo graph whose disparity is non-finite: ``nan``, ``inf`` or ``neginf`` everywhere, or
    ``partly`` (NaN where the left view's red channel is below a half, else 1 px)."""
    half = numpy_helper.from_array(np.array(0.5, np.float32), "half")
    zero = numpy_helper.from_array(np.array(0.0, np.float32), "zero")
    one = numpy_helper.from_array(np.array(1.0, np.float32), "one")
    minus = numpy_helper.from_array(np.array(-1.0, np.float32), "minus")
    start, end, axis = (numpy_helper.from_array(np.array([v], np.int64), n) for v, n in ((0, "start"), (1, "end"), (1, "axis")))
    nodes = [helper.make_node("Slice", ["left", "start", "end", "axis"], ["red"])]  # (N, 1, H, W)
    if kind == "partly":
        nodes += [
            helper.make_node("Sub", ["red", "half"], ["shifted"]),
            helper.make_node("Sqrt", ["shifted"], ["root"]),  # NaN below a half
            helper.make_node("Mul", ["root", "zero"], ["nought"]),
            helper.make_node("Add", ["nought", "one"], ["map"]),
        ]
    else:
        numerator = {"nan": "zero", "inf": "one", "neginf": "minus"}[kind]
        nodes += [
            helper.make_node("Mul", ["red", "zero"], ["nothing"]),
            helper.make_node("Add", ["nothing", numerator], ["top"]),
            helper.make_node("Div", ["top", "zero"], ["map"]),
        ]
    nodes.append(helper.make_node("Squeeze", ["map", "axis"], ["disparity"]))
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, ["n", 3, "h", "w"]) for name in ("left", "right")]
    output = helper.make_tensor_value_info("disparity", TensorProto.FLOAT, None)
    graph = helper.make_graph(nodes, "broken", inputs, [output], [half, zero, one, minus, start, end, axis])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


@pytest.mark.parametrize("kind", ["nan", "inf", "neginf", "partly"])
def test_a_network_without_finite_predictions_keeps_nothing(made, kind):
    out = copy(made, f"broken_{kind}")
    network = broken_stereo(made[0] / f"{kind}.onnx", kind)
    summary = curate(out, CurateSettings(str(network), spec={"normalisation": "none", "size": [64, 32]}), threads=1)
    assert summary["kept"] == 0 and summary["invalid"] == summary["scored"] == 4
    for row in rows(out).values():
        assert row["curate_invalid"] > 0 and row["curate_keep"] is False
        if kind != "partly":
            assert row["curate_invalid"] == 100
    assert verify_output(out).ok


def test_a_sample_without_a_valid_score_is_made_again(made):
    out = copy(made, "broken_rounds")
    network = broken_stereo(made[0] / "nan_rounds.onnx", "nan")
    summary = curate(out, CurateSettings(str(network), spec={"size": [64, 32]}, rounds=1), threads=1)
    assert [entry["samples"] for entry in summary["rounds"]] == [0, 4]
    assert all(row["curate_round"] == 1 for row in rows(out).values())
    assert verify_output(out).ok


def test_curate_refuses_a_shard_parquet_that_does_not_match_its_digest(made):
    out = copy(made, "bad_digest")
    shard = out / "shards" / "000001.parquet"
    table = pq.read_table(shard)
    seeds = table.column("seed").to_pylist()
    changed = table.set_column(table.schema.get_field_index("seed"), "seed", [[seeds[0] + 1, *seeds[1:]]])
    pq.write_table(changed, shard)  # the recorded digest stays: the rows no longer match it
    damaged = shard.read_bytes()
    finished = curate_cli(out, made[1])
    assert finished.returncode == 2, finished.stderr
    assert "000001.parquet" in finished.stderr and "Traceback" not in finished.stderr
    assert shard.read_bytes() == damaged and not (out / "curate").exists()
    assert problems(out, "bad_digest")


def test_curate_refuses_a_run_stopped_part_way(made, tmp_path):
    out = copy(made, "part_way")
    other = tmp_path / "other"
    # another manifest's rerun, stopped after its first shard: shard 0 is new, shard 1 the old run's
    raw = {
        "name": "cur",
        "seed": 7,
        "inputs": [{"path": str(made[0] / "photos")}],
        "output": {"dir": str(other), "samples_per_shard": 2},
        "executor": {"backend": "sequential"},
    }
    run(manifest_module.validate(raw, assignments=["images.max_long_side=320"]), progress=False)
    for name in ("000000.tar", "000000.parquet", "000000_stats.json"):
        shutil.copy(other / "shards" / name, out / "shards" / name)
    shutil.copy(other / "run.json", out / "run.json")
    with pytest.raises(UnfinishedOutputError, match="another manifest or input list"):
        curate(out, CurateSettings(str(made[1])), threads=1)
    (out / "shards" / "000001_stats.json").unlink()  # a shard whose marker a rerun deleted
    with pytest.raises(UnfinishedOutputError, match="000001_stats.json is missing"):
        curate(out, CurateSettings(str(made[1])), threads=1)
    assert not (out / "curate").exists()


def test_curate_refuses_an_index_that_does_not_list_the_shards(made):
    out = copy(made, "stale_index")
    # a shard rewritten after index.parquet was merged (a --retry-failed rerun stopped before its merge)
    resign(out / "index.parquet", lambda row: row | {"scale": row["scale"] / 2 if row["index"] == 3 else row["scale"]})
    with pytest.raises(UnfinishedOutputError, match="does not hold the rows of shards/000001.parquet"):
        curate(out, CurateSettings(str(made[1])), threads=1)


def test_curate_refuses_to_regenerate_from_inputs_that_are_gone(made, scored):
    out = copy(made, "inputs_gone")
    photos = made[0] / "photos"
    photos.rename(made[0] / "photos_away")  # the run's inputs, gone for this test only
    try:
        with pytest.raises(UnfinishedOutputError, match="are gone"):
            curate(out, CurateSettings(str(made[1]), max=median_limit(scored), rounds=1), threads=1)
    finally:
        (made[0] / "photos_away").rename(photos)
    (out / "inputs.parquet").unlink()
    with pytest.raises(UnfinishedOutputError, match="inputs.parquet"):
        curate(out, CurateSettings(str(made[1])), threads=1)


def test_verify_checks_depth_cache_paths(made):
    out = copy(made, "depth_cache")
    assert verify_output(out).ok
    for path in ("../../outside/ab/" + "ab" * 32 + ".exr", "/etc/passwd", "depth_cache/../../x.exr"):
        for parquet in (out / "index.parquet", out / "shards" / "000000.parquet"):
            resign(parquet, lambda row, path=path: row | {"depth_cache": path if row["index"] == 0 else None})
        assert any("depth_cache" in text for text in problems(out, "bad_row")), path
        if ".." in path:  # the reader opens no path that climbs out
            with pytest.raises(UnsafePathError):
                open_dataset(out).depth(0)
    elsewhere = "http://127.0.0.1:9/ab/ab" + "0" * 62 + ".exr"  # a downloaded folder's row naming another host
    for parquet in (out / "index.parquet", out / "shards" / "000000.parquet"):
        resign(parquet, lambda row: row | {"depth_cache": elsewhere if row["index"] == 0 else None})
    assert any("depth_cache" in text for text in problems(out, "bad_row"))
    with pytest.raises(UnsafePathError, match="is not an entry of .* nor of the run's depth.cache_dir"):
        open_dataset(out).depth(0)  # refused before any request
    entry = "depth_cache/ab/ab" + "0" * 62 + ".exr"  # what a run with depth.cache writes
    for parquet in (out / "index.parquet", out / "shards" / "000000.parquet"):
        resign(parquet, lambda row: row | {"depth_cache": entry if row["index"] == 0 else None})
    assert not problems(out, "bad_row")
    # a folder `mfsgen merge` made has no manifest: its parts' caches outside it are entries too
    (out / "manifest.resolved.yaml").unlink()
    for path, found in (("/data/cache/ab/ab" + "0" * 62 + ".exr", False), ("/data/../etc/ab/ab" + "0" * 62 + ".exr", True)):
        for parquet in (out / "index.parquet", out / "shards" / "000000.parquet"):
            resign(parquet, lambda row, path=path: row | {"depth_cache": path if row["index"] == 0 else None})
        assert bool(problems(out, "bad_row")) == found, path


def test_a_killed_curations_temporaries_are_reported_and_removed(made, scored, tmp_path):
    out = copy(made, "temporaries")
    limit = median_limit(scored)
    curate(out, CurateSettings(str(made[1]), max=limit, rounds=1), threads=1)
    leftover = out / "curate" / "round1" / f".000000.tar.tmp-{2**22 + 1}"
    leftover.write_bytes(b"half a tar")
    summary_left = out / "curate" / ".done.json.tmp-77"
    summary_left.write_bytes(b"{")
    found = problems(out, "extra_file")
    assert any("round1/.000000.tar.tmp-" in text and "temporary" in text for text in found), found
    assert any("curate/.done.json.tmp-77 is a temporary" in text for text in found), found
    curate(out, CurateSettings(str(made[1]), max=limit, rounds=1), threads=1)
    assert not leftover.exists() and not summary_left.exists()
    assert verify_output(out).ok
    # a link named like a temporary: reported, the curation refused, the file it leads to untouched
    victim = tmp_path / "users_file"
    victim.write_text("keep me")
    link = out / "curate" / "round1" / ".000001.tar.tmp-12"
    link.symlink_to(victim)
    assert any("round1/.000001.tar.tmp-12 is a link" in text for text in problems(out, "extra_file"))
    with pytest.raises(UnsafeOutputError, match="symbolic links"):
        curate(out, CurateSettings(str(made[1]), max=limit, rounds=1), threads=1)
    assert link.is_symlink() and victim.read_text() == "keep me"


def test_done_json_records_the_bound(made, regenerated, scored):
    out, summary = regenerated
    done = json.loads((out / "curate" / "done.json").read_text())
    assert done == summary and done["settings"]["max"] == median_limit(scored)
    stopped = Path(shutil.copytree(out, made[0] / "no_done"))
    (stopped / "curate" / "done.json").unlink()  # what keeps the samples is then unknown
    assert any("done.json" in text for text in problems(stopped, "missing_file"))


@pytest.mark.parametrize(
    ("key", "value", "problem"),
    [("max", "x", "settings.max 'x' is no number"), ("metric", "nope", "settings.metric 'nope' is none of bad1")],
)
def test_a_done_json_stating_no_bound_is_a_problem(made, regenerated, key, value, problem):
    """An edited bound was a TypeError or KeyError traceback of verify (and a merge of it)."""
    out = Path(shutil.copytree(regenerated[0], made[0] / f"bound_{key}"))
    done = json.loads((out / "curate" / "done.json").read_text())
    (out / "curate" / "done.json").write_text(json.dumps({**done, "settings": {**done["settings"], key: value}}))
    assert any(problem in text for text in problems(out, "missing_file")), problems(out, "missing_file")


def test_scores_that_do_not_match_their_digest_are_refused(made, scored):
    out = Path(shutil.copytree(scored, made[0] / "bad_scores"))
    path = out / "curate" / "round0" / "000000.scores.parquet"
    table = pq.read_table(path)
    good = table.column("curate_bad2").to_pylist()
    pq.write_table(table.set_column(table.schema.get_field_index("curate_bad2"), "curate_bad2", [[0.0, *good[1:]]]), path)
    assert any("000000.scores.parquet" in text for text in problems(out, "bad_digest"))
    with pytest.raises(UnfinishedOutputError, match="scores it cannot trust"):
        curate(out, CurateSettings(str(made[1])), threads=1)


def test_scores_filed_under_another_round_are_refused(made, scored):
    out = Path(shutil.copytree(scored, made[0] / "other_round"))
    path = out / "curate" / "round0" / "000000.scores.parquet"
    table = index_stage.read_parquet(str(path), schema=SCORES_SCHEMA)
    # re-signed, as anyone can: the summary would list every round up to this one
    rows = [row | {"round": 2**31 - 1} for row in table.to_pylist()]
    index_stage.write_table(pa.Table.from_pylist(rows, schema=SCORES_SCHEMA), str(path))
    found = problems(out, "bad_digest")
    assert any("round0/000000.scores.parquet: it holds scores of round 2147483647" in text for text in found), found
    with pytest.raises(UnfinishedOutputError, match="scores it cannot trust"):
        curate(out, CurateSettings(str(made[1])), threads=1)


def test_a_planted_round_folder_is_not_a_loop_over_every_round_below_it(made, scored):
    out = copy(made, "planted_round")
    (out / "curate" / "round99999999999").mkdir(parents=True)
    finished = curate_cli(out, made[1], "--rounds", "1", "--max", repr(median_limit(scored)))
    assert finished.returncode == 0, finished.stderr


def test_a_provenance_round_is_a_row_of_done_json_not_a_loop_bound(made):
    """A re-signed provenance may name any round: done.json lists the rounds samples name, so a
    round of 2**62 is one more entry, not a loop over every round below it."""
    settings = CurateSettings(str(made[1]), rounds=1)
    score = {"curate_keep": True, "curate_invalid": 0, f"curate_{settings.metric}": 0.5}
    merged = pa.Table.from_pylist([score | {"curate_round": made_in} for made_in in (0, 1, 2**62)])
    summary = Curation(layout=None, settings=settings, scorer=None).summary(merged)  # type: ignore[arg-type]
    assert [entry["round"] for entry in summary["rounds"]] == [0, 1, 2**62]
    assert [entry["samples"] for entry in summary["rounds"]] == [1, 1, 1]


def test_a_folder_at_a_staged_file_name_is_refused_never_emptied(made, scored, regenerated):
    out = Path(shutil.copytree(regenerated[0], made[0] / "staged_folder"))
    folder = out / "curate" / "round1" / "000000.tar"  # a rerun removes the staged copies a commit left
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    finished = curate_cli(out, made[1], "--rounds", "1", "--max", repr(median_limit(scored)))
    assert finished.returncode == 1 and "Traceback" not in finished.stderr, finished.stderr
    assert f"{folder} is a folder, not a file: mfsgen deletes only the file it wrote there" in finished.stderr
    assert (folder / "notes.txt").read_text() == "mine"


class Stopped(Exception):
    """Stands for a kill at a chosen write."""


def test_a_commit_stopped_half_way_is_done_again(made, scored, regenerated, monkeypatch):
    out = copy(made, "half_commit")
    put = Storage.put_bytes

    def stop_after_a_shard_parquet(self, url, data):
        put(self, url, data)
        if Path(url).parent.name == "shards" and Path(url).suffix == ".parquet" and (out / "curate" / "round1").is_dir():
            raise Stopped(url)  # the tar and the parquet copied over, the stats not yet, index.parquet not merged

    monkeypatch.setattr(Storage, "put_bytes", stop_after_a_shard_parquet)
    settings = CurateSettings(str(made[1]), max=median_limit(scored), rounds=1)
    with pytest.raises(Stopped):
        curate(out, settings, threads=1)
    monkeypatch.undo()
    assert not verify_output(out).ok  # the shard and index.parquet disagree until the commit is done again
    curate(out, settings, threads=1)
    assert tree(out) == tree(regenerated[0])


def test_regenerating_refuses_input_rows_at_chained_fsspec_urls(made):
    """An output folder handed over with inputs.parquet rows at ``simplecache::file://...`` made
    curate --rounds copy the inputs into the system's temporary folder (fsspec's cache layer)."""
    from mfsgen.runner.curate import CurateError, Regenerator
    from mfsgen.shards.layout import OutputLayout

    out = copy(made, "chained_roots")
    rows = pq.read_table(out / "inputs.parquet").to_pylist()
    rows[1]["root"] = f"simplecache::file://{rows[1]['root']}"
    index_stage.write_table(pa.Table.from_pylist(rows), str(out / "inputs.parquet"))
    with pytest.raises(CurateError, match=r"names input 1 at a chained fsspec URL \('simplecache::file://"):
        Regenerator.for_output(OutputLayout(str(out)))
