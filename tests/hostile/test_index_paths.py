"""Index rows never decide where mfsgen reads (issue 31, items 2 and 5, round two): a
``depth_cache`` entry that lies through a symbolic link in the output folder, and a ``tar`` whose
``shards/`` folder or file is a link, are refused by name instead of read, by the reader and by
`mfsgen merge` (the entries' names themselves are checked by
`mfsgen.shards.layout.check_depth_cache_entry` and `check_tar_name`)."""

from __future__ import annotations

import hashlib
import re
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.merge import MergeError, merge
from mfsgen.runner.run import run
from mfsgen.shards.index import write_table
from mfsgen.shards.layout import UnsafePathError
from mfsgen.shards.read import SampleReadError
from tests.hostile.test_links import _raw


def test_a_depth_cache_entry_through_a_linked_folder_is_refused(out, tmp_path):
    cache = out / "depth_cache"
    shutil.move(cache, tmp_path / "elsewhere")
    cache.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(UnsafePathError, match=f"lies through the symbolic link {cache}"):
        open_dataset(out).depth(0)


@pytest.mark.parametrize("linked", ["shards", "shards/000000.tar"])
def test_a_tar_read_through_a_link_is_refused(out, tmp_path, linked):
    shutil.move(out / linked, tmp_path / "moved")
    (out / linked).symlink_to(tmp_path / "moved")
    with pytest.raises(SampleReadError, match=f"is read through the symbolic link {out / linked}"):
        open_dataset(out)[0]


def test_merge_never_copies_a_depth_cache_entry_through_a_link(tmp_path):
    parts = _cached_parts(tmp_path)
    cache = parts[0] / "depth_cache"
    shutil.move(cache, tmp_path / "elsewhere")
    cache.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(MergeError, match=f"lies through the symbolic link {cache}"):
        merge(parts, tmp_path / "merged")
    assert not list((tmp_path / "merged").rglob("*.exr"))


def _edit_row(out: Path, column: str, value: int) -> None:
    """Set ``column`` of the index's first row to ``value``, with a fresh digest of the rows (as
    anyone can write one)."""
    index = out / "index.parquet"
    table = pq.read_table(index)
    values = table.column(column).to_pylist()
    values[0] = value
    write_table(table.set_column(table.column_names.index(column), column, pa.array(values, pa.int64())), str(index))


@pytest.mark.parametrize(
    ("column", "value", "problem"),
    [
        ("left_size", 10**15, "1000000000000000 bytes in its index row, more than a "),
        ("json_size", 2**62, f"{2**62} bytes in its index row, more than a "),
        ("left_size", -1, "offset 512 and size -1 in its index row are no location"),
        ("left_offset", 10**18, "cannot be read"),
    ],
)
def test_a_member_location_outside_its_tar_is_refused_without_reserving_its_size(out, column, value, problem):
    _edit_row(out, column, value)  # read(size) would reserve size bytes first: a MemoryError
    with pytest.raises(SampleReadError, match=re.escape(problem)):
        open_dataset(out)[0]


def test_a_member_size_a_sparse_tar_holds_is_refused_by_the_rows_grid_before_the_read(out):
    """A tar grown sparse (no disk) to 3 GB holds any size a row states: the row's grid bounds a
    member (`member_bound`), so nothing reads, or reserves, 3 GB (it was a MemoryError)."""
    with (out / "shards" / "000000.tar").open("r+b") as handle:
        handle.truncate(3 * 10**9)
    _edit_row(out, "left_size", 3 * 10**9 - 1024)
    with pytest.raises(SampleReadError, match=r"2999998976 bytes in its index row, more than a \d+x\d+ sample's member can be"):
        open_dataset(out)[0]


@pytest.mark.parametrize(
    ("forged", "problem"), [(b"[" * 200_000 + b"]" * 200_000, "JSON nested too deeply"), (b"[1]", "a JSON list, not an object")]
)
def test_a_provenance_that_is_no_json_object_is_a_read_error(out, tmp_path, forged, problem):
    tar = out / "shards" / "000000.tar"
    end = tar.stat().st_size
    with open(tar, "ab") as handle:
        handle.write(forged)
    for column, value in (("json_offset", end), ("json_size", len(forged))):
        _edit_row(out, column, value)
    index = out / "index.parquet"  # the SHA-256 as well, as anyone can compute it
    table = pq.read_table(index)
    digests = [hashlib.sha256(forged).hexdigest(), *table.column("json_sha256").to_pylist()[1:]]
    write_table(table.set_column(table.column_names.index("json_sha256"), "json_sha256", pa.array(digests)), str(index))
    with pytest.raises(SampleReadError, match=f"member 000000000.json .*cannot be decoded: {problem}"):
        open_dataset(out)[0]
    result = CliRunner().invoke(main, ["export", str(out), "--format", "kitti", str(tmp_path / "kitti"), "--no-progress"])
    assert result.exit_code == 1 and problem in result.stderr, result.output[-300:]


