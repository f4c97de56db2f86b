"""mfsgen curate: its scores are `mfsgen eval`'s Middlebury figures for the same network on the
same pairs; --rounds 1 replaces exactly the samples above --max; a killed curation rerun gives the
same bytes."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch

from mfsgen.evaluation.benchmarks import get_benchmark
from mfsgen.evaluation.evaluate import evaluate, model_predictor
from mfsgen.evaluation.stereo_model import StereoModel
from mfsgen.loaders.export import export
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.curate import CurateSettings, curate, curation_seed
from mfsgen.runner.run import run
from mfsgen.shards.layout import is_written
from mfsgen.shards.members import all_fields, field_column
from mfsgen.shards.verify import verify_output
from tests.helpers.examples import load_script
from tests.helpers.manifests import folder_run
from tests.helpers.photos import write_photos

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A finished 4-sample run (2 shards) and the --tiny network of examples/train_stereo.py."""
    folder = tmp_path_factory.mktemp("curate")
    write_photos(folder / "photos", 4)
    raw = folder_run(folder / "photos", folder / "run", 2)
    assert run(manifest_module.validate(raw, assignments=["images.max_long_side=320"]), progress=False)["ok"] == 4
    example = load_script("examples/train_stereo.py")
    torch.manual_seed(0)
    network = example.export_onnx(example.TinyStereoNet(64), folder / "stereo.onnx")
    return folder, network


def copy(made, name: str) -> Path:
    folder, _ = made
    return Path(shutil.copytree(folder / "run", folder / name))


def member_digests(out: Path) -> dict[str, dict[str, str]]:
    rows = pq.read_table(out / "index.parquet").to_pylist()
    return {r["key"]: {f: r[f"{field_column(f)}_sha256"] for f in all_fields() if r[f"{field_column(f)}_sha256"]} for r in rows}


