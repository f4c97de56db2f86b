"""A shard's records, checked against each other: its stats JSON (the resume marker), its parquet
index and its tar.

The runner resumes a shard only when `complete_shard` trusts it, and `mfsgen verify` reports what
`shard_problems` finds, so a rerun never merges a shard index that `verify` would refuse. What is
checked here reads the parquet and the tar's size, never the tar's bytes (that is `verify`'s).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.common.jsonio import load_json
from mfsgen.common.yamlio import load_yaml
from mfsgen.shards import index as index_stage
from mfsgen.shards.layout import (
    RESOLVED_MANIFEST,
    OutputLayout,
    UnsafePathError,
    check_depth_cache,
    check_depth_cache_entry,
    sample_key,
)

log = logging.getLogger("mfsgen")
# The columns of a shard's rows that `shard_problems` checks (`row_counts` counts the last three).
RECORD_COLUMNS = ["index", "shard", "key", "tar", "status", "error", "error_code"]


def row_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What a shard's stats record of its rows: ok, failed, failures (by error text) and
    failure_codes (by error code), in sorted order."""
    failed = [row for row in rows if row["status"] != index_stage.STATUS_OK]
    return {
        "ok": len(rows) - len(failed),
        "failed": len(failed),
        "failures": dict(sorted(Counter(row["error"] for row in failed).items())),
        "failure_codes": dict(sorted(Counter(row["error_code"] for row in failed).items())),
    }


def row_gap(row: Mapping[str, Any]) -> str | None:
    """What an index row lacks that every row a run writes has (its dataset, its shard, a failed row's error),
    else None: `mfsgen verify` reports it as a bad_row; the commands that count rows by these
    columns (stats, merge) refuse the output."""
    if row.get("dataset") is None:
        return "the row names no dataset"
    if row.get("shard") is None:  # every path and record of the sample is its shard's
        return "the row names no shard"
    if row.get("status") != index_stage.STATUS_OK and row.get("error") is None:
        return "a failed row names no error"
    return None


def first_gap(rows: Iterable[Mapping[str, Any]]) -> str | None:
    """`row_gap` of the first row that has one, naming its key, else None."""
    return next((f"row {row.get('key')}: {gap}" for row in rows if (gap := row_gap(row)) is not None), None)


