"""`mfsgen verify` (issue 11): finds every kind of damage, passes a clean output."""

from __future__ import annotations

import io
import json
import re
import shutil
import tarfile

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from mfsgen.shards import verify as verify_module
from mfsgen.shards.index import ROWS_DIGEST_KEY, digest_problem, read_table, rows_digest, write_table
from mfsgen.shards.members import FIELDS, field_column
from mfsgen.shards.verify import VerifyError, verify_output
from tests.helpers.photos import write_photos


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A real run's folder: 5 inputs, the last one broken (shard 2 holds only its failure row)."""
    root = tmp_path_factory.mktemp("verify")
    write_photos(root / "photos", 4)
    (root / "photos" / "zz_broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a JPEG")
    raw = {
        "name": "verify",
        "seed": 3,
        "inputs": [{"path": str(root / "photos")}],
        "output": {"dir": str(root / "out"), "samples_per_shard": 2},
        "executor": {"backend": "sequential", "n_jobs": 1},
        "images": {"min_size": [128, 80], "max_long_side": 160},
        "depth": {"model": "builtin"},
    }
    run(manifest_module.validate(raw), progress=False)
    return root / "out"


@pytest.fixture
def out(finished, tmp_path):
    shutil.copytree(finished, tmp_path / "out")
    return tmp_path / "out"


def _kinds(report):
    return {(p.kind, p.key) for p in report.problems}


def test_a_clean_output_passes(out):
    report = verify_output(out, jobs=2)
    assert report.ok, [str(p) for p in report.problems]
    assert (report.samples, report.members, report.tars) == (4, 4 * len(FIELDS), 3)
    result = CliRunner().invoke(main, ["verify", str(out), "--no-progress"])
    assert result.exit_code == 0 and result.stdout.startswith("verified 4 samples, 20 members"), result.output


@pytest.mark.parametrize("field", FIELDS)
def test_a_flipped_byte_in_each_member_kind(out, field):
    ds = open_dataset(out)
    offset = int(ds.index[f"{field_column(field)}_offset"][1].as_py())
    size = int(ds.index[f"{field_column(field)}_size"][1].as_py())
    with open(out / "shards/000000.tar", "r+b") as handle:
        handle.seek(offset + size // 2)
        byte = handle.read(1)[0]
        handle.seek(offset + size // 2)
        handle.write(bytes([byte ^ 0x01]))
    [problem] = verify_output(out).problems
    assert (problem.kind, problem.key, problem.tar, problem.offset) == (
        "corrupt_member",
        "000000001",
        "shards/000000.tar",
        offset,
    )
    assert f"000000001.{field}: SHA-256" in problem.detail
    result = CliRunner().invoke(main, ["verify", str(out), "--no-progress"])
    assert result.exit_code == 1
    assert f"corrupt_member: sample 000000001 in shards/000000.tar at offset {offset}" in result.stdout
    assert "mfsgen: error:" in result.stderr and "1 problems (1 corrupt_member)" in result.stderr
    # a rerun skips a shard its marker says is done, damaged or not: the message says what makes it again
    assert "delete their markers (shards/000000_stats.json) and run the run's manifest again" in result.stderr


def _rewrite_tar(path, keep):
    members = []
    with tarfile.open(path) as tar:
        for info in tar.getmembers():
            if keep(info.name):
                members.append((info, tar.extractfile(info).read()))
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data))
    path.write_bytes(buffer.getvalue())


def test_a_deleted_member(out):
    _rewrite_tar(out / "shards/000000.tar", lambda name: name != "000000001.mask.png")
    problems = verify_output(out).problems
    missing = [p for p in problems if p.kind == "missing_member"]
    assert missing and missing[0].key == "000000001" and "000000001.mask.png" in missing[0].detail
    assert all(p.key == "000000001" for p in missing)  # only what follows the gap moved
    assert any(p.kind == "orphan_member" for p in problems)  # the shifted members are unclaimed