def test_a_depth_cache_entry_named_by_a_chained_url_is_refused_before_anything_is_fetched(out, tmp_path, monkeypatch):
    """``simplecache::URL`` made the reader download the map into the system's temporary folder:
    a write outside the output folder that an index row asked for."""
    import tempfile

    import fsspec

    index = out / "index.parquet"
    table = pq.read_table(index)
    entry = table["depth_cache"][0].as_py()
    name = "/".join(entry.split("/")[-2:])
    with fsspec.open(f"memory://elsewhere/{name}", "wb") as handle:
        handle.write((out / entry).read_bytes())
    chained = f"simplecache::memory://elsewhere/{name}"
    position = table.column_names.index("depth_cache")
    write_table(table.set_column(position, "depth_cache", pa.array([chained, *table["depth_cache"].to_pylist()[1:]])), str(index))
    (tmp_path / "system_tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "system_tmp"))
    with pytest.raises(UnsafePathError, match=re.escape(f"depth_cache {chained!r} is a chained fsspec URL")):
        open_dataset(out).depth(0)
    assert not list((tmp_path / "system_tmp").iterdir())


def _cached_parts(tmp_path: Path) -> list[Path]:
    """Two finished outputs with depth.cache, to merge."""
    parts = []
    for name in ("a", "b"):
        raw = _raw(tmp_path / name, tmp_path / name / "out")
        raw["depth"] |= {"cache": True}
        run(manifest_module.validate(raw), progress=False)
        parts.append(tmp_path / name / "out")
    return parts


def _set_depth_cache(out: Path, entry: str, records: tuple[str, ...] = ("index.parquet", "shards/000000.parquet")) -> None:
    """Set the first row's depth_cache to ``entry`` in each of ``records`` (the index, its first
    shard's parquet), each with a fresh digest of its rows (as anyone can write one)."""
    for name in records:
        table = pq.read_table(out / name)
        position = table.column_names.index("depth_cache")
        column = pa.array([entry, *table["depth_cache"].to_pylist()[1:]])
        write_table(table.set_column(position, "depth_cache", column), str(out / name))


def test_merge_refuses_a_part_whose_row_names_a_depth_cache_outside_it(tmp_path):
    """verify of the part says bad_row; a merge carried the entry, and the merged folder (whose
    manifest-less cache check accepts any outside entry) passed verify and opened it."""
    parts = _cached_parts(tmp_path)
    name = "/".join(pq.read_table(parts[0] / "index.parquet")["depth_cache"][0].as_py().split("/")[-2:])
    outside = tmp_path / "victim" / name
    outside.parent.mkdir(parents=True)
    outside.write_bytes(b"x")
    for entry in (str(outside), f"file://{outside}"):
        _set_depth_cache(parts[0], entry)
        with pytest.raises(MergeError, match=re.escape(f"row 000000000: depth_cache {entry!r} is not an entry of the output's")):
            merge(parts, tmp_path / "merged")
        assert not (tmp_path / "merged" / "index.parquet").exists()


def test_merge_copies_no_depth_cache_entry_larger_than_its_rows_map(tmp_path):
    """A sparse file of 600 MiB under a cache entry's name was read whole and written dense."""
    parts = _cached_parts(tmp_path)
    entry = pq.read_table(parts[0] / "index.parquet")["depth_cache"][0].as_py()
    with open(parts[0] / entry, "r+b") as handle:
        handle.truncate(600 * 2**20)
    with pytest.raises(MergeError, match=re.escape(f"{entry} of {parts[0]} holds more than ")):
        merge(parts, tmp_path / "merged")
    assert not (tmp_path / "merged" / entry).exists()


def test_the_reader_reads_no_more_of_a_depth_cache_entry_than_a_map_of_its_rows_size(tmp_path):
    """The online loader's depth(i) read a sparse file of 600 MiB under an entry's name whole (a
    MemoryError for one larger than the machine's memory)."""
    out = _cached_parts(tmp_path)[0]
    entry = pq.read_table(out / "index.parquet")["depth_cache"][0].as_py()
    with open(out / entry, "r+b") as handle:
        handle.truncate(600 * 2**20)
    with pytest.raises(ValueError, match=re.escape(f"depth cache {out / entry} of sample 000000000: ") + ".* holds more than "):
        open_dataset(out).depth(0)


def test_merge_refuses_a_part_whose_index_holds_other_rows_than_its_shards(tmp_path):
    """verify of the part says bad_shard_record; a merge wrote the edited rows into the merged
    shards' parquets, whose verify then passed."""
    parts = _cached_parts(tmp_path)
    _set_depth_cache(parts[0], pq.read_table(parts[0] / "index.parquet")["depth_cache"][1].as_py(), ("index.parquet",))
    with pytest.raises(MergeError, match=re.escape("shard 0: its parquet does not hold the index's rows of shard 0")):
        merge(parts, tmp_path / "merged")
