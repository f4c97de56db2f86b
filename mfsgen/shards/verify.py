"""Check a finished output folder against its index: every byte of every member, and nothing else.

For each tar the index names, :func:`verify_output` walks the tar's headers from the start (so a
truncated tar, a damaged header and members no index row refers to show up), then for each
successful index row reads every member where the row says: the USTAR header 512 bytes before
must name ``{key}.{field}`` with the recorded size, the bytes must have the recorded SHA-256, and
the member must decode to the row's size (the JSON to its own key, recording what the row
records: source, seed, statistics...). The walk checks every member's padding and the
end-of-archive blocks. It also checks that every parquet's rows match the digest it records
(`mfsgen.shards.index.rows_digest`), that every input of ``inputs.parquet`` has exactly one index
row, that each shard's parquet holds the index's rows of that shard and agrees with its stats
(`mfsgen.shards.records.shard_problems`), that ``summary.json`` records the index's counts, that
``shards/wids.json`` (when present) lists every non-empty tar with its sample count and size, that
each row's ``depth_cache`` names an entry of the run's depth cache, that a curated row's
``curate_*`` columns are the score ``curate/`` holds of the row's content and its ``curate_round``
the round its provenance records (`mfsgen.shards.curation`), and that the folder, ``shards/`` and
``curate/`` hold nothing else (no temporary a killed process left).
"""

from __future__ import annotations

import math
import os
import posixpath
import stat
import tarfile
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from mfsgen.common import storage
from mfsgen.common.confined import kind
from mfsgen.common.jsonio import load_json
from mfsgen.common.progress import progress_bar
from mfsgen.common.storage import Storage
from mfsgen.common.yamlio import YamlError
from mfsgen.shards.curation import done_bound, is_curated, read_done, read_scores, sample_digest, score_file_problems
from mfsgen.shards.index import SCHEMA, STATUS_OK, digest_problem, ok_count, read_parquet, read_table, rows_digest
from mfsgen.shards.layout import (
    CARD,
    WIDS_INDEX,
    OutputLayout,
    is_temporary,
    is_written,
)
from mfsgen.shards.members import FIELDS, field_column
from mfsgen.shards.read import MemberReader, SampleReadError, row_fields
from mfsgen.shards.record import row_mismatches
from mfsgen.shards.records import (
    depth_cache_folders,
    names_cache_entry,
    read_stats,
    row_gap,
    rows_by_shard,
    shard_problems,
    summary_counts,
)

BLOCK = tarfile.BLOCKSIZE
_REGULAR = (tarfile.REGTYPE, tarfile.AREGTYPE)  # what mfsgen writes: files, no links, no pax records

# Problem kinds, in the order reports list them.
KINDS = (
    "missing_sample",  # an input without an index row, or a row whose tar is gone
    "duplicate_sample",  # an input with more than one index row
    "missing_member",  # the index points at bytes that are not the member's (wrong header, past the end)
    "corrupt_member",  # right place, but wrong size, SHA-256 or contents that do not decode
    "bad_row",  # an index row disagrees with its sample's provenance JSON or the curation's scores, or names a path no run writes
    "orphan_sample",  # a key in a tar that no successful index row claims
    "orphan_member",  # a member of a claimed key that the index does not refer to
    "bad_tar",  # truncated, unreadable header, non-zero padding, damaged end-of-archive blocks
    "bad_digest",  # a parquet whose rows do not match the digest it records (or that records none)
    "bad_shard_record",  # a shard's parquet or stats JSON missing or disagreeing with the index or each other
    "missing_file",  # a file every finished run (or curation) has is missing or unreadable
    "bad_summary",  # summary.json disagrees with the index
    "extra_file",  # a file in the folder or shards/ that mfsgen did not write there (or of no shard of the index)
)


_ZERO_BLOCK = b"\0" * BLOCK


class VerifyError(ValueError):
    """The folder cannot be verified at all (no index)."""


@dataclass(frozen=True)
class Problem:
    """One finding. kind: one of `KINDS`; key, tar (relative to the output folder), offset (of the
    member's data, or of the tar header for structure problems): where, when known."""

    kind: str
    detail: str
    key: str | None = None
    tar: str | None = None
    offset: int | None = None

    def __str__(self) -> str:
        where = " ".join(
            part
            for part in (
                f"sample {self.key}" if self.key is not None else "",
                f"in {self.tar}" if self.tar is not None else "",
                f"at offset {self.offset}" if self.offset is not None else "",
            )
            if part
        )
        return f"{self.kind}: {where + ': ' if where else ''}{self.detail}"