def test_a_truncated_tar(out):
    tar = out / "shards/000001.tar"
    data = tar.read_bytes()
    tar.write_bytes(data[: len(data) // 2])
    kinds = {p.kind for p in verify_output(out).problems}
    assert {"bad_tar", "missing_member", "bad_shard_record"} <= kinds
    [bad] = [p for p in verify_output(out).problems if p.kind == "bad_tar"]
    assert bad.tar == "shards/000001.tar" and "truncated" in bad.detail


def test_an_emptied_tar_and_a_deleted_tar(out):
    (out / "shards/000000.tar").write_bytes(b"")
    (out / "shards/000001.tar").unlink()
    problems = verify_output(out).problems
    assert ("missing_sample", "000000002") in _kinds(verify_output(out))
    assert any(p.kind == "bad_tar" and p.tar == "shards/000000.tar" for p in problems)


def test_extra_files_orphans_and_missing_rows(out):
    (out / "shards/notes.txt").write_text("x")
    (out / "shards/.000001.tar.tmp-123").write_bytes(b"partial")
    (out / "shards/000009.tar").write_bytes(b"")
    with open(out / "shards/000002.tar", "r+b") as handle:  # the all-failed shard gets a sample
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w", format=tarfile.USTAR_FORMAT) as tar:
            info = tarfile.TarInfo("000000077.json")
            info.size = 2
            tar.addfile(info, io.BytesIO(b"{}"))
        handle.write(buffer.getvalue())
    report = verify_output(out)
    extra = sorted(p.detail.split()[0] for p in report.problems if p.kind == "extra_file")
    assert extra == ["shards/.000001.tar.tmp-123", "shards/000009.tar", "shards/notes.txt"]
    assert ("orphan_sample", "000000077") in _kinds(report)


def test_not_an_output_folder(tmp_path):
    with pytest.raises(VerifyError, match="index.parquet does not exist"):
        verify_output(tmp_path)
    result = CliRunner().invoke(main, ["verify", str(tmp_path), "--no-progress"])
    assert result.exit_code == 1 and result.stderr.startswith("mfsgen: error:")


def test_the_wids_shard_index_is_checked(out):
    path = out / "shards/wids.json"
    assert verify_output(out).ok
    index = json.loads(path.read_text())
    index["shardlist"][0]["nsamples"] += 1
    path.write_text(json.dumps(index))
    [problem] = verify_output(out).problems
    assert problem.kind == "bad_shard_record" and "shards/wids.json says shards/000000.tar has 3 samples" in problem.detail


def _rewrite(path, change, keep_digest=True):
    """Rewrite a parquet file with `change(rows)` applied: keeping its recorded digest (what a
    flipped bit that still decodes does), or with a fresh one (a deliberate edit)."""
    table = pq.read_table(path)
    rows = table.to_pylist()
    change(rows)
    edited = pa.Table.from_pylist(rows, schema=table.schema)
    if keep_digest:
        pq.write_table(edited, path)  # table.schema carries the old digest along
    else:
        write_table(edited.replace_schema_metadata(None), str(path))


def _problems(out):
    return [(p.kind, p.detail) for p in verify_output(out).problems]


def test_a_value_changed_behind_the_digest_of_a_shard_or_the_index(out):
    """#23.2: a shard's `scale` or the index's `seed` changed (a bit flip that decodes) is found."""
    _rewrite(out / "shards/000000.parquet", lambda rows: rows[1].update(scale=rows[1]["scale"] / 4))
    problems = _problems(out)
    assert ("bad_digest", "shards/000000.parquet: ") in [(k, d[:23]) for k, d in problems], problems
    assert ("bad_shard_record", "shards/000000.parquet does not hold the index's rows of shard 0") in problems
    _rewrite(out / "index.parquet", lambda rows: rows[3].update(seed=rows[3]["seed"] ^ 1))
    kinds = {kind for kind, detail in _problems(out) if "index.parquet" in detail or "seed" in detail}
    assert {"bad_digest", "bad_row"} <= kinds


def test_rewritten_values_disagree_with_the_provenance(out):
    """#23.2: `disp_max` and `source` rewritten with a fresh digest still disagree with the JSON."""

    def edit(rows):
        row = next(row for row in rows if row["index"] == 2)
        row.update(disp_max=row["disp_max"] + 1, source="elsewhere.jpg")

    for path in (out / "index.parquet", out / "shards/000001.parquet"):
        _rewrite(path, edit, keep_digest=False)
    report = verify_output(out)
    [row] = [p for p in report.problems if p.kind == "bad_row" and p.tar is not None]
    assert row.key == "000000002" and "disp_max is" in row.detail and "source is 'elsewhere.jpg'" in row.detail
    assert any(
        p.kind == "bad_row" and "source is 'elsewhere.jpg', inputs.parquet's 'photo_02.jpg'" in p.detail for p in report.problems
    )
    assert {p.kind for p in report.problems} == {"bad_row"}


def test_single_bit_flips_of_a_shard_index_never_change_it_silently(finished):
    """#23.2: every readable flip of a shard parquet either fails its digest or changes no row."""
    data = (finished / "shards/000000.parquet").read_bytes()
    original = read_table(str(finished / "shards/000000.parquet"))
    digest = rows_digest(original)
    silent, caught, step = [], [], 37  # one bit in every 37th byte: every part of the file, in a few seconds
    for position in range(0, len(data), step):
        flipped = bytearray(data)
        flipped[position] ^= 1 << (position % 8)
        try:
            table = pq.read_table(pa.BufferReader(bytes(flipped)), schema=original.schema)
            recorded = pq.read_metadata(pa.BufferReader(bytes(flipped))).metadata or {}
        except (OSError, ValueError, pa.ArrowException):
            continue  # refused: the file does not read
        table = table.replace_schema_metadata({k: v for k, v in recorded.items() if k == ROWS_DIGEST_KEY})
        if rows_digest(table) != digest:
            (caught if digest_problem(table) is not None else silent).append(position)
    assert caught and not silent  # some flips do change rows while the file still reads


def test_a_shard_stats_count_that_disagrees_with_its_parquet(out):
    """#23.11: an edited count in a shard's stats is reported."""
    path = out / "shards/000001_stats.json"
    stats = json.loads(path.read_text())
    path.write_text(json.dumps(stats | {"ok": 1, "failed": 1}))
    [problem] = verify_output(out).problems
    assert (
        problem.kind == "bad_shard_record" and "its stats record failed 1, ok 1; its parquet has failed 0, ok 2" in problem.detail
    )


def _set_byte(path, offset, value=0x20):
    with open(path, "r+b") as handle:
        handle.seek(offset)
        handle.write(bytes([value]))


@pytest.mark.parametrize("where", ["padding", "first end block", "second end block", "record padding", "appended"])
def test_tar_padding_and_end_of_archive_damage(out, where):
    """#23.11: bytes outside every member's data (padding, end-of-archive blocks) are checked."""
    tar = out / "shards/000000.tar"
    with tarfile.open(tar) as archive:
        members = archive.getmembers()
    last = members[-1]
    padded = next(m for m in members if m.size % 512)
    end = last.offset_data + -(-last.size // 512) * 512
    offsets = {
        "padding": padded.offset_data + padded.size,
        "first end block": end + 100,
        "second end block": end + 512 + 3,
        "record padding": tar.stat().st_size - 1,
    }
    if where == "appended":
        with open(tar, "ab") as handle:
            handle.write(b"x")
    else:
        _set_byte(tar, offsets[where])
    problems = [p for p in verify_output(out).problems if p.kind == "bad_tar"]
    assert problems and problems[0].tar == "shards/000000.tar", verify_output(out).problems


def test_missing_inputs_summary_and_run_marker_are_reported(out):
    """#23.11: without inputs.parquet the every-input check cannot run: that is a problem, not a pass."""
    (out / "inputs.parquet").unlink()
    (out / "summary.json").unlink()
    (out / "run.json").unlink()
    found = {(p.kind, p.detail.split()[0]) for p in verify_output(out).problems}
    assert found == {("missing_file", "inputs.parquet"), ("missing_file", "summary.json"), ("missing_file", "run.json")}


@pytest.mark.parametrize(
    ("key", "value"),
    [("ok", 5), ("failed", 0), ("images", 6), ("shards", 2), ("failures_by_code", {}), ("datasets", {"photos": {"images": 4}})],
)
def test_an_edited_summary_is_reported(out, key, value):
    """#23.11: summary.json must record the index's counts."""
    path = out / "summary.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {key: value}))
    [problem] = verify_output(out).problems
    assert problem.kind == "bad_summary" and problem.detail.startswith(f"summary.json records {key}"), problem


def test_stray_files_in_the_output_folder(out):
    """#23.11: anything at the top of OUT that mfsgen does not write there is reported."""
    (out / "notes.txt").write_text("mine")
    (out / "more").mkdir()
    (out / ".index.parquet.tmp-123").write_bytes(b"PAR1")
    extra = sorted(p.detail.split()[0] for p in verify_output(out).problems if p.kind == "extra_file")
    assert extra == [".index.parquet.tmp-123", "more", "notes.txt"]


@pytest.mark.parametrize("edit", [{"range": "0-2"}, {"range": [0]}, {"ok": "two"}, {"shard": 5}, {"tar_bytes": None}])
def test_stats_edited_into_nonsense_are_reported_not_a_crash(out, edit):
    path = out / "shards/000000_stats.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | edit))
    kinds = {p.kind for p in verify_output(out).problems}
    assert kinds == {"bad_shard_record"}


@pytest.mark.parametrize(
    ("planted", "problem"),
    [
        (np.nan, "1 values that are not finite"),
        (np.inf, "1 values that are not finite"),
        (-5.0, r"\[-5, 9\]"),
        (1e6, r"\[1, 1e\+06\]"),
    ],
)
def test_a_target_outside_its_row_s_range_disagrees_with_it(planted, problem):
    """A disp.exr edited to NaN, inf, negative or huge values passed verify, and exports took them as targets."""
    row = {"disp_min": 1.0, "disp_max": 9.0}
    disparity = np.linspace(1.0, 9.0, 12, dtype=np.float32).reshape(3, 4)
    assert verify_module._range_mismatch(row, disparity) == []
    assert verify_module._range_mismatch(row, disparity + 0.5) == []  # '1/1' precision rounds by half a pixel
    disparity[1, 1] = planted
    [mismatch] = verify_module._range_mismatch(row, disparity)
    assert re.search(problem, mismatch), mismatch
    assert (
        verify_module._range_mismatch({"disp_min": float("nan"), "disp_max": float("nan")}, disparity) == []
    )  # a map with holes


def test_a_tar_with_a_long_tail_of_zeros_is_refused_unread(out):
    """A shard made a sparse file of gigabytes of zeros (no disk) was read whole by verify."""
    tar = out / "shards" / "000000.tar"
    with open(tar, "r+b") as handle:
        handle.truncate(tar.stat().st_size + 64 * 2**20)
    problems = [p.detail for p in verify_output(out).problems if p.kind == "bad_tar"]
    assert any("bytes after its last member, more than a tar's end" in detail for detail in problems), problems


def test_a_record_of_gigabytes_is_refused_unread(out):
    """run.json made a sparse file of gigabytes (no disk) was read whole: 8.6 GB for 4 GiB."""
    with open(out / "run.json", "r+b") as handle:
        handle.truncate(300 * 2**20)
    problems = [p.detail for p in verify_output(out).problems]
    assert any("holds more than 268435456 bytes" in detail for detail in problems), problems
