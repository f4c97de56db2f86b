"""Runner integrity (issue 11): nothing lost, nothing silently wrong. Runs `mfsgen run` as a user does."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import yaml
from click.testing import CliRunner

from mfsgen.cli import main


def _photo(seed: int, width: int = 640, height: int = 400) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (height // 16, width // 16, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC), (0, 0), 2)


def write_manifest(tmp_path: Path, folder: Path, **sections) -> Path:
    raw = {
        "name": "integrity",
        "seed": 3,
        "pipeline": "mfs",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 2},
        "executor": {"backend": "sequential", "n_jobs": 1},
        "depth": {"model": "builtin"},
        **sections,
    }
    path = tmp_path / "manifest.yaml"
    path.write_text(json.dumps(raw))  # JSON is YAML
    return path


def mfsgen(*args: str):
    result = CliRunner().invoke(main, [*args])
    return result


def test_one_good_image_and_one_empty_file(tmp_path):
    """#10: the good image must not fail for want of a decodable background."""
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "good.jpg"), _photo(0))
    (folder / "zero.jpg").write_bytes(b"")
    result = mfsgen("run", str(write_manifest(tmp_path, folder)), "--no-progress")
    assert result.exit_code == 0, result.output
    rows = {r["source"]: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    assert rows["good.jpg"]["status"] == "ok", rows["good.jpg"]["error"]
    assert rows["zero.jpg"]["status"] == "failed" and rows["zero.jpg"]["error"] == "decode: empty file"


def test_a_duplicate_key_in_a_manifest_or_pipeline_is_refused(tmp_path):
    """#10: PyYAML keeps the last of two keys; a manifest must not lose a section silently."""
    folder = tmp_path / "photos"
    folder.mkdir()
    text = yaml.safe_dump(json.loads(write_manifest(tmp_path, folder).read_text()), sort_keys=False)
    duplicated = tmp_path / "dup.yaml"
    duplicated.write_text(text + "seed: 4\n")
    result = mfsgen("validate", str(duplicated))
    assert result.exit_code == 2
    line = text.count("\n") + 1
    expected = f"mfsgen: error: {duplicated}: duplicate key 'seed' (first given at line 2) at line {line}, column 1"
    assert result.stderr.strip() == expected
    pipeline = tmp_path / "p.yaml"
    pipeline.write_text(
        "description: x\ndescription: y\nsteps:\n  - images: {}\n  - depth: {}\n  - synthesis: {}\n  - encode: {}\n"
    )
    result = mfsgen("validate", str(write_manifest(tmp_path, folder, pipeline=str(pipeline))))
    assert result.exit_code == 2 and "duplicate key 'description' (first given at line 1) at line 2" in result.stderr


def tars(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.tar"))}


def index_rows(out: Path) -> list[dict]:
    return pq.read_table(out / "index.parquet").to_pylist()


def _photos_with_a_broken_one(tmp_path: Path, count: int = 4) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(count):
        cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    (folder / "p1b.jpg").write_bytes(b"\xff\xd8\xff\xe0 broken")  # shard 0: p0, p1, p1b
    return folder


def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as handle:
        handle.seek(offset)
        byte = handle.read(1)[0]
        handle.seek(offset)
        handle.write(bytes([byte ^ 0x10]))


def test_retry_failed_redoes_samples_whose_members_are_corrupt(tmp_path):
    """#1: a good sample is copied only if its bytes still have the recorded SHA-256."""
    folder = _photos_with_a_broken_one(tmp_path)
    manifest = write_manifest(tmp_path, folder, output={"dir": str(tmp_path / "out"), "samples_per_shard": 3})
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    out = tmp_path / "out"
    before = {r["key"]: r for r in index_rows(out)}
    row = next(r for r in before.values() if r["source"] == "p0.jpg")
    _flip(out / row["tar"], row["right_offset"] + row["right_size"] // 2)
    corrupt = (out / row["tar"]).read_bytes()[row["right_offset"] : row["right_offset"] + row["right_size"]]
    result = mfsgen("run", str(manifest), "--retry-failed", "--no-progress")
    assert result.exit_code == 0, result.output
    assert mfsgen("verify", str(out), "--no-progress").exit_code == 0  # every recorded SHA-256 holds
    after = {r["key"]: r for r in index_rows(out)}
    redone = after[row["key"]]
    data = (out / redone["tar"]).read_bytes()[redone["right_offset"] : redone["right_offset"] + redone["right_size"]]
    assert data != corrupt  # made again, not copied
    # The intact sample of the retried shard was copied as it was; the other shard was not touched.
    assert after["000000001"]["right_sha256"] == before["000000001"]["right_sha256"]
    assert after["000000003"] == before["000000003"]


def test_a_retry_failed_interrupted_in_its_merge_resumes_to_a_summary_of_its_samples(tmp_path, monkeypatch):
    """Ctrl-C (or a kill) while --retry-failed merges the index, once every failed row is redone:
    the rerun has nothing to do, and its summary.json counts the shards' samples, not the failed
    ones of the summary the first run left."""
    from mfsgen.runner import run as run_module
    from mfsgen.shards.verify import verify_output

    folder = _photos_with_a_broken_one(tmp_path)
    manifest = write_manifest(tmp_path, folder, output={"dir": str(tmp_path / "out"), "samples_per_shard": 3})
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    cv2.imwrite(str(folder / "p1b.jpg"), _photo(9))
    out = tmp_path / "out"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    with monkeypatch.context() as patched:
        patched.setattr(run_module.index_stage, "merge", interrupted)
        assert mfsgen("run", str(manifest), "--retry-failed", "--no-progress").exit_code == 130
    result = mfsgen("run", str(manifest), "--retry-failed", "--no-progress")
    assert result.exit_code == 0 and "5 samples, 0 failed" in result.stdout, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["ok"], summary["failed"], summary["failures_by_code"]) == (5, 0, {})
    report = verify_output(out)
    assert report.ok, [str(p) for p in report.problems]


def test_resume_redoes_an_emptied_or_truncated_tar_and_a_damaged_shard_index(tmp_path):
    """#2: a shard is complete only if its tar has the size its stats record and its parquet reads."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(4):
        cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    manifest = write_manifest(tmp_path, folder)
    out = tmp_path / "out"
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    clean, clean_index = tars(out), index_rows(out)
    (out / "shards/000000.tar").write_bytes(b"")
    data = (out / "shards/000001.tar").read_bytes()
    (out / "shards/000001.tar").write_bytes(data[: len(data) - 4096])
    result = mfsgen("run", str(manifest), "--no-progress")
    assert result.exit_code == 0 and "(2 of 2 shards processed)" in result.stdout, result.output
    assert tars(out) == clean and index_rows(out) == clean_index
    parquet = out / "shards/000001.parquet"
    parquet.write_bytes(parquet.read_bytes()[:100])
    result = mfsgen("run", str(manifest), "--no-progress")
    assert result.exit_code == 0 and "(1 of 2 shards processed)" in result.stdout, result.output
    assert tars(out) == clean and index_rows(out) == clean_index


def test_stale_index_temporary_is_removed_and_a_noop_rerun_keeps_the_statistics(tmp_path):
    """#8: a partial .index.parquet.tmp-* from a full disk does not survive a rerun; a rerun that
    does nothing keeps the real run's statistics in summary.json and records itself apart."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    manifest = write_manifest(tmp_path, folder)
    out = tmp_path / "out"
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    first = json.loads((out / "summary.json").read_text())
    (out / ".index.parquet.tmp-99999").write_bytes(b"PAR1 partial")
    result = mfsgen("run", str(manifest), "--no-progress")
    assert result.exit_code == 0 and "(0 of 1 shards processed)" in result.stdout
    assert not list(out.glob(".*.tmp-*"))
    summary = json.loads((out / "summary.json").read_text())
    assert {k: v for k, v in summary.items() if k != "reruns"} == first
    [rerun] = summary["reruns"]
    assert rerun["shards_processed"] == 0 and rerun["seconds"] > 0


def test_a_worker_probe_a_killed_cluster_run_left_is_named_by_verify_and_removed_by_the_next_run(tmp_path):
    """The probe a cluster run writes for its workers to look for (removed at once) stays when the
    run is killed meanwhile: verify calls it a temporary, the next run removes it; a look-alike of
    another shape is not mfsgen's."""
    folder = tmp_path / "photos"
    folder.mkdir()
    cv2.imwrite(str(folder / "p0.jpg"), _photo(0))
    manifest = write_manifest(tmp_path, folder)
    out = tmp_path / "out"
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    (out / ".worker-probe-0123456789abcdef").touch()
    (out / ".worker-probe-mine").touch()
    report = mfsgen("verify", str(out), "--no-progress")
    assert ".worker-probe-0123456789abcdef is a temporary a killed run left (the next run removes it)" in report.output
    assert ".worker-probe-mine is not a file mfsgen writes in an output folder" in report.output
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    assert sorted(p.name for p in out.glob(".worker-probe-*")) == [".worker-probe-mine"]


def test_a_full_disk_names_the_file_and_leaves_no_partial_file(tmp_path, monkeypatch):
    """#8: an error writing the output says which file; its temporary is removed."""
    import errno
    import os

    from mfsgen.common import atomic

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "fsync", full)
    target = tmp_path / "index.parquet"
    try:
        atomic.atomic_write_bytes(target, b"x" * 1000)
    except OSError as error:
        assert error.errno == errno.ENOSPC and str(target) in str(error)
    else:
        raise AssertionError("no error")
    assert list(tmp_path.iterdir()) == []


def test_a_full_disk_while_writing_a_shard_names_the_tar(tmp_path, monkeypatch):
    import errno

    from mfsgen.shards import writer as writer_module

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(writer_module.os, "fsync", full)
    tar = tmp_path / "shards" / "000000.tar"
    try:
        with writer_module.ShardWriter(tar) as writer:
            writer.add("000000000", {"json": b"{}"})
    except OSError as error:
        assert error.errno == errno.ENOSPC and str(tar) in str(error)
    else:
        raise AssertionError("no error")
    assert list((tmp_path / "shards").iterdir()) == []


def _parallel_run(tmp_path: Path, name: str = "out", count: int = 4, **sections):
    """A CLI run into tmp_path/name in a subprocess with two loky workers, one sample per shard
    (the photos, in tmp_path/photos, are shared by the runs of one test); sections: manifest
    sections to add (``synthesis={...}``)."""
    import subprocess
    import sys

    folder = tmp_path / "photos"
    if not folder.exists():
        folder.mkdir()
        for i in range(count):
            cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    raw = json.loads(write_manifest(tmp_path, folder, **sections).read_text())
    raw["output"] = {"dir": str(tmp_path / name), "samples_per_shard": 1}
    raw["executor"] = {"backend": "loky", "n_jobs": 2}
    manifest = tmp_path / f"{name}.yaml"
    manifest.write_text(json.dumps(raw))
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--no-progress"]
    # a session of its own: a Ctrl-C can go to its whole process group, as a terminal sends it
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    return manifest, command, process


def _workers_once_a_shard_is_done(process, out: Path):
    """The CLI's loky worker processes, once the first shard is written (so they are busy)."""
    import time

    import psutil

    deadline = time.monotonic() + 120
    while not list((out / "shards").glob("*_stats.json")) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert process.poll() is None, "the run finished before the test could interfere"
    children = psutil.Process(process.pid).children(recursive=True)
    workers = [c for c in children if "loky" in " ".join(c.cmdline()) and "resource_tracker" not in " ".join(c.cmdline())]
    assert workers, [c.cmdline() for c in children]
    return children, workers


def _reference(tmp_path: Path, manifest: Path) -> Path:
    """The same manifest run uninterrupted in this process (bytes do not depend on workers)."""
    reference = tmp_path / "reference"
    result = mfsgen("run", str(manifest), "--out", str(reference), "--n-jobs", "1", "--no-progress")
    assert result.exit_code == 0, result.output
    return reference


def test_sigkill_of_the_cli_leaves_no_worker_running(tmp_path):
    """#3: workers never outlive the CLI (they would write shards outside the output lock)."""
    import os
    import signal

    import psutil

    _, _, process = _parallel_run(tmp_path)
    children, _ = _workers_once_a_shard_is_done(process, tmp_path / "out")
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    _, alive = psutil.wait_procs(children, timeout=10)
    for child in alive:  # do not leak them into the rest of the suite
        child.kill()
    assert not alive, [c.cmdline() for c in alive]


def test_a_killed_worker_costs_only_a_retry_and_ctrl_c_stops_cleanly(tmp_path):
    """#4: with a worker killed mid-run the run finishes, every sample exactly once, identical to
    an uninterrupted run; Ctrl-C (to the group: the workers get it too) stops with one clean line,
    no worker left, and a rerun resumes."""
    import os
    import signal

    manifest, _, process = _parallel_run(tmp_path, "killed")
    _, workers = _workers_once_a_shard_is_done(process, tmp_path / "killed")
    os.kill(workers[0].pid, signal.SIGKILL)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 0, stderr
    assert "Traceback" not in stderr and "a worker process died" in stderr

    interrupted, _, process = _parallel_run(tmp_path, "interrupted")
    children, _ = _workers_once_a_shard_is_done(process, tmp_path / "interrupted")
    os.killpg(process.pid, signal.SIGINT)  # a terminal's Ctrl-C: the CLI and every worker get it
    _stopped_cleanly(process, children, 130, "mfsgen: error: interrupted", tmp_path / "interrupted")
    resumed = mfsgen("run", str(interrupted), "--n-jobs", "1", "--no-progress")
    assert resumed.exit_code == 0, resumed.output

    reference = _reference(tmp_path, manifest)
    for out in (tmp_path / "killed", tmp_path / "interrupted"):
        assert tars(out) == tars(reference)
        assert index_rows(out) == index_rows(reference)
        assert [r["index"] for r in index_rows(out)] == list(range(4))


def _stopped_cleanly(process, children, code: int, last_line: str, out: Path) -> None:
    """The CLI run ``process`` ended with exit ``code``, its last line starting ``last_line``, no
    traceback, and its worker processes ``children`` with it, leaving no temporary in ``out``."""
    import psutil

    _, stderr = process.communicate(timeout=60)
    assert process.returncode == code, stderr
    assert stderr.strip().splitlines()[-1].startswith(last_line), stderr
    assert "Traceback" not in stderr and "rerun the same command to resume" in stderr
    _, alive = psutil.wait_procs(children, timeout=10)
    for child in alive:
        child.kill()
    assert not alive
    assert not list((out / "shards").glob(".*.tmp-*"))  # the shards its workers were writing


def test_a_sigterm_stops_a_run_as_ctrl_c_does_with_exit_143(tmp_path):
    """A scheduler's preemption (SLURM, Kubernetes) sends SIGTERM to the run's process: it printed
    nothing and exited -15. It stops as a Ctrl-C stops it (its workers too), and a rerun resumes."""
    import os
    import signal

    manifest, _, process = _parallel_run(tmp_path, "terminated")
    children, _ = _workers_once_a_shard_is_done(process, tmp_path / "terminated")
    os.kill(process.pid, signal.SIGTERM)
    _stopped_cleanly(process, children, 143, "mfsgen: error: terminated (SIGTERM)", tmp_path / "terminated")
    assert mfsgen("run", str(manifest), "--n-jobs", "1", "--no-progress").exit_code == 0


def test_verify_checks_optional_members_of_a_real_run(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    manifest = write_manifest(tmp_path, folder, encode={"optional_members": ["occ.png", "disp_right.exr"]})
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    out = tmp_path / "out"
    result = mfsgen("verify", str(out), "--no-progress")
    assert result.exit_code == 0 and "2 samples, 14 members" in result.stdout, result.output
    row = index_rows(out)[1]
    _flip(out / row["tar"], row["occ_offset"] + row["occ_size"] // 2)
    result = mfsgen("verify", str(out), "--no-progress")
    assert result.exit_code == 1 and "corrupt_member: sample 000000001" in result.stdout and "occ.png" in result.stdout


def test_a_rerun_redoes_a_shard_whose_records_were_changed(tmp_path):
    """#23.2, #23.11: a shard parquet whose rows no longer match their digest (a `scale` flipped
    to a quarter) and a shard whose stats' count was edited are made again, not merged: the index
    and the printed counts are the clean run's, and verify passes."""
    import pyarrow as pa

    folder = tmp_path / "photos"
    folder.mkdir()
    for i in range(4):
        cv2.imwrite(str(folder / f"p{i}.jpg"), _photo(i))
    manifest = write_manifest(tmp_path, folder)
    out = tmp_path / "out"
    assert mfsgen("run", str(manifest), "--no-progress").exit_code == 0
    clean, clean_index = tars(out), (out / "index.parquet").read_bytes()
    parquet = out / "shards/000000.parquet"
    table = pq.read_table(parquet)
    rows = table.to_pylist()
    rows[1]["scale"] /= 4
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), parquet)  # the old digest goes along
    stats_path = out / "shards/000001_stats.json"
    stats_path.write_text(json.dumps(json.loads(stats_path.read_text()) | {"ok": 1, "failed": 1}))
    result = mfsgen("run", str(manifest), "--no-progress")
    assert result.exit_code == 0 and "(2 of 2 shards processed)" in result.stdout, result.output
    assert result.stdout.startswith("4 samples, 0 failed"), result.stdout
    assert tars(out) == clean and (out / "index.parquet").read_bytes() == clean_index
    assert mfsgen("verify", str(out), "--no-progress").exit_code == 0