@dataclass
class VerifyReport:
    """What was checked and what was found; `ok` when nothing was."""

    root: str  # a local path or a URL
    samples: int = 0
    members: int = 0
    bytes: int = 0
    tars: int = 0
    seconds: float = 0.0
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def counts(self) -> dict[str, int]:
        """Problems per kind, in `KINDS` order, kinds without problems left out."""
        found: defaultdict[str, int] = defaultdict(int)
        for problem in self.problems:
            found[problem.kind] += 1
        return {kind: found[kind] for kind in KINDS if found[kind]}


def _walk(handle: Any, size: int, tar: str) -> tuple[dict[int, tuple[str, int]], list[Problem]]:
    """The members of a tar by data offset: {offset: (name, size)}, and its structure problems:
    truncation, unreadable headers, padding that is not zeros, damaged end-of-archive blocks."""
    members: dict[int, tuple[str, int]] = {}
    problems: list[Problem] = []
    position = 0
    while True:
        handle.seek(position)
        block = handle.read(BLOCK)
        if len(block) < BLOCK:
            problems.append(
                Problem("bad_tar", f"truncated: ends at byte {size} without the end-of-archive marker", tar=tar, offset=position)
            )
            return members, problems
        if block == _ZERO_BLOCK:
            return members, problems + _check_end(handle, position, size, tar)
        try:
            info = tarfile.TarInfo.frombuf(block, "utf-8", "surrogateescape")
        except tarfile.HeaderError as error:
            problems.append(
                Problem("bad_tar", f"unreadable tar header ({error}); members after it are not checked", tar=tar, offset=position)
            )
            return members, problems
        if info.size < 0:  # GNU base-256 numbers can be negative: the walk would step back, forever
            problems.append(
                Problem(
                    "bad_tar",
                    f"member {info.name} states a negative size ({info.size}); members after it are not checked",
                    tar=tar,
                    offset=position,
                )
            )
            return members, problems
        if info.type not in _REGULAR or info.linkname:
            # a member made a link (or a folder, a device) keeps its bytes for a reader by offset,
            # but tar, webdataset and every other reader of the format no longer see them
            kind = f"type {info.type!r}" + (f", a link to {info.linkname!r}" if info.linkname else "")
            problems.append(Problem("bad_tar", f"member {info.name} is no regular file ({kind})", tar=tar, offset=position))
        members[position + BLOCK] = (info.name, info.size)
        end = position + BLOCK + info.size
        position = end + -info.size % BLOCK
        if position > size:
            problems.append(
                Problem(
                    "bad_tar",
                    f"truncated: member {info.name} needs {info.size} bytes, the tar ends at byte {size}",
                    tar=tar,
                    offset=position,
                )
            )
            return members, problems
        handle.seek(end)
        if handle.read(position - end).strip(b"\0"):
            problems.append(Problem("bad_tar", f"the padding after {info.name} is not zeros", tar=tar, offset=end))


# tarfile pads an archive to a multiple of 20 blocks: what follows the end marker is at most that.
_RECORD = 20 * BLOCK


def _check_end(handle: Any, position: int, size: int, tar: str) -> list[Problem]:
    """The end of a tar from its first zero block at `position`: a second zero block, then zeros
    to the end of the file, the record's padding (a longer tail is not mfsgen's: a sparse file of
    gigabytes of zeros, read whole before, took its size in memory)."""
    if size - position > 2 * BLOCK + _RECORD:
        return [
            Problem("bad_tar", f"{size - position} bytes after its last member, more than a tar's end", tar=tar, offset=position)
        ]
    handle.seek(position)
    tail = handle.read(size - position)
    if len(tail) < 2 * BLOCK:
        return [Problem("bad_tar", "the end-of-archive marker is not two zero blocks", tar=tar, offset=position)]
    if tail.strip(b"\0"):
        offset = position + len(tail) - len(tail.lstrip(b"\0"))
        return [Problem("bad_tar", "bytes that are not zeros in or after the end-of-archive marker", tar=tar, offset=offset)]
    return []


