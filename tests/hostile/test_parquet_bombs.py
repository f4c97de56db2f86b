"""A parquet file that decodes to far more than its size is refused before it is read (red-team
round three): a 10 KB index.parquet repeating one 50 KB text 6,000 times decoded to 300 MB in
`open_dataset`, `mfsgen verify`, `mfsgen stats` and `mfsgen merge` (a 34 KB one made verify peak at
3.3 GB); an 18 KB one of 5,000,000 rows of one column took 4.7 GB, its other columns read as nulls;
a parquet input list the same way in `mfsgen validate` and `mfsgen run`."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.parquet_size import MIN_ALLOWED_BYTES
from mfsgen.loaders.reader import open_dataset
from mfsgen.shards.index import read_parquet, read_table
from mfsgen.sources.listing import IngestError, list_inputs
from tests.helpers.shards import build_output
from tests.hostile.test_links import finished  # noqa: F401  (a fixture)

REFUSED = "a parquet bomb repeats them): refused"


def _bomb(path: Path, table: pa.Table) -> Path:
    """``table`` with a text column ``error`` repeating one 50 KB value, past MIN_ALLOWED_BYTES."""
    rows = MIN_ALLOWED_BYTES // 50_000 + 1000
    text = pa.DictionaryArray.from_arrays(pa.array([0] * rows, pa.int32()), pa.array(["x" * 50_000]))
    columns = {name: pa.nulls(rows, table.schema.field(name).type) for name in table.column_names if name != "error"}
    pq.write_table(pa.table({**columns, "error": text}), path, compression="zstd")
    assert path.stat().st_size < 100_000
    return path


def test_an_index_of_repeated_values_is_refused_by_the_reader_and_the_commands(finished, tmp_path):  # noqa: F811
    parts = [Path(shutil.copytree(finished, tmp_path / name)) for name in ("a", "b")]
    _bomb(parts[1] / "index.parquet", read_parquet(parts[1] / "index.parquet"))
    for read in (open_dataset, lambda folder: read_table(folder / "index.parquet")):
        with pytest.raises(ValueError, match=re.escape(REFUSED)):
            read(parts[1])
    for args in (["verify", str(parts[1])], ["stats", str(parts[1])], ["merge", *map(str, parts), "--out", str(tmp_path / "m")]):
        result = CliRunner().invoke(main, [*args, "--no-progress"])
        assert result.exit_code == 1 and isinstance(result.exception, SystemExit), (args, result.output)
        assert REFUSED in result.stderr, result.stderr


def test_refusing_it_allocates_a_fraction_of_what_it_decodes_to(out):
    _bomb(out / "index.parquet", read_parquet(out / "index.parquet"))
    code = (
        "import sys, pyarrow as pa\nfrom mfsgen.loaders.reader import open_dataset\n"
        "try:\n    open_dataset(sys.argv[1])\nexcept ValueError:\n    pass\nprint(pa.default_memory_pool().max_memory())"
    )
    root = str(Path(__file__).resolve().parents[2])
    peak = subprocess.run(
        [sys.executable, "-c", code, str(out)], capture_output=True, text=True, check=True, timeout=120, env={"PYTHONPATH": root}
    )
    assert int(peak.stdout) < MIN_ALLOWED_BYTES // 4, peak.stdout


def test_an_index_of_few_columns_and_many_rows_is_refused_before_its_nulls_are_made(out):
    # read with the index schema, the ~140 columns the file lacks become nulls: 18 KB took 4.7 GB for 5,000,000 rows
    with pq.ParquetWriter(out / "index.parquet", pa.schema([("shard", pa.int32())]), compression="zstd") as writer:
        writer.write_table(pa.table({"shard": pa.array([0] * 500_000, pa.int32())}))
    with pytest.raises(ValueError, match=re.escape(REFUSED)):
        read_table(out / "index.parquet")


def test_a_parquet_input_list_of_repeated_values_is_refused(tmp_path):
    _bomb(tmp_path / "list.parquet", pa.table({"path": pa.array(["a.jpg"])}))
    (tmp_path / "m.yaml").write_text(f"name: t\ninputs:\n  - path: {tmp_path / 'list.parquet'}\n    column: error\n")
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert f"input {tmp_path / 'list.parquet'}: its " in result.stderr and REFUSED in result.stderr, result.stderr


def test_a_real_index_is_read_as_before(out):
    table = read_table(out / "index.parquet")
    assert table.num_rows == 2 and table.column("status").to_pylist() == ["ok", "ok"]


_TEXT = pa.DictionaryArray.from_arrays(pa.array([0] * 600, pa.int32()), pa.array(["x" * 50_000]))


@pytest.mark.parametrize(
    "values",  # each about 30 MB once read, written ten times
    [
        pa.ListArray.from_arrays(pa.array(range(0, 610, 10), pa.int32()), _TEXT),  # 60 rows of 10 texts
        pa.StructArray.from_arrays([_TEXT], names=["text"]),
        pa.MapArray.from_arrays(pa.array(range(0, 610, 10), pa.int32()), _TEXT, _TEXT),  # keys and values
        pa.DictionaryArray.from_arrays(pa.array([0] * 600, pa.int32()), pa.array([b"x" * 50_000], pa.binary(50_000))),
        pa.ListArray.from_arrays(pa.array([0, 4_000_000], pa.int32()), pa.nulls(4_000_000, pa.int64())),  # nulls in a list
    ],
    ids=["texts-in-lists", "texts-in-structs", "texts-in-maps", "fixed-size-binary", "nulls-in-lists"],
)
def test_a_parquet_input_list_whose_other_column_nests_or_fixes_its_repeated_values_is_refused(tmp_path, values):
    # every column of a list is read: a few KB of lists, structs, maps or fixed-size values decoded to 300 MB
    table = pa.table({"path": pa.array(["a.jpg"] * len(values)), "other": values})
    with pq.ParquetWriter(tmp_path / "list.parquet", table.schema, compression="zstd") as writer:
        for _ in range(10):
            writer.write_table(table)
    assert (tmp_path / "list.parquet").stat().st_size < 100_000
    with pytest.raises(IngestError, match=re.escape(REFUSED)):
        list_inputs([{"path": str(tmp_path / "list.parquet")}])


def test_a_parquet_input_list_with_lists_of_texts_is_read(tmp_path):
    # its footer bounds the tags at 1 GB (their pages once a value): counted, they take a few hundred KB
    rows = 20_000
    tags = pa.array([[f"tag{i % 7}", f"tag{i % 5}", f"tag{i % 3}"] for i in range(rows)], pa.list_(pa.string()))
    pq.write_table(pa.table({"path": [f"{i}.jpg" for i in range(rows)], "tags": tags}), tmp_path / "list.parquet")
    images = list_inputs([{"path": str(tmp_path / "list.parquet")}])
    assert len(images) == rows and images[0].error_code == "list.missing"


def test_an_index_that_is_no_parquet_file_is_named(tmp_path):
    """A sparse index.parquet of zeros ended open_dataset in pyarrow's words alone, naming no file."""
    built = build_output(tmp_path / "out", n=1)
    with open(built.root / "index.parquet", "r+b") as handle:
        handle.truncate(2**20)
    with pytest.raises(pa.ArrowInvalid, match=f"{built.root / 'index.parquet'} is no parquet file: "):
        open_dataset(built.root)


