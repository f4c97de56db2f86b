"""A parquet file of an output folder never makes mfsgen build Python objects the file asks for: a
column of an Arrow extension type that this process registered (Ray Data registers one whose
values are pickles) is refused by name, before any of its values is read."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mfsgen.loaders.reader import open_dataset
from mfsgen.loaders.stats import stats_lines
from mfsgen.shards.index import ok_count, read_parquet

EXTENSION = "mfsgen_tests.builds_objects"
BUILT: list[bytes] = []  # the values the extension type turned into objects


class _ObjectScalar(pa.ExtensionScalar):
    def as_py(self, **kwargs):
        BUILT.append(self.value.as_py())  # where Ray Data's type calls pickle.load
        return "ok"


class _ObjectType(pa.ExtensionType):
    def __init__(self) -> None:
        super().__init__(pa.large_binary(), EXTENSION)

    def __arrow_ext_serialize__(self) -> bytes:
        return b""

    @classmethod
    def __arrow_ext_deserialize__(cls, storage_type, serialized):
        return cls()

    def __arrow_ext_scalar_class__(self):
        return _ObjectScalar


@pytest.fixture
def out(built, tmp_path) -> Path:
    """A copy of the output whose index holds ``status`` as the extension type, while that type
    is registered (the rows digest is left stale: the progress total and stats never check it)."""
    out = Path(shutil.copytree(built.root, tmp_path / "out"))
    index = out / "index.parquet"
    table = pq.read_table(index)
    values = pa.array([b"payload"] * table.num_rows, pa.large_binary())
    column = pa.ExtensionArray.from_storage(_ObjectType(), values)
    pq.write_table(table.set_column(table.column_names.index("status"), "status", column), index)
    pa.register_extension_type(_ObjectType())
    BUILT.clear()
    yield out
    pa.unregister_extension_type(EXTENSION)


REFUSED = f"index.parquet: column 'status' has Arrow extension type '{EXTENSION}', which no mfsgen index holds: refused"


@pytest.mark.parametrize(
    "read",
    [
        lambda out: read_parquet(out / "index.parquet", columns=["status"]),
        lambda out: open_dataset(out),
        lambda out: list(stats_lines(out, out / "stats.png", progress=False, pixels=False)),
    ],
    ids=["read_parquet", "open_dataset", "stats"],
)
def test_an_extension_column_is_refused_before_its_values_are_built(out, read):
    with pytest.raises(ValueError, match=REFUSED):
        read(out)
    assert BUILT == []


def test_a_progress_total_of_such_an_index_builds_nothing(out):
    assert ok_count(str(out)) is None
    assert BUILT == []