def _check_member(reader: MemberReader, handle: Any, row: Mapping[str, Any], name: str, size: int) -> tuple[Problem | None, int]:
    """(problem or None, bytes read) for one member of an index row."""
    key, tar = row["key"], row["tar"]
    prefix = field_column(name)
    offset, length, digest = row[f"{prefix}_offset"], row[f"{prefix}_size"], row[f"{prefix}_sha256"]
    if offset is None or length is None or digest is None:
        return Problem("missing_member", f"{key}.{name} has no location in the index", key, tar), 0
    if offset < BLOCK or offset + length > size:
        return Problem(
            "missing_member", f"{key}.{name} ({length} bytes) lies past the tar's end ({size} bytes)", key, tar, offset
        ), 0
    handle.seek(offset - BLOCK)
    header = handle.read(BLOCK)
    try:
        info = tarfile.TarInfo.frombuf(header, "utf-8", "surrogateescape")
    except tarfile.HeaderError as error:
        return Problem("missing_member", f"no tar header for {key}.{name} before its data ({error})", key, tar, offset), 0
    if info.name != f"{key}.{name}":
        return Problem("missing_member", f"the header before the data names {info.name!r}, not {key}.{name}", key, tar, offset), 0
    if info.size != length:
        return Problem(
            "corrupt_member", f"{key}.{name}: the tar header says {info.size} bytes, the index {length}", key, tar, offset
        ), 0
    try:
        value = reader.read_value(row, name)
    except SampleReadError as error:
        return Problem("corrupt_member", f"{key}.{name}: {error.problem}", key, tar, offset), length
    mismatches = [*row_mismatches(row, value), *_round_mismatch(row, value)] if name == "json" else []
    mismatches += _range_mismatch(row, value) if name == "disp.exr" else []
    if mismatches:
        return Problem("bad_row", f"the index row disagrees with {key}.json: {'; '.join(mismatches)}", key, tar, offset), length
    return None, length


# The coarsest disparity_precision (1/1) rounds a stored map by up to half a pixel from the one its
# row's statistics were computed on.
_RANGE_TOLERANCE = 0.5


def _range_mismatch(row: Mapping[str, Any], disparity: np.ndarray) -> list[str]:
    """The stored target against its row's ``disp_min`` and ``disp_max``: where those are
    finite, every value is, within `_RANGE_TOLERANCE` of them (an edited map of NaN, inf or
    negative values would be exported as targets)."""
    low, high = row.get("disp_min"), row.get("disp_max")
    if not (isinstance(low, float) and isinstance(high, float) and math.isfinite(low) and math.isfinite(high)):
        return []  # a method's map with holes (NaN statistics), or a row of another pipeline's step
    finite = np.isfinite(disparity)
    if not finite.all():
        return [f"disp.exr holds {disparity.size - np.count_nonzero(finite)} values that are not finite, its row none"]
    stored = float(disparity.min()), float(disparity.max())
    if stored[0] < low - _RANGE_TOLERANCE or stored[1] > high + _RANGE_TOLERANCE:
        return [f"disp.exr ranges over [{stored[0]:g}, {stored[1]:g}] px, its row over [{low:g}, {high:g}]"]
    return []


def _round_mismatch(row: Mapping[str, Any], provenance: Mapping[str, Any]) -> list[str]:
    """The row's ``curate_round`` against the round its provenance records made the sample (null
    before any curation, which only the run's own samples, round 0, may be)."""
    if not isinstance(provenance, Mapping):
        return []  # row_mismatches says the json is not mfsgen's
    recorded, made = row["curate_round"], provenance.get("curate_round", 0)
    if recorded == made or (recorded is None and made == 0):
        return []
    return [f"curate_round is {recorded!r}, its provenance records {made!r}"]


