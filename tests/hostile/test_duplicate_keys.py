"""Two index rows of one sample key are refused by `mfsgen export` (red-team round three): an
edited index (its digest recomputed, as anyone can) whose second sample took the first one's key
exported "2 samples written" and left one, the second's files written over the first's."""

from __future__ import annotations

import pyarrow as pa
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.shards.index import read_table, write_table


def test_an_index_naming_one_key_twice_is_refused_before_dest_is_made(out, tmp_path):
    table = read_table(out / "index.parquet")
    keys = table.column("key").to_pylist()
    one_key = table.set_column(table.column_names.index("key"), "key", pa.array([keys[0]] * len(keys)))
    write_table(one_key, str(out / "index.parquet"))
    result = CliRunner().invoke(main, ["export", str(out), str(tmp_path / "dest"), "--format", "kitti", "--no-progress"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    assert f"2 rows of its index are sample {keys[0]}, whose files would overwrite each other" in result.stderr
    assert not (tmp_path / "dest").exists()