def tree(out: Path) -> dict[str, str]:
    """SHA-256 of every file under ``out`` but the lock."""
    return {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


@pytest.fixture(scope="module")
def scored(made):
    out = copy(made, "scored")
    curate(out, CurateSettings(str(made[1]), rounds=0), threads=1)
    return out


def test_scores_curate_finds_filed_are_said_to_be_read_not_computed(made, scored, tmp_path, caplog):
    """A folder handed over with curate/ files (its provider's, or planted: their digest is no
    secret) had every sample scored by them, and curate said nothing of it."""
    handed = Path(shutil.copytree(scored, tmp_path / "handed"))
    curate(handed, CurateSettings(str(made[1]), rounds=0), threads=1)
    [line] = [r.getMessage() for r in caplog.records if "scores were read from" in r.getMessage()]
    assert line.startswith(f"curate: 4 samples' scores were read from {handed / 'curate'}, filed by an earlier curate")
    caplog.clear()
    curate(copy(made, "fresh"), CurateSettings(str(made[1]), rounds=0), threads=1)
    assert not [r for r in caplog.records if "scores were read from" in r.getMessage()]


def test_scores_are_mfsgen_eval_figures_on_the_exported_pairs(made, scored):
    rows = pq.read_table(scored / "index.parquet").to_pylist()
    assert all(r["curate_round"] == 0 and 0 <= r["curate_bad2"] <= 100 for r in rows)
    export(scored, made[0] / "middlebury", "middlebury", progress=False)
    bench = get_benchmark("middlebury")
    report = evaluate(bench, made[0] / "middlebury" / "trainingF", model_predictor(StereoModel(made[1]), bench), split="all")
    by_name = {image["name"]: image for image in report["images"]}
    assert sorted(by_name) == sorted(r["key"] for r in rows)
    for row in rows:
        assert row["curate_bad2"] == pytest.approx(by_name[row["key"]]["bad2_all"], rel=1e-12, abs=1e-12)
        assert row["curate_epe"] == pytest.approx(by_name[row["key"]]["epe_all"], rel=1e-6)
    # the reader's filter selects on them
    limit = float(np.median([r["curate_bad2"] for r in rows]))
    kept = open_dataset(scored, where=pc.field("curate_bad2") <= limit)
    assert len(kept) == sum(r["curate_bad2"] <= limit for r in rows)


def median_limit(scored: Path) -> float:
    scores = sorted(pq.read_table(scored / "index.parquet").column("curate_bad2").to_pylist())
    return (scores[1] + scores[2]) / 2  # two samples above, two below


@pytest.fixture(scope="module")
def regenerated(made, scored):
    out = copy(made, "regenerated")
    summary = curate(out, CurateSettings(str(made[1]), max=median_limit(scored), rounds=1), threads=1)
    return out, summary


def test_one_round_replaces_exactly_the_samples_above_the_threshold(made, scored, regenerated):
    out, summary = regenerated
    limit = median_limit(scored)
    before = {r["key"]: r for r in pq.read_table(scored / "index.parquet").to_pylist()}
    above = {key for key, r in before.items() if r["curate_bad2"] > limit}
    assert len(above) == 2 and summary["rounds"][1]["samples"] == 2
    old, new = member_digests(scored), member_digests(out)
    after = {r["key"]: r for r in pq.read_table(out / "index.parquet").to_pylist()}
    dataset = open_dataset(out)
    provenance = {dataset.key(i): dataset[i]["provenance"] for i in range(len(dataset))}
    for key in before:
        if key in above:
            assert new[key]["right.png"] != old[key]["right.png"] and new[key]["left.png"] == old[key]["left.png"]
            assert after[key]["seed"] == curation_seed(before[key]["seed"], 1) == provenance[key]["seed"]
            assert after[key]["curate_round"] == provenance[key]["curate_round"] == 1
        else:
            assert new[key] == old[key]  # every member byte for byte
            assert after[key]["curate_round"] == provenance[key]["curate_round"] == 0
    assert verify_output(out).ok
    # --overwrite knows every file a curation writes (and deletes only those)
    assert all(is_written(name) for name in tree(out) if name.startswith("curate/"))
    # the run itself sees every shard complete: a rerun changes nothing
    again = Path(shutil.copytree(out, made[0] / "rerun"))
    manifest = manifest_module.load(out / "manifest.resolved.yaml")
    run(manifest.with_output(str(again)), progress=False)
    assert tree(again / "shards") == tree(out / "shards")


@pytest.mark.slow  # three curation processes (~25 s on 2 cores)
def test_a_killed_curation_rerun_gives_the_same_bytes(made, scored, regenerated):
    out = copy(made, "killed")
    command = [sys.executable, "-m", "mfsgen.cli", "curate", str(out), "--model", str(made[1])]
    command += ["--max", repr(median_limit(scored)), "--rounds", "1", "--threads", "1"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for marker in ("curate/round0/000000.scores.parquet", "curate/round1/000000_staged.json"):
        process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not (out / marker).exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        process.send_signal(signal.SIGKILL)
        process.wait()
        assert not (out / "curate/done.json").exists()
    finished = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert finished.returncode == 0, finished.stderr[-2000:]
    assert tree(out) == tree(regenerated[0])


def test_a_curation_killed_in_a_later_round_s_commit_keeps_the_earlier_round_s_records(made, scored, monkeypatch):
    """Killed once round 2 had copied its files over a shard's, before its marker: the rerun's
    round 1 took the shard for other content and deleted its own staged and regenerated records."""
    from mfsgen.common.storage import Storage

    settings = CurateSettings(
        str(made[1]), max=min(r["curate_bad2"] for r in pq.read_table(scored / "index.parquet").to_pylist()) - 1e-6, rounds=2
    )
    uninterrupted = copy(made, "two_rounds")
    curate(uninterrupted, settings, threads=1)
    assert (uninterrupted / "curate/round2/000000_regenerated.json").exists()  # round 2 made a sample of shard 0 again
    killed = copy(made, "two_rounds_killed")
    put_bytes = Storage.put_bytes

    def killed_before_the_marker(self: Storage, url: str, data: bytes) -> None:
        if str(url).endswith("round2/000000_regenerated.json"):
            raise KeyboardInterrupt
        put_bytes(self, url, data)

    with monkeypatch.context() as patched:
        patched.setattr(Storage, "put_bytes", killed_before_the_marker)
        with pytest.raises(KeyboardInterrupt):
            curate(killed, settings, threads=1)
    curate(killed, settings, threads=1)
    assert tree(killed) == tree(uninterrupted)


def test_ctrl_c_in_curate_says_how_to_resume_as_run_does(made, monkeypatch):
    from click.testing import CliRunner

    from mfsgen.cli import INTERRUPTED, main
    from mfsgen.runner import curate as curate_module

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(curate_module, "curate_lines", interrupted)
    result = CliRunner().invoke(main, ["curate", str(made[0] / "run"), "--model", str(made[1]), "--threads", "1"])
    assert result.exit_code == 130 and INTERRUPTED in result.stderr


def test_the_network_runs_on_one_thread_unless_told_not_the_machines_cores(made, monkeypatch):
    """A network's floats depend on ONNX Runtime's thread count: the default is a number, not the cores."""
    from click.testing import CliRunner

    from mfsgen.cli import main
    from mfsgen.runner import curate as curate_module

    counts = []

    def capture(out_dir, settings, *, threads):
        counts.append(threads)
        return iter(())

    monkeypatch.setattr(curate_module, "curate_lines", capture)
    for extra in ([], ["--threads", "3"]):
        result = CliRunner().invoke(main, ["curate", str(made[0] / "run"), "--model", str(made[1]), *extra])
        assert result.exit_code == 0, result.output
    assert counts == [1, 3]


def test_stats_show_the_scores_and_what_a_filter_keeps(scored):
    from mfsgen.loaders.stats import compute_stats, format_stats, plot_stats

    limit = median_limit(scored)
    result = compute_stats(scored, pixels=False, keep=[f"curate_bad2<={limit!r}"])
    assert {"curate_bad2", "curate_epe"} <= set(result["columns"])
    assert result["kept"][f"curate_bad2<={limit!r}"] == len(open_dataset(scored, where=pc.field("curate_bad2") <= limit)) == 2
    assert "keeps 2 of 4 ok samples" in format_stats(result)
    assert plot_stats(result).startswith(b"\x89PNG")
    with pytest.raises(ValueError, match="no column 'curate_bad3'"):
        compute_stats(scored, pixels=False, keep=["curate_bad3<=1"])
    with pytest.raises(ValueError, match="is not COLUMN OP VALUE"):
        compute_stats(scored, pixels=False, keep=["curate_bad2 ~ 1"])