def _verify_tar(
    layout: OutputLayout, tar: str, rows: Sequence[Mapping[str, Any]], done: Callable[[int], None]
) -> tuple[list[Problem], int, int]:
    """(problems, members checked, bytes read) for one tar and its successful index rows."""
    path = storage.join(layout.root, *tar.split("/"))
    local = storage.local_path(path) if layout.is_local else None
    # a link's bytes are another folder's, a FIFO's never end: neither is read as the shard
    if not layout.storage.is_file(path) or (local is not None and local.is_symlink()):
        done(len(rows))
        what = f"is {kind(local.lstat().st_mode)}" if local is not None and os.path.lexists(local) else "does not exist"
        if not rows:
            return [Problem("bad_shard_record", f"{tar} {what}", tar=tar)], 0, 0
        return [Problem("missing_sample", f"its tar {tar} {what}", row["key"], tar) for row in rows], 0, 0
    problems: list[Problem] = []
    checked = read = 0
    size = layout.storage.size(path)
    with layout.storage.open_file(path, "rb") as handle, MemberReader(layout.root, layout.storage, sequential=True) as reader:
        walked, structure = _walk(handle, size, tar)
        problems += structure
        claimed: set[int] = set()
        for row in rows:
            for name in dict.fromkeys((*FIELDS, *row_fields(row))):  # the optional members its run wrote
                problem, length = _check_member(reader, handle, row, name, size)
                checked += 1
                read += length
                offset = row[f"{field_column(name)}_offset"]
                if walked.get(offset, ("",))[0] == f"{row['key']}.{name}":
                    claimed.add(offset)
                if problem is not None:
                    problems.append(problem)
            done(1)
    keys = {row["key"] for row in rows}
    orphans: dict[str, list[tuple[int, str]]] = defaultdict(list)
    for offset, (name, _) in sorted(walked.items()):
        if offset not in claimed:
            orphans[name.split(".", 1)[0]].append((offset, name))
    for key, found in orphans.items():
        if key in keys:
            problems += [
                Problem("orphan_member", f"{name} is in the tar but not in the index", key, tar, offset) for offset, name in found
            ]
        else:
            names = ", ".join(name for _, name in found)
            problems.append(Problem("orphan_sample", f"no index row claims its members ({names})", key, tar, found[0][0]))
    return problems, checked, read


def _check_records(layout: OutputLayout, table: pa.Table, shards: Sequence[int]) -> list[Problem]:
    """The index's digest; every input once in it; each shard's records; the summary; the wids
    index; nothing else in the folder."""
    rows = table.to_pylist()
    digest = digest_problem(table)
    problems = [] if digest is None else [Problem("bad_digest", f"index.parquet: {digest}")]
    problems += _check_inputs(layout, rows)
    problems += [Problem("bad_row", gap, row["key"]) for row in rows if (gap := row_gap(row)) is not None]
    problems += _check_shards(layout, table, shards)
    problems += _check_summary(layout, rows, shards)
    problems += _check_wids(layout, table)
    problems += _check_depth_cache(layout, rows)
    problems += _check_curation(layout, rows)
    return problems + _extra_files(layout, shards)


def _check_depth_cache(layout: OutputLayout, rows: Sequence[Mapping[str, Any]]) -> list[Problem]:
    """Each row's ``depth_cache`` names an entry of the output's depth cache: OUT/depth_cache, or
    the run's ``depth.cache_dir`` (manifest.resolved.yaml; a folder `mfsgen merge` made has none:
    any cache entry outside it), as `key` and `tar` name only what a run writes."""
    named = [row for row in rows if row["depth_cache"] is not None]
    if not named:
        return []
    try:
        folders = depth_cache_folders(layout)
    except (OSError, YamlError) as error:
        return [Problem("missing_file", f"manifest.resolved.yaml cannot be read ({error}): depth_cache paths are not checked")]
    return [
        Problem("bad_row", f"depth_cache {row['depth_cache']!r} is not an entry of the output's depth cache", row["key"])
        for row in named
        if not names_cache_entry(row["depth_cache"], folders)
    ]


def _check_curation(layout: OutputLayout, rows: Sequence[Mapping[str, Any]]) -> list[Problem]:
    """Each row's ``curate_*`` columns are the score ``curate/`` holds of the row's content (its
    members' SHA-256s: `mfsgen.shards.curation`), made in the round it records, kept as
    done.json's bound says; a failed row has none."""
    curated = [row for row in rows if is_curated(row)]
    if not curated:
        return []
    problems = [Problem("bad_digest", text) for text in score_file_problems(layout)]
    if problems:
        return problems
    scores = read_scores(layout)
    bound, problems = _curation_bound(layout)
    for row in curated:
        score = scores.get((row["index"], sample_digest(row))) if row["status"] == STATUS_OK else None
        if score is None:
            detail = "a failed row has curate scores" if row["status"] != STATUS_OK else "curate/ holds no score of its members"
            problems.append(Problem("bad_row", f"{detail}: its curate columns are of other content", row["key"], row["tar"]))
            continue
        expected = score.columns(*bound) if bound else score.values()
        wrong = [name for name, value in expected.items() if not _same_value(row[name], value)]
        if wrong:
            found = ", ".join(f"{name} {row[name]!r} (its score: {expected[name]!r})" for name in wrong)
            problems.append(
                Problem(
                    "bad_row",
                    f"the index row disagrees with the curation's score of its content: {found}",
                    row["key"],
                    row["tar"],
                )
            )
    return problems


