"""Index rows never decide where mfsgen reads (issue 31, items 2 and 5, round two): a
``depth_cache`` entry that is absolute outside a cache's naming, climbs with ``..`` or lies
through a symbolic link, and a ``tar`` whose ``shards/`` folder or file is a link, are refused
by name instead of read."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pytest

from mfsgen.loaders.reader import open_dataset
from mfsgen.shards.index import read_table, write_table
from mfsgen.shards.layout import UnsafePathError, check_depth_cache_name
from mfsgen.shards.read import SampleReadError
from tests.helpers.shards import build_output

ENTRY = "ab/" + "0" * 64 + ".exr"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("paths") / "out", n=2, samples_per_shard=2)


@pytest.fixture
def out(built, tmp_path) -> Path:
    return Path(shutil.copytree(built.root, tmp_path / "out", symlinks=True))


def _set_depth_cache(out: Path, value: str) -> None:
    index = out / "index.parquet"
    table = read_table(str(index))
    column = table.schema.get_field_index("depth_cache")
    write_table(table.set_column(column, "depth_cache", pa.array([value] * table.num_rows, pa.string())), str(index))


@pytest.mark.parametrize(
    "value",
    [
        f"depth_cache/../../{ENTRY}",
        f"/etc/../{ENTRY}",
        f"depth_cache//{ENTRY}",
        "/etc/passwd",
        "depth_cache/ab/not-a-digest.exr",
        f"s3://bucket/../{ENTRY}",
    ],
)
def test_a_depth_cache_entry_mfsgen_does_not_write_is_refused(out, value):
    _set_depth_cache(out, value)
    with pytest.raises(UnsafePathError, match="is not a depth cache entry mfsgen writes"):
        open_dataset(out).depth(0)


@pytest.mark.parametrize("value", [f"depth_cache/{ENTRY}", f"/srv/cache/{ENTRY}", f"s3://bucket/cache/{ENTRY}"])
def test_depth_cache_entries_mfsgen_writes_pass(value):
    assert check_depth_cache_name(value) == value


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
