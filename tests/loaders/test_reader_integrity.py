"""Reader integrity (issue 11, #9): verification by default, errors that say where, skipping."""

from __future__ import annotations

import pickle
import re

import pyarrow.parquet as pq
import pytest
import torch
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.augment import AugmentSettings
from mfsgen.loaders.reader import IndexChecksumError, MemberChecksumError, SampleReadError, open_dataset
from mfsgen.loaders.torch import MfsDataset, MfsIterableDataset
from mfsgen.shards.index import rows_to_table, write_table
from tests.helpers.shards import build_output


def _rewrite(path, offset: int, data: bytes) -> None:
    with open(path, "r+b") as handle:
        handle.seek(offset)
        handle.write(data)


def _digit_in_json(ds, i: int) -> tuple[int, bytes]:
    """Tar offset of a digit inside sample i's JSON member and a different digit: the JSON stays
    valid, the provenance changes (what most random bit flips in JSON members do)."""
    data = ds.read_members(i, ("json",))["json"]
    position = re.search(rb'"seed":(\d)', data).start(1)
    return int(ds.index["json_offset"][i].as_py()) + position, b"7" if data[position : position + 1] != b"7" else b"3"


def test_json_bit_flip_is_caught_by_default(tmp_path):
    built = build_output(tmp_path, n=2)
    ds = open_dataset(built.root)
    offset, digit = _digit_in_json(ds, 1)
    _rewrite(built.root / "shards/000000.tar", offset, digit)
    with pytest.raises(MemberChecksumError) as caught:
        open_dataset(built.root)[1]
    error = caught.value
    assert (error.key, error.field, error.offset) == ("000000001", "json", int(ds.index["json_offset"][1].as_py()))
    assert str(error.tar).endswith("shards/000000.tar")
    assert str(error).startswith("sample 000000001: member 000000001.json in ") and "at offset" in str(error)


def test_every_read_error_names_sample_member_tar_and_offset(tmp_path):
    built = build_output(tmp_path, n=4)
    ds = open_dataset(built.root, verify=False)
    tar = built.root / "shards/000000.tar"
    disp = int(ds.index["disp_offset"][1].as_py())
    _rewrite(tar, disp, b"\0" * 16)  # EXR magic gone: undecodable
    with pytest.raises(
        SampleReadError,
        match=rf"^sample 000000001: member 000000001\.disp\.exr in {re.escape(str(tar))} at offset {disp}: cannot be decoded",
    ):
        ds[1]
    with open(tar, "r+b") as handle:
        handle.truncate(int(ds.index["json_offset"][1].as_py()) + 3)
    with pytest.raises(SampleReadError, match=r"^sample 000000001: member 000000001\.json in .* at offset \d+: truncated"):
        ds.read(1, ("json",))
    (built.root / "shards/000001.tar").unlink()
    with pytest.raises(SampleReadError, match=r"^sample 000000002: tar .*000001\.tar: cannot be opened: No such file"):
        ds[2]


def test_a_read_error_pickles_with_where_it_happened() -> None:
    """Worker pools (loky, multiprocessing, Ray) send a worker's error back pickled."""
    error = pickle.loads(pickle.dumps(MemberChecksumError("000000001", "json", "shards/000000.tar", 512, "SHA-256 differs")))
    assert type(error) is MemberChecksumError
    where = ("000000001", "json", "shards/000000.tar", 512, "SHA-256 differs")
    assert (error.key, error.field, error.tar, error.offset, error.problem) == where
    assert str(error) == "sample 000000001: member 000000001.json in shards/000000.tar at offset 512: SHA-256 differs"


def test_unverified_json_must_belong_to_its_sample(tmp_path):
    built = build_output(tmp_path, n=2)
    tar = built.root / "shards/000000.tar"
    # a run's provenance names its key: point sample 1's json at a member claiming another key
    data = open_dataset(built.root).read_members(1, ("json",))["json"]
    forged = b'{"key":"000000000",' + data[1:]
    assert forged != data
    end = tar.stat().st_size
    with open(tar, "ab") as handle:
        handle.write(forged)
    index = pq.read_table(built.root / "index.parquet").to_pylist()
    index[1] |= {"json_offset": end, "json_size": len(forged)}
    write_table(rows_to_table(index), built.root / "index.parquet")
    with pytest.raises(SampleReadError, match=r"member 000000001\.json .*provenance of sample '000000000'"):
        open_dataset(built.root, verify=False)[1]