def _curation_bound(layout: OutputLayout) -> tuple[tuple[str, float] | None, list[Problem]]:
    """(metric, max) that done.json says a row's ``curate_keep`` is made under, else None and why."""
    try:
        done = read_done(layout)
    except (OSError, ValueError):
        return None, [
            Problem("missing_file", "curate/done.json is missing or unreadable: a curation stopped part-way (rerun it)")
        ]
    try:
        return done_bound(done), []
    except ValueError as error:
        return None, [Problem("missing_file", f"{error}: the rows' curate_keep is not checked")]


def _same_value(value: Any, expected: Any) -> bool:
    if isinstance(value, float) and isinstance(expected, float) and math.isnan(value) and math.isnan(expected):
        return True
    return value == expected and (value is None) == (expected is None)


def _check_inputs(layout: OutputLayout, rows: Sequence[Mapping[str, Any]]) -> list[Problem]:
    """Every input of inputs.parquet has exactly one index row, naming the same source."""
    counts = Counter(row["index"] for row in rows)
    keys = {row["index"]: row["key"] for row in rows}
    problems = [Problem("duplicate_sample", f"input {p} has {n} index rows", keys[p]) for p, n in sorted(counts.items()) if n > 1]
    try:
        inputs = read_parquet(layout.inputs, store=layout.storage)
    except FileNotFoundError:
        return [*problems, Problem("missing_file", "inputs.parquet is missing: whether every input has an index row is unknown")]
    except (OSError, pa.ArrowException) as error:
        return [*problems, Problem("missing_file", f"inputs.parquet cannot be read ({error}): inputs are not checked")]
    digest = digest_problem(inputs)
    if digest is not None:
        problems.append(Problem("bad_digest", f"inputs.parquet: {digest}"))
    listed = {row["index"]: row for row in inputs.select(["index", "source", "root", "dataset"]).to_pylist()}
    problems += [
        Problem("missing_sample", f"input {p} of {len(listed)} has no index row") for p in sorted(set(listed) - set(counts))
    ]
    for row in rows:
        item = listed.get(row["index"])
        if item is None:
            problems.append(
                Problem("bad_row", f"input {row['index']} is not in inputs.parquet ({len(listed)} inputs)", row["key"])
            )
        else:
            problems += [
                Problem("bad_row", f"the index row's {name} is {row[name]!r}, inputs.parquet's {item[name]!r}", row["key"])
                for name in ("source", "root", "dataset")
                if row[name] != item[name]
            ]
    return problems


def _check_shards(layout: OutputLayout, table: pa.Table, shards: Sequence[int]) -> list[Problem]:
    """Each shard's stats and parquet exist, agree with each other and the tar
    (`mfsgen.shards.records.shard_problems`) and with this run's marker, and the parquet holds
    exactly the index's rows of the shard."""
    problems: list[Problem] = []
    try:
        fingerprint = load_json(layout.storage.read_text(layout.run_marker)).get("fingerprint")
    except (OSError, ValueError, AttributeError) as error:
        fingerprint = None
        problems.append(Problem("missing_file", f"run.json is missing or unreadable ({error})"))
    by_shard = rows_by_shard(table)
    runs = set()
    for shard in shards:
        name = layout.relative(layout.shard_index(shard))
        stats = read_stats(layout, shard)
        if stats is None:
            problems.append(Problem("bad_shard_record", f"{layout.relative(layout.shard_stats(shard))} is missing or unreadable"))
        try:
            records = read_table(layout.shard_index(shard), store=layout.storage)
        except (OSError, pa.ArrowException) as error:
            problems.append(Problem("bad_shard_record", f"{name} is missing or unreadable ({error})"))
            continue
        digest = digest_problem(records)
        if digest is not None:
            problems.append(Problem("bad_digest", f"{name}: {digest}"))
        if rows_digest(records.sort_by("index")) != rows_digest(by_shard.get(shard, SCHEMA.empty_table())):
            problems.append(Problem("bad_shard_record", f"{name} does not hold the index's rows of shard {shard}"))
        if stats is None:
            continue
        runs.add((stats.get("fingerprint"), stats.get("inputs_sha256")))
        try:
            tar_bytes = layout.storage.size(layout.shard_tar(shard))
        except OSError:
            tar_bytes = None
        tar = layout.shard_name(shard)
        problems += [
            Problem("bad_shard_record", f"shard {shard}: {text}", tar=tar)
            for text in shard_problems(layout, shard, stats, records, tar_bytes)
        ]
    if (fingerprint is not None and any(run[0] != fingerprint for run in runs)) or len(runs) > 1:
        problems.append(Problem("bad_shard_record", "the shards' stats record other manifests or input lists than run.json's"))
    return problems