def summary_counts(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """What a run's summary.json records of its index rows (the runner sums them from the shards'
    stats, which `shard_problems` holds to their rows): images, ok, failed, failures by stage
    (the error text up to its colon), by code and by text."""
    counts = row_counts(rows)
    stages: Counter[str] = Counter()
    for reason, n in counts["failures"].items():
        stages[(reason or "").split(":", 1)[0]] += n  # a row without its error (an edited index): verify says so
    return {
        "images": len(rows),
        "ok": counts["ok"],
        "failed": counts["failed"],
        "failures_by_stage": dict(stages),
        "failures_by_code": counts["failure_codes"],
        "failures_by_reason": counts["failures"],
    }


def shard_problems(
    layout: OutputLayout, shard: int, stats: Mapping[str, Any], table: pa.Table, tar_bytes: int | None
) -> list[str]:
    """What is wrong with shard `shard` beyond its parquet's digest (`index.digest_problem`): its
    parquet `table` names another shard, key or tar, or does not hold one row per input of the
    range its stats record; its stats' counts are not its rows'; its tar (`tar_bytes`, None:
    absent) is not of the size its stats record. Empty when they all agree."""
    problems = [] if stats.get("shard") == shard else [f"its stats are those of shard {stats.get('shard')!r}"]
    # only the columns checked: a row of all ~140 made a resume's check cost ~15 µs per sample
    rows = table.select(RECORD_COLUMNS).to_pylist()
    span = stats.get("range")
    positions = [row["index"] for row in rows]
    if not (isinstance(span, list) and len(span) == 2 and all(isinstance(v, int) for v in span)) or (
        # the lengths first: a range of 10^10 in a stats file must not become a list
        None in positions or len(range(*span)) != len(positions) or sorted(positions) != list(range(*span))
    ):
        problems.append(f"its parquet does not hold one row per input of the range its stats record ({span!r})")
    name = layout.shard_name(shard)
    for row in rows:
        key = None if row["index"] is None else sample_key(row["index"])
        expected = (shard, key, name if row["status"] == index_stage.STATUS_OK else None)
        if (row["shard"], row["key"], row["tar"]) != expected:
            problems.append(f"row {row['index']} names shard {row['shard']}, key {row['key']!r}, tar {row['tar']!r}")
            break
    counts = row_counts(rows)
    wrong = sorted(key for key, value in counts.items() if stats.get(key) != value)
    if wrong:
        recorded = ", ".join(f"{key} {stats.get(key)!r}" for key in wrong)
        problems.append(f"its stats record {recorded}; its parquet has {', '.join(f'{k} {counts[k]!r}' for k in wrong)}")
    if tar_bytes is None:
        problems.append(f"{name} is missing")
    elif tar_bytes != stats.get("tar_bytes"):
        problems.append(f"{name} has {tar_bytes} bytes, its stats record {stats.get('tar_bytes')}")
    return problems


def read_stats(layout: OutputLayout, shard: int) -> dict[str, Any] | None:
    """The shard's stats JSON, or None when it is missing or not a JSON object."""
    try:
        stats = load_json(layout.storage.read_text(layout.shard_stats(shard)))
    except (OSError, ValueError):
        return None
    return stats if isinstance(stats, dict) else None


def complete_shard(layout: OutputLayout, shard: int, identity: Mapping[str, Any]) -> dict[str, Any] | None:
    """The shard's stats when the shard is complete and may be resumed, else None (it is made
    again from scratch).

    identity: what the stats must record to be this run's (``fingerprint``, ``range``,
    ``inputs_sha256``). Complete also means its records agree (`shard_problems`): a tar of the
    recorded size, a parquet whose rows match their digest and the stats' counts. An emptied,
    truncated or edited file is redone, not trusted (docs/checks.md, "Interrupted and damaged runs").
    """
    stats = read_stats(layout, shard)
    if stats is None or any(stats.get(key) != value for key, value in identity.items()):
        return None
    problems = record_problems(layout, shard, stats)
    if problems:
        log.warning("shard %d is made again: %s", shard, "; ".join(problems))
        return None
    return stats


def rows_by_shard(table: pa.Table) -> dict[int, pa.Table]:
    """The index's rows of each shard, in input order."""
    ordered = table.sort_by([("shard", "ascending"), ("index", "ascending")]).replace_schema_metadata(None)
    column = pc.fill_null(ordered.column("shard"), -1).to_numpy()  # a null shard (a damaged row) groups apart
    bounds = [0, *np.flatnonzero(column[1:] != column[:-1]) + 1, len(column)]
    return {int(column[a]): ordered.slice(a, b - a) for a, b in zip(bounds, bounds[1:], strict=False) if b > a}


def record_problems(layout: OutputLayout, shard: int, stats: Mapping[str, Any], rows: pa.Table | None = None) -> list[str]:
    """What is wrong with shard `shard` whose stats are ``stats``: its parquet does not read or
    match its digest, or `shard_problems`; with the index's ``rows`` of the shard (`rows_by_shard`),
    its parquet holds other rows (an edited index). Empty when its records agree."""
    try:
        tar_bytes: int | None = layout.storage.size(layout.shard_tar(shard))
    except OSError:
        tar_bytes = None
    try:
        table = index_stage.read_table(layout.shard_index(shard), store=layout.storage)
    except (OSError, pa.ArrowException) as error:
        return [f"its parquet does not read ({error})"]
    digest = index_stage.digest_problem(table)
    problems = shard_problems(layout, shard, stats, table, tar_bytes) + ([] if digest is None else [f"its parquet: {digest}"])
    if rows is not None and index_stage.rows_digest(table.sort_by("index")) != index_stage.rows_digest(rows):
        problems.append(f"its parquet does not hold the index's rows of shard {shard}")
    return problems


def depth_cache_folders(layout: OutputLayout) -> tuple[str | None, ...]:
    """The folders whose entries an index row's ``depth_cache`` may name: OUT/depth_cache and the
    run's ``depth.cache_dir`` (manifest.resolved.yaml; relative to OUT when inside it, else as
    written), and for a folder without a manifest (`mfsgen merge`'s, whose rows keep their parts'
    caches outside it) None: any cache entry outside it. OSError or YamlError when the manifest
    cannot be read."""
    own = layout.relative(layout.depth_cache)
    try:
        manifest = load_yaml(layout.storage.read_text(layout.resolved_manifest), RESOLVED_MANIFEST)
    except FileNotFoundError:
        return own, None
    depth = manifest.get("depth") if isinstance(manifest, Mapping) else None  # another shape names no cache
    cache_dir = str(depth.get("cache_dir") or own) if isinstance(depth, Mapping) else own
    return own, storage.relative_to(cache_dir, layout.root) or cache_dir


def names_cache_entry(value: str, folders: Sequence[str | None]) -> bool:
    """Whether ``value`` names a depth cache entry below one of ``folders`` (`depth_cache_folders`;
    None: below any folder outside the output, an absolute path or a URL)."""
    for folder in folders:
        try:
            if folder is None:
                check_depth_cache_entry(value)
                if "://" in value or value.startswith("/"):
                    return True
            else:
                check_depth_cache(value, folder)
                return True
        except UnsafePathError:
            continue
    return False