def test_iteration_can_skip_bad_samples_and_count_them(tmp_path):
    built = build_output(tmp_path, n=6)
    ds = open_dataset(built.root)
    offset = int(ds.index["left_offset"][3].as_py())
    _rewrite(built.root / "shards/000001.tar", offset + 50, b"\xff\xff")
    with pytest.raises(MemberChecksumError, match="000000003.left.png"):
        list(ds)
    skipping = open_dataset(built.root, on_error="skip")
    assert [s["key"] for s in skipping] == ["000000000", "000000001", "000000002", "000000004", "000000005"]
    assert skipping.skipped == 1
    with pytest.raises(ValueError, match="on_error must be one of"):
        open_dataset(built.root, on_error="ignore")


def test_samples_skipped_while_iterating_shards_count_in_the_dataset(tmp_path):
    """docs/loader.md: `iter_shards` iteration with on_error="skip" counts in `ds.skipped`, as
    `for sample in ds` does (each shard is a sub-dataset, which counts its own skips too)."""
    built = build_output(tmp_path, n=6)
    offset = int(open_dataset(built.root).index["left_offset"][3].as_py())
    _rewrite(built.root / "shards/000001.tar", offset + 50, b"\xff\xff")
    skipping = open_dataset(built.root, on_error="skip")
    shards = list(skipping.iter_shards())
    assert [s["key"] for shard in shards for s in shard] == ["000000000", "000000001", "000000002", "000000004", "000000005"]
    assert [shard.skipped for shard in shards] == [0, 1, 0] and skipping.skipped == 1


def test_preview_of_a_corrupt_member_is_a_clean_error(tmp_path):
    built = build_output(tmp_path / "out", 2)
    ds = open_dataset(built.root)
    for i in range(2):
        _rewrite(built.root / "shards/000000.tar", int(ds.index["mask_offset"][i].as_py()) + 40, b"\x00\x01\x02")
    result = CliRunner().invoke(main, ["preview", str(built.root), "-o", str(tmp_path / "p.png")])
    assert result.exit_code == 1
    assert result.stderr.startswith("mfsgen: error: sample 00000000") and "mask.png" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "p.png").exists()


def test_an_index_whose_rows_changed_after_writing_is_refused(tmp_path, caplog):
    """A row edited behind the digest (here a sample's seed and disp offset) would point the
    reader anywhere: verify=True refuses the index; an index with no digest (an older run's) is
    read with a warning."""
    built = build_output(tmp_path, n=2)
    path = built.root / "index.parquet"
    written = pq.read_table(path)
    rows = written.to_pylist()
    rows[1] |= {"seed": rows[1]["seed"] + 1, "disp_offset": rows[1]["disp_offset"] + 512}
    pq.write_table(rows_to_table(rows).replace_schema_metadata(written.schema.metadata), path)  # the old digest
    with pytest.raises(IndexChecksumError, match="changed after it was written"):
        open_dataset(built.root)
    assert len(open_dataset(built.root, verify=False)) == 2  # the caller's choice, as for members
    pq.write_table(rows_to_table(rows), path)  # no digest at all
    assert len(open_dataset(built.root)) == 2 and "records no digest" in caplog.text


def test_iterable_online_items_after_a_skipped_sample_use_their_own_depth(tmp_path):
    built = build_output(tmp_path, n=6)
    offset = int(open_dataset(built.root).index["json_offset"][3].as_py())
    _rewrite(built.root / "shards/000001.tar", offset + 5, b"\xff\xff")
    plain = AugmentSettings(crop=None, normalise=False)
    items = list(MfsIterableDataset(built.root, online=True, augment=plain, shuffle=False, on_error="skip"))
    assert [item["index"] for item in items] == [0, 1, 2, 4, 5]
    mapped = MfsDataset(built.root, online=True, augment=plain)
    for item in items:
        assert torch.equal(item["disparity"], mapped[item["index"]]["disparity"])