def _check_summary(layout: OutputLayout, rows: Sequence[Mapping[str, Any]], shards: Sequence[int]) -> list[Problem]:
    """summary.json records the index's counts (`mfsgen.shards.records.summary_counts`), its
    number of shards and each dataset's images."""
    try:
        summary = load_json(layout.storage.read_text(layout.summary))
    except FileNotFoundError:
        return [Problem("missing_file", "summary.json is missing")]
    except (OSError, ValueError) as error:
        return [Problem("bad_summary", f"summary.json cannot be read: {error}")]
    if not isinstance(summary, dict):
        return [Problem("bad_summary", "summary.json is not a JSON object")]
    datasets = Counter(row["dataset"] for row in rows)
    recorded: dict[str, Any] = summary["datasets"] if isinstance(summary.get("datasets"), dict) else {}
    expected = summary_counts(rows) | {"shards": len(shards)}
    found = {key: summary.get(key) for key in expected}
    for name in sorted(set(datasets) | set(recorded), key=str):
        entry = recorded.get(name)
        expected[f"datasets.{name}.images"] = datasets.get(name, 0)
        found[f"datasets.{name}.images"] = entry.get("images") if isinstance(entry, dict) else None
    return [
        Problem("bad_summary", f"summary.json records {key} {found[key]!r}, the index {value!r}")
        for key, value in expected.items()
        if found[key] != value
    ]


def _extra_files(layout: OutputLayout, shards: Sequence[int]) -> list[Problem]:
    """Entries mfsgen did not write: at the top of the folder, names its layout does not give; in
    shards/, files of no shard of the index (leftover temporaries, stray files)."""
    store, known = layout.storage, set(shards)
    allowed = layout.top_level() | {CARD}
    problems = [
        Problem(
            "extra_file",
            f"{name} is a temporary a killed run left (the next run removes it)"
            if is_temporary(name)
            else f"{name} is not a file mfsgen writes in an output folder",
        )
        for name in (posixpath.basename(entry.rstrip("/")) for entry in store.list_dir(layout.root))
        if name not in allowed
    ]
    for entry in store.list_dir(layout.shards):
        name = posixpath.basename(entry.rstrip("/"))
        if f"shards/{name}" == WIDS_INDEX:
            continue
        if layout.shard_of(name) not in known:
            problems.append(Problem("extra_file", f"shards/{name} belongs to no shard of the index"))
    return problems + _not_as_written(layout, shards) + _curation_extras(layout)


def _not_as_written(layout: OutputLayout, shards: Sequence[int]) -> list[Problem]:
    """Names mfsgen writes (at the folder's top, and the index's shard files in shards/) held by
    something else than it writes there: a symbolic link, a FIFO, a socket, a device, a folder
    for a file or a file for a folder (on an object store: objects below a file's name)."""
    folders = {
        posixpath.basename(p) for p in (layout.shards, layout.depth_cache, layout.service_folder("depth"), layout.inpaint_cache)
    }
    shard_files = [layout.relative(p) for s in shards for p in _shard_files(layout, s)]
    top = layout.top_level() - {posixpath.basename(layout.curation)}  # curate/: `_curation_extras`
    names = [*(top | {CARD}), WIDS_INDEX, *shard_files]
    if not layout.is_local:
        return _objects_below_files(layout, set(names) - folders)
    root = storage.local_path(layout.root)
    problems = []
    for name in sorted(names):
        try:
            mode = (root / name).lstat().st_mode
        except (FileNotFoundError, NotADirectoryError):  # the latter: shards/ is a file, reported as such
            continue
        folder = name in folders
        if stat.S_ISLNK(mode) or not (stat.S_ISDIR(mode) if folder else stat.S_ISREG(mode)):
            problems.append(
                Problem("extra_file", f"{name} is {kind(mode)}, not the {'folder' if folder else 'file'} mfsgen writes there")
            )
    return problems