def _grown_sparse(path: Path, hole: int) -> None:
    """``path``, a parquet file, with a hole of ``hole`` bytes before its footer: still a parquet
    file every reader opens (its footer locates each column chunk), gigabytes with no disk."""
    data = path.read_bytes()
    footer = int.from_bytes(data[-8:-4], "little") + 8
    with path.open("wb") as handle:
        handle.write(data[:-footer])
        handle.seek(hole, 1)
        handle.write(data[-footer:])


def test_an_index_grown_sparse_is_refused_before_it_is_read(out, monkeypatch):
    """A parquet file with a hole of 3 GB before its footer was read whole by every reader."""
    index = out / "index.parquet"
    table = read_parquet(index)
    _grown_sparse(index, 3 * 10**9)
    assert pq.read_table(index).num_rows == table.num_rows  # a parquet file pyarrow reads
    refused = f"{index}: its footer accounts for "
    for read in (open_dataset, lambda folder: read_table(folder / "index.parquet")):
        with pytest.raises(ValueError, match=re.escape(refused)):
            read(out)
    result = CliRunner().invoke(main, ["verify", str(out), "--no-progress"])
    assert result.exit_code == 1 and "the rest holes (a file grown sparse): refused before it is read" in result.stderr
    zeros = out.parent / "zeros.parquet"
    with zeros.open("wb") as handle:
        handle.truncate(3 * 10**9)
    with pytest.raises(pa.ArrowInvalid, match=re.escape(f"{zeros} is no parquet file: no footer at its end")):
        read_parquet(zeros)


def test_a_parquet_file_with_a_hole_its_footer_accounts_for_is_read(out):
    # a hole of less than UNACCOUNTED_BYTES (a writer's padding, made sparse by a copy) is read
    index = out / "index.parquet"
    table = read_parquet(index)
    _grown_sparse(index, 64 << 10)
    assert read_parquet(index).equals(table)
