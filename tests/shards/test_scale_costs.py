"""Costs that grow with the size of a run (600,000 inputs, thousands of shards), counted in
operations rather than timed: what each shard's resume check, the dataset card, ``mfsgen stats``
and the run's summary read or convert per shard and per row."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mfsgen.loaders import stats as stats_module
from mfsgen.runner import run as run_module
from mfsgen.shards import card as card_module
from mfsgen.shards import index as index_module
from mfsgen.shards import records
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import VIEW_STAT_COLUMNS
from mfsgen.shards.stats import ShardStats
from mfsgen.sources import listing
from mfsgen.sources.listing import list_inputs
from tests.helpers.shards import build_output


def _counting(monkeypatch, module, name):
    """Replace ``module.name`` by a wrapper that records each call's arguments; returns the record."""
    calls = []
    original = getattr(module, name)

    def wrapper(*args, **kwargs):
        calls.append((args, kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, wrapper)
    return calls


def test_a_shard_index_is_read_without_a_dataset_scan_as_the_same_table(tmp_path, monkeypatch):
    built = build_output(tmp_path / "out", n=4, samples_per_shard=4, failed=(1,))
    path = OutputLayout(str(built.root)).shard_index(0)
    expected = pq.read_table(path)
    scans = _counting(monkeypatch, index_module.pq, "read_table")
    table = index_module.read_parquet(path)
    assert not scans  # a dataset scan's set-up, once per finished shard, was most of a resume's check
    assert table.equals(expected.replace_schema_metadata(table.schema.metadata), check_metadata=True)
    assert [column.num_chunks for column in table.columns] == [column.num_chunks for column in expected.columns]
    assert index_module.digest_problem(index_module.read_table(path)) is None


def test_a_file_larger_than_a_scan_batch_keeps_the_chunks_read_table_gives(tmp_path):
    # the chunks shape the bytes a rewrite of the table writes (the merged index, mfsgen merge's inputs)
    for rows, groups in ((index_module.SCAN_BATCH_ROWS + 5, 1), (30, 3)):
        path = tmp_path / f"{rows}.parquet"
        pq.write_table(pa.table({"index": np.arange(rows)}), path, row_group_size=-(-rows // groups))
        expected = [len(chunk) for chunk in pq.read_table(path).column("index").chunks]
        assert [len(chunk) for chunk in index_module.read_parquet(str(path)).column("index").chunks] == expected


def test_a_shard_s_record_check_converts_only_the_columns_it_checks(tmp_path, monkeypatch):
    built = build_output(tmp_path / "out", n=4, samples_per_shard=4, failed=(1,))
    layout = OutputLayout(str(built.root))
    table = index_module.read_table(layout.shard_index(0))
    stats = {"shard": 0, "range": [0, 4], **records.row_counts(table.to_pylist())}
    stats["tar_bytes"] = os.path.getsize(layout.shard_tar(0))
    converted = _counting(monkeypatch, records, "row_counts")
    assert records.shard_problems(layout, 0, stats, table, stats["tar_bytes"]) == []
    (rows,), _ = converted[0]
    assert {tuple(row) for row in rows} == {tuple(records.RECORD_COLUMNS)}  # not all ~140 columns


def test_a_shard_s_recorded_range_is_checked_without_a_list_of_its_length(tmp_path):
    """A stats file edited to "range": [0, 10^12] took a list of 10^12 numbers (4 GB for 10^8)."""
    built = build_output(tmp_path / "out", n=4, samples_per_shard=4)
    layout = OutputLayout(str(built.root))
    table = index_module.read_table(layout.shard_index(0))
    stats = {"shard": 0, "range": [0, 10**12], **records.row_counts(table.to_pylist())}
    tar_bytes = os.path.getsize(layout.shard_tar(0))
    assert records.shard_problems(layout, 0, stats | {"tar_bytes": tar_bytes}, table, tar_bytes) == [
        "its parquet does not hold one row per input of the range its stats record ([0, 1000000000000])"
    ]


def test_the_dataset_card_and_wids_index_read_the_index_once_and_only_their_columns(tmp_path, monkeypatch):
    built = build_output(tmp_path / "out", n=4, samples_per_shard=2, failed=(1,))
    reads = _counting(monkeypatch, card_module, "read_parquet")
    summary = {"images": 4, "ok": 3, "failed": 1, "failures_by_stage": {"decode": 1}, "datasets": {}}
    card_module.write_dataset_card(str(built.root), summary, {"name": "test"})
    assert len(reads) == 1  # three whole reads of index.parquet before
    assert reads[0][1]["columns"] == card_module._CARD_COLUMNS
    wids = (built.root / "shards/wids.json").read_text()
    card_module.write_wids_index(str(built.root), "test")
    assert (built.root / "shards/wids.json").read_text() == wids


def test_stats_converts_only_the_columns_it_counts(tmp_path, monkeypatch):
    built = build_output(tmp_path / "out", n=4, samples_per_shard=2, failed=(1,))
    kept = _counting(monkeypatch, stats_module, "kept_by")
    result = stats_module.compute_stats(built.root, pixels=False, keep=["seed>=0"])
    assert result["kept"] == {"seed>=0": 3}
    (_, ok), _ = kept[0]
    # key, shard: to name an edited row (a failed row without its error, one without its dataset or shard)
    asked = {"key", "shard", "status", "dataset", "error_code", "error", "disp_max", "seed", *stats_module.COLUMNS}
    asked |= set(VIEW_STAT_COLUMNS)
    assert set(ok[0]) <= asked  # rows of every column took 5 GB for 600,000 samples


class _CountedList(list):
    """A list that counts the times it is iterated over."""

    iterations = 0

    def __iter__(self):
        type(self).iterations += 1
        return super().__iter__()


def test_the_run_summary_goes_over_the_tasks_once_not_once_per_shard():
    results = [ShardStats(shard, (shard, shard + 1), "f", "s", ok=1) for shard in range(50)]
    tasks = _CountedList(run_module.ShardTask(shard) for shard in range(0, 50, 2))
    rows = {"index": range(50), "status": ["ok"] * 50, "error_code": [None] * 50, "source": ["s"] * 50, "error": [None] * 50}
    summary = run_module._summary(results, pa.table(rows), tasks, 1.0, "out")
    assert summary["shards_processed"] == 25
    assert _CountedList.iterations == 1  # once per result before: quadratic in shards


def test_listing_absolute_paths_computes_no_relative_path_per_entry(tmp_path, monkeypatch):
    folder = tmp_path / "images"
    folder.mkdir()
    paths = [folder / f"{i}.png" for i in range(20)]
    for path in paths:
        path.write_bytes(b"x")
    (tmp_path / "list.txt").write_text("".join(f"{path}\n" for path in paths))
    relative = _counting(monkeypatch, listing.os.path, "relpath")
    images = list_inputs([{"path": str(tmp_path / "list.txt")}])
    assert [Path(image.path) for image in images] == paths
    assert not relative  # one per entry before, only to show a bad entry's name