def _objects_below_files(layout: OutputLayout, files: set[str]) -> list[Problem]:
    """Objects whose key continues the name of a file mfsgen writes (``shards/000000.tar/x``;
    ``files`` relative): a folder at the file's name to a file system, so a copy of the output to
    disk fails; a listing of the file's folder shows that name once, as the file."""
    store = layout.storage
    below = store.list_files(layout.shards) + [
        url for name in sorted(files) if "/" not in name for url in store.list_files(storage.join(layout.root, name))
    ]
    problems = []
    for name in sorted({storage.relative_to(url, layout.root) or "" for url in below}):
        parent = posixpath.dirname(name)
        while parent and parent not in files:
            parent = posixpath.dirname(parent)
        if parent:
            problems.append(Problem("extra_file", f"{name} is an object below {parent}, a file mfsgen writes there"))
    return problems


def _shard_files(layout: OutputLayout, shard: int) -> tuple[str, ...]:
    return (layout.shard_tar(shard), layout.shard_index(shard), layout.shard_stats(shard))


def _curation_extras(layout: OutputLayout) -> list[Problem]:
    """In curate/: temporaries a killed curation left (the next one removes them), links, and
    files no curation writes (an object store has neither links nor temporaries)."""
    if not layout.is_local:
        return []
    root = storage.local_path(layout.root)
    if (root / "curate").is_symlink():
        return [Problem("extra_file", "curate is a link: mfsgen writes a folder there")]
    problems = []
    for folder, folders, files in os.walk(root / "curate", followlinks=False):
        for name in sorted([*files, *folders]):
            path = Path(folder) / name
            relative = path.relative_to(root).as_posix()
            if path.is_symlink():
                problems.append(Problem("extra_file", f"{relative} is a link: mfsgen writes none in curate/"))
            elif is_temporary(relative):
                problems.append(
                    Problem("extra_file", f"{relative} is a temporary a killed process left (`mfsgen curate` removes it)")
                )
            elif name in files and not is_written(relative):
                problems.append(Problem("extra_file", f"{relative} is not a file mfsgen curate writes"))
            elif name in files and not stat.S_ISREG(mode := path.lstat().st_mode):
                problems.append(Problem("extra_file", f"{relative} is {kind(mode)}, not the file mfsgen curate writes there"))
        folders[:] = [name for name in folders if not (Path(folder) / name).is_symlink()]
    return problems


def _check_wids(layout: OutputLayout, table: Any) -> list[Problem]:
    """The wids shard index (``shards/wids.json``, when there is one) lists every non-empty tar
    with its sample count and size."""
    store, path = layout.storage, layout.shard_list
    if not store.is_file(path):
        return []
    try:
        listed = {entry["url"]: entry for entry in load_json(store.read_text(path))["shardlist"]}
    except (OSError, ValueError, KeyError, TypeError) as error:
        return [Problem("bad_shard_record", f"{WIDS_INDEX} cannot be read: {error}")]
    counts: dict[str, int] = defaultdict(int)
    for tar, status in zip(table.column("tar").to_pylist(), table.column("status").to_pylist(), strict=True):
        if tar is not None and status == STATUS_OK:
            counts[Path(tar).name] += 1
    problems = []
    for name in sorted(set(counts) | set(listed)):
        entry, tar = listed.get(name), storage.join(layout.shards, name)
        if entry is None:
            problems.append(Problem("bad_shard_record", f"{WIDS_INDEX} does not list shards/{name}"))
        elif entry.get("nsamples") != counts.get(name, 0):
            problems.append(
                Problem(
                    "bad_shard_record",
                    f"{WIDS_INDEX} says shards/{name} has {entry.get('nsamples')} samples, the index {counts.get(name, 0)}",
                )
            )
        elif store.is_file(tar) and entry.get("filesize") != store.size(tar):
            problems.append(
                Problem(
                    "bad_shard_record",
                    f"{WIDS_INDEX} says shards/{name} has {entry.get('filesize')} bytes, it has {store.size(tar)}",
                )
            )
    return problems


def verify_output(
    out_dir: str | Path,
    *,
    jobs: int = 1,
    on_progress: Callable[[int], None] | None = None,
    storage_options: Mapping[str, Any] | None = None,
) -> VerifyReport:
    """Verify an output folder, a local path or a URL (see the module docstring); never modifies it.

    jobs: tars checked at once (threads: hashing and PNG decoding release the GIL).
    on_progress(n): called as n more successful samples are checked (from worker threads).
    storage_options: fsspec options for a URL (as `open_dataset`'s).
    Raises VerifyError when the folder has no readable ``index.parquet``.
    """
    started = time.perf_counter()
    root = str(out_dir) if storage.is_local(out_dir) else storage.absolute(out_dir)
    layout = OutputLayout(root, Storage.of([(root, storage_options)]))
    index = layout.index
    if not layout.storage.exists(index):  # a FIFO or a folder there is refused by read_table, by name
        raise VerifyError(layout.missing_index())
    try:
        table = read_table(index, store=layout.storage)
    except (OSError, ValueError) as error:
        raise VerifyError(f"{index} cannot be read: {error}") from error
    report = VerifyReport(root)
    rows = [r for r in table.to_pylist() if r["status"] == STATUS_OK]
    by_tar: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        if row["tar"] is None:
            report.problems.append(Problem("missing_sample", "a successful row without a tar", row["key"]))
        else:
            by_tar[row["tar"]].append(row)
    shards = sorted(set(table.column("shard").to_pylist()) - {None})
    report.problems += _check_records(layout, table, shards)
    done = on_progress or (lambda n: None)
    # every shard's tar is walked, also one whose samples all failed (it may hold orphans)
    tars = sorted(set(by_tar) | {layout.shard_name(shard) for shard in shards})
    with ThreadPoolExecutor(max(1, jobs)) as pool:
        results = list(pool.map(lambda tar: _verify_tar(layout, tar, by_tar.get(tar, []), done), tars))
    for problems, checked, read in results:
        report.problems += problems
        report.members += checked
        report.bytes += read
    report.samples = len(rows)
    report.tars = len(tars)
    report.problems.sort(key=lambda p: (KINDS.index(p.kind), p.tar or "", p.offset or 0, p.key or ""))
    report.seconds = time.perf_counter() - started
    return report


def verify_lines(
    out_dir: str | Path, *, jobs: int = 1, progress: bool = True, storage_options: Mapping[str, Any] | None = None
) -> Iterator[str]:
    """``mfsgen verify``: `verify_output` under a progress bar (``progress``), then the lines it
    prints (the first 100 problems, or the all-clear); raises VerifyError with the closing
    message when there are problems."""
    with progress_bar(ok_count(str(out_dir), storage_options) or 0, enabled=progress, unit="samples") as bar:
        report = verify_output(out_dir, jobs=jobs, on_progress=bar.update, storage_options=storage_options)
    checked = (
        f"{report.samples} samples, {report.members} members ({report.bytes / 1e6:.1f} MB) in "
        f"{report.tars} tars, {report.seconds:.1f} s"
    )
    if report.ok:
        yield f"verified {checked}: no problems"
        return
    shown = 100
    yield from (str(problem) for problem in report.problems[:shown])
    if len(report.problems) > shown:
        yield f"... and {len(report.problems) - shown} more"
    counts = ", ".join(f"{n} {kind}" for kind, n in report.counts().items())
    root = str(out_dir)
    hint = _remake_hint(OutputLayout(root, Storage.of([(root, storage_options)])), report.problems)
    raise VerifyError(f"{out_dir}: {len(report.problems)} problems ({counts}) in {checked}{hint}")


# Problems of a shard's tar that making the shard again repairs
_TAR_DAMAGE = ("missing_member", "corrupt_member", "orphan_sample", "orphan_member", "bad_tar")


def _remake_hint(layout: OutputLayout, problems: Sequence[Problem]) -> str:
    """How to have a run make the damaged shards again (a rerun skips a shard its `_stats.json`
    marks done, damaged or not); "" for a folder with no manifest to rerun (a merged one)."""
    damaged = sorted(
        {
            shard
            for p in problems
            if p.kind in _TAR_DAMAGE and p.tar and (shard := layout.shard_of(posixpath.basename(p.tar))) is not None
        }
    )
    if not damaged or not layout.storage.exists(layout.resolved_manifest):
        return ""
    markers = ", ".join(layout.relative(layout.shard_stats(shard)) for shard in damaged[:5]) + (
        ", ..." if len(damaged) > 5 else ""
    )
    return f"; to make the damaged shards again, delete their markers ({markers}) and run the run's manifest again"
