"""``mfsgen merge``: join output folders made in parts into one output folder (docs/loader.md,
"Several output folders").

The parts' inputs are numbered one after the other in the order given (`join_folders`, the
numbering `open_dataset` gives several folders): a sample's index is its part's offset plus its
own, its key that index's key, so keys are unique. Their shards follow one another too (part 2's
shard 0 comes after part 1's last). Every shard is written anew, since its members are named by
key: the members are copied byte for byte (each checked against its SHA-256 as it is read), only
the ``json`` member changes, to record the new key. The depth-cache maps the rows name are copied
along. The merged folder records the parts' fingerprints and passes `mfsgen verify`.

Parts curated alike (`mfsgen curate`, the same ``curate/done.json`` settings: model, spec, metric
and max) keep their curation: each curated row's score is filed in ``MERGED/curate/`` under its
merged index and content digest (its json member changed), with the parts' ``settings.json`` and
a ``done.json`` of the merged rows. Parts curated otherwise, or some curated and some not, are
refused (`_check_curations`): a folder has one curation, which its ``curate_*`` columns are of.

The parts are only read; everything is written inside MERGED, which must be new or empty, in the
order a run writes (each shard's tar, parquet, then its stats; the index last), so a merge cut
short leaves a folder no reader takes for a finished output; merging the same parts into it again
removes what the cut-short merge wrote (temporaries too) and writes it anew.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from mfsgen.common import storage
from mfsgen.common.confined import linked_part
from mfsgen.common.jsonio import load_json
from mfsgen.common.progress import progress_bar
from mfsgen.common.storage import FileTooLargeError, Storage
from mfsgen.common.yamlio import YamlError
from mfsgen.depth.cache import cache_bound
from mfsgen.loaders.reader import StereoDataset, join_folders, open_dataset, output_folders
from mfsgen.runner.run import locked_output
from mfsgen.runner.safety import clear_output, lies_inside, remove_temporaries
from mfsgen.shards import index as index_stage
from mfsgen.shards.card import part_restrictions, write_merged_card
from mfsgen.shards.curation import (
    Score,
    curated_ok_rows,
    done_bound,
    done_summary,
    read_done,
    read_scores,
    sample_digest,
    score_row,
    write_done,
    write_scores,
    write_settings,
)
from mfsgen.shards.layout import LOCK, OutputLayout, is_temporary, is_written, sample_key
from mfsgen.shards.members import EncodeOptions, decode_member, member
from mfsgen.shards.records import (
    depth_cache_folders,
    first_gap,
    names_cache_entry,
    read_stats,
    record_problems,
    rows_by_shard,
    summary_counts,
)
from mfsgen.shards.stats import ShardStats
from mfsgen.shards.writer import ShardWriter


class MergeError(ValueError):
    """A merge that cannot start: fewer than two parts, a part that is not a finished output, a
    MERGED folder that lies inside a part or is not empty (and holds no merge of the same parts)."""


@dataclass(frozen=True)
class PartCuration:
    """A curated part's curation: done.json's settings (the scores' identity and the bound,
    ``metric`` and ``max``), the rounds it lists, and the score of each curated ok row's content,
    by the row's input index in the part."""

    settings: Mapping[str, Any]
    rounds: frozenset[int]
    scores: Mapping[int, Score]


@dataclass(frozen=True)
class Part:
    """One output folder of a merge: its layout, its rows (all, failures too), where its inputs
    and shards start in the merged folder, its fingerprint and input-list digest, and its
    curation (None for a part never curated)."""

    layout: OutputLayout
    dataset: StereoDataset
    offset: int
    shard_offset: int
    fingerprint: str
    inputs_sha256: str
    curation: PartCuration | None


def is_merged(layout: OutputLayout) -> bool:
    """Whether ``layout`` holds a folder `merge` wrote: its summary.json lists the parts
    (``merged_from``). Such a folder has no manifest of its own to rerun or regenerate from."""
    try:
        summary = load_json(layout.storage.read_text(layout.summary))
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and "merged_from" in summary


def _digest(values: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(values).encode()).hexdigest()


def _parts(folders: Sequence[str], store: Storage) -> list[Part]:
    """The parts, each checked to be a finished output with one run's shards."""
    parts: list[Part] = []
    offset = shard_offset = 0
    for folder in folders:
        layout = OutputLayout(folder, store)
        dataset = open_dataset(folder, status=None, storage_options=store.options(folder))
        gap = first_gap(dataset.index.select(["key", "status", "dataset", "shard", "error"]).to_pylist())
        if gap is not None:  # the merged summary counts rows by dataset and reason; shards number the rest
            raise MergeError(f"{folder}: {gap}: run `mfsgen verify {folder}`")
        numbers = [int(shard) for shard in sorted(set(dataset.index["shard"].to_pylist()))]
        stats = [read_stats(layout, shard) for shard in numbers]
        named = {_run_of(entry) for entry in stats}
        runs = {run for run in named if run is not None}
        if None in named:
            raise MergeError(
                f"{folder} has a shard without its stats (or stats naming no run): "
                f"run `mfsgen verify {folder}`, or rerun it to finish it"
            )
        if len(runs) > 1:
            raise MergeError(f"{folder} holds the shards of several runs: run `mfsgen verify {folder}`")
        by_shard = rows_by_shard(dataset.index)  # the merged shards' parquets are written from them
        for shard, entry in zip(numbers, stats, strict=True):  # the merged records are the parts', shifted
            problems = record_problems(layout, shard, entry or {}, by_shard[shard])
            if problems:
                raise MergeError(f"{folder}: shard {shard}: {'; '.join(problems)}: run `mfsgen verify {folder}`")
        fingerprint, inputs_sha256 = runs.pop() if runs else ("", "")
        _check_depth_cache(folder, layout, dataset.index)
        curation = _curation_of(folder, layout, dataset.index)
        parts.append(Part(layout, dataset, offset, shard_offset, fingerprint, inputs_sha256, curation))
        positions, shards = dataset.index["index"].to_numpy(), dataset.index["shard"].to_numpy()
        offset += int(positions.max()) + 1 if len(positions) else 0
        shard_offset += int(shards.max()) + 1 if len(shards) else 0
    return parts


def _run_of(stats: Mapping[str, Any] | None) -> tuple[str, str] | None:
    """The run a shard's stats name (fingerprint, inputs_sha256), None for missing or other stats."""
    fingerprint, inputs_sha256 = (stats or {}).get("fingerprint"), (stats or {}).get("inputs_sha256")
    return (fingerprint, inputs_sha256) if isinstance(fingerprint, str) and isinstance(inputs_sha256, str) else None


def _curation_of(folder: str, layout: OutputLayout, index: pa.Table) -> PartCuration | None:
    """The part's curation, None when it has none (no done.json, no curated row). MergeError for
    one a merge cannot carry: a curation stopped part-way, a curated row no score belongs to."""
    rows = curated_ok_rows(index.to_pylist())
    try:
        done = read_done(layout)
        settings, rounds = done["settings"], frozenset(int(entry["round"]) for entry in done["rounds"])
        done_bound(done)  # the bound the merged rows' curate_keep is made under
    except FileNotFoundError:
        if not rows:
            return None
        raise MergeError(
            f"{folder} has curated rows but no curate/done.json (a curation stopped part-way): rerun its `mfsgen curate`"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise MergeError(f"{folder}: curate/done.json does not read ({error}): run `mfsgen verify {folder}`") from None
    scores = read_scores(layout)
    found = {int(row["index"]): scores.get((int(row["index"]), sample_digest(row))) for row in rows}
    missing = [index for index, score in found.items() if score is None]
    if missing:
        raise MergeError(f"{folder}: curate/ holds no score of input {missing[0]}'s members: run `mfsgen verify {folder}`")
    return PartCuration(settings, rounds, {index: score for index, score in found.items() if score is not None})


def _check_curations(parts: Sequence[Part]) -> None:
    """MergeError unless no part is curated or every one is, with the same done.json settings: a
    merged folder has one curation, which every row's curate columns are of (the scores of one
    network, curate_keep under one bound)."""
    curated = [part for part in parts if part.curation is not None]
    if curated and len(curated) < len(parts):
        named = ", ".join(part.layout.root for part in curated)
        others = ", ".join(part.layout.root for part in parts if part.curation is None)
        raise MergeError(
            f"{named} curated (`mfsgen curate`) but {others} not: a merged folder has one curation; "
            "curate every part with the same model, spec, --metric and --max before merging"
        )
    settings = [part.curation.settings for part in curated if part.curation is not None]
    for part, other in zip(curated[1:], settings[1:], strict=True):
        first = settings[0]
        differ = [
            f"{key} {first.get(key)!r} vs {other.get(key)!r}"
            for key in sorted({*first, *other})
            if first.get(key) != other.get(key)
        ]
        if differ:
            raise MergeError(
                f"{curated[0].layout.root} and {part.layout.root} were curated with other settings ({', '.join(differ)}): "
                "a merged folder has one curation; curate them with the same model, spec, --metric and --max before "
                "merging (another --metric or --max scores nothing again)"
            )


def _check_depth_cache(folder: str, layout: OutputLayout, index: pa.Table) -> None:
    """MergeError, before anything is written, for a row's depth-cache entry that `mfsgen verify`
    refuses (`names_cache_entry`: one of the part's own cache or of its run's depth.cache_dir): an
    index row's path is data, never one that leads out of a folder, and a merged folder keeps a
    path outside it unchecked (it has no manifest to check it against)."""
    named = [(row["key"], row["depth_cache"]) for row in index.select(["key", "depth_cache"]).to_pylist() if row["depth_cache"]]
    if not named:
        return
    try:
        folders = depth_cache_folders(layout)
    except (OSError, YamlError) as error:
        raise MergeError(f"{folder}: manifest.resolved.yaml cannot be read ({error}): run `mfsgen verify {folder}`") from None
    for key, entry in named:
        if not names_cache_entry(entry, folders):
            why = "is not an entry of the output's depth cache"
        elif not _outside(entry) and not is_written(entry):  # a cache_dir inside OUT other than depth_cache/
            why = "is not in OUT/depth_cache, the only cache folder inside a part that a merge copies"
        else:
            continue
        raise MergeError(f"{folder}: row {key}: depth_cache {entry!r} {why}: run `mfsgen verify {folder}`")


def _outside(entry: str) -> bool:
    """Whether a row's depth-cache entry names a file outside its folder (a URL, an absolute path)."""
    return "://" in entry or Path(entry).is_absolute()


def _check_destination(merged: str, folders: Sequence[str], store: Storage) -> None:
    for folder in folders:
        if lies_inside(merged, folder):  # resolved: through a link to a part, or with .. in it, too
            raise MergeError(f"{merged} lies inside {folder}: a merge writes only into a new folder beside its parts")
    if store.is_file(merged):
        raise MergeError(f"{merged} is a file: --out names the new folder a merge writes")


def _empty_destination(layout: OutputLayout, fingerprint: str) -> None:
    """Make MERGED empty for the merge whose run.json records `fingerprint`: a folder holding that
    merge of these same parts cut short (no index.parquet, written last) has its files removed
    (`clear_output`: those a run writes, temporaries included), so that merging again writes
    the bytes an uninterrupted merge writes; any other non-empty folder is refused. A kill while
    run.json (written first) was being written leaves only its temporary: removed, the folder is empty."""
    entries = [storage.relative_to(entry, layout.root) or "" for entry in layout.storage.list_dir(layout.root)]
    entries = [entry for entry in entries if entry != LOCK]  # this merge's own, taken first
    if all(map(is_temporary, entries)):
        remove_temporaries(layout)
        return
    try:
        recorded = load_json(layout.storage.read_text(layout.run_marker))
    except (OSError, ValueError):
        recorded = None
    unfinished = isinstance(recorded, dict) and recorded.get("fingerprint") == fingerprint
    if not unfinished or layout.storage.exists(layout.index):
        held = " (it holds this merge, finished)" if unfinished else ""
        raise MergeError(f"{layout.root} is not empty{held}: a merge writes into a new or empty folder")
    kept = clear_output(layout)
    if kept:
        shown = ", ".join(kept[:5])
        raise MergeError(f"{layout.root} holds files no merge writes ({shown}): a merge writes into a new or empty folder")


def _copy_depth_cache(part: Part, rows: Sequence[Mapping[str, Any]], merged: OutputLayout) -> None:
    """The depth-cache maps the rows name inside their folder, copied to the same place in MERGED
    (content-keyed names: a map two parts share is the same file)."""
    bounds: dict[str, int] = {}
    for row in rows:  # a cache outside the folder stays where it is
        if row["depth_cache"] and not _outside(row["depth_cache"]):
            bound = cache_bound(row["height"] or 0, row["width"] or 0)
            bounds[row["depth_cache"]] = max(bound, bounds.get(row["depth_cache"], 0))
    for relative, bound in sorted(bounds.items()):
        if part.layout.is_local and (link := linked_part(storage.local_path(part.layout.root), relative)) is not None:
            why = f"lies through the symbolic link {link}: a merge copies only a part's own files"
            raise MergeError(f"{relative} of {part.layout.root} {why}")
        target = storage.join(merged.root, *relative.split("/"))
        if not merged.storage.exists(target):
            try:  # read at most its bound: a sparse file of gigabytes costs no more
                data = part.layout.storage.read_bytes(storage.join(part.layout.root, *relative.split("/")), bound)
            except FileTooLargeError:
                why = f"holds more than {bound} bytes, more than a float32 map of its rows' size"
                raise MergeError(f"{relative} of {part.layout.root} {why}: run `mfsgen verify {part.layout.root}`") from None
            merged.storage.put_bytes(target, data)


def _merged_row(row: Mapping[str, Any], part: Part, merged: OutputLayout) -> dict[str, Any]:
    """A part's index row with its merged index, key, shard and tar."""
    index, shard = part.offset + int(row["index"]), part.shard_offset + int(row["shard"])
    tar = merged.shard_name(shard) if row["tar"] is not None else None
    return {**row, "index": index, "key": sample_key(index), "shard": shard, "tar": tar}


def _merge_shard(part: Part, shard: int, positions: Sequence[int], merged: OutputLayout, identity: Mapping[str, str]) -> None:
    """Write one of the part's shards into MERGED: its tar (members copied, the json re-keyed),
    its parquet, then its stats."""
    dataset, new_shard = part.dataset, part.shard_offset + shard
    rows = [_merged_row(row, part, merged) for row in dataset.index.take(list(positions)).to_pylist()]
    with ShardWriter(merged.shard_tar(new_shard), merged.storage) as writer:
        for i, row in zip(positions, rows, strict=True):
            if row["tar"] is None:
                continue
            # every member the sample stores, each checked against its SHA-256: not only those all the
            # part's samples share (a merged part of other synthesis.views), whose locations the row keeps
            members = dataset.read_members(i, dataset.own_fields(i))
            members = {**members, "json": _rekeyed(part, int(i), members["json"], row["key"])}
            row |= index_stage.member_columns(writer.add(row["key"], members))
    if part.curation is not None:
        _merge_scores(part.curation, rows, part.offset, merged, new_shard)
    index_stage.write_table(index_stage.rows_to_table(rows), merged.shard_index(new_shard), store=merged.storage)
    _copy_depth_cache(part, rows, merged)
    old = ShardStats.from_mapping(read_stats(part.layout, shard) or {})
    start, stop = old.range
    stats = dataclasses.replace(
        old,
        shard=new_shard,
        range=(start + part.offset, stop + part.offset),
        tar_bytes=merged.storage.size(merged.shard_tar(new_shard)),
        fingerprint=identity["fingerprint"],
        inputs_sha256=identity["inputs_sha256"],
    )
    merged.storage.put_bytes(merged.shard_stats(new_shard), stats.to_json())


def _rekeyed(part: Part, i: int, data: bytes, key: str) -> bytes:
    """The json member ``data`` of the part's sample at position ``i``, recording its merged
    ``key``; MergeError naming the sample for one that is no provenance of it (an edited member:
    the merged key would hide whose it was)."""
    own, root = part.dataset.key(i), part.layout.root
    try:
        provenance = decode_member("json", data)
    except ValueError as error:  # not JSON, not an object, not UTF-8
        raise MergeError(f"{root}: sample {own}'s json member does not decode ({error}): run `mfsgen verify {root}`") from None
    if provenance.get("key", own) != own:
        found = provenance.get("key")
        raise MergeError(f"{root}: sample {own}'s json member is the provenance of sample {found!r}: run `mfsgen verify {root}`")
    return member("json").encode(provenance | {"key": key}, EncodeOptions())


def _merge_scores(
    curation: PartCuration, rows: Sequence[Mapping[str, Any]], offset: int, merged: OutputLayout, shard: int
) -> None:
    """The part's scores of one shard's curated ``rows`` (merged, with their new member columns),
    filed in MERGED under each row's merged index and content digest (its json member changed)."""
    by_round: dict[int, list[dict[str, Any]]] = {}
    for row in curated_ok_rows(rows):
        score = curation.scores[int(row["index"]) - offset]
        by_round.setdefault(score.round, []).append(score_row(int(row["index"]), sample_digest(row), score))
    for round_, entries in sorted(by_round.items()):
        write_scores(merged, round_, shard, entries)


def _write_curation(parts: Sequence[Part], merged: OutputLayout, rows: Sequence[Mapping[str, Any]]) -> None:
    """MERGED/curate/done.json of the merged ``rows``, under the parts' (one) settings and the
    rounds any of them lists."""
    curation = parts[0].curation
    if curation is not None:
        rounds = frozenset().union(*(part.curation.rounds for part in parts if part.curation is not None))
        write_done(merged, done_summary(curation.settings, rounds, rows))


def _inputs(parts: Sequence[Part]) -> pa.Table:
    """The parts' inputs.parquet rows, numbered one after the other."""
    tables = []
    for part in parts:
        table = index_stage.read_parquet(part.layout.inputs, store=part.layout.storage).replace_schema_metadata(None)
        shifted = pa.array(table["index"].to_numpy() + part.offset, pa.int64())
        tables.append(table.set_column(table.schema.get_field_index("index"), "index", shifted))
    return pa.concat_tables(tables, promote_options="default")


def _summary(table: pa.Table, parts: Sequence[Part], shards: int) -> dict[str, Any]:
    rows = table.to_pylist()
    datasets = Counter(row["dataset"] for row in rows)
    return summary_counts(rows) | {
        "shards": shards,
        "datasets": {name: {"images": n} for name, n in sorted(datasets.items())},
        "merged_from": [{"folder": part.layout.root, "fingerprint": part.fingerprint, "offset": part.offset} for part in parts],
    }


@dataclass(frozen=True)
class MergePlan:
    """A merge checked before anything is written (`plan_merge`): its parts in order, and MERGED."""

    folders: list[str]
    parts: list[Part]
    layout: OutputLayout
    restrictions: list[str]  # why the parts' own records say their data is non-commercial: the merged card says so too

    @property
    def rows(self) -> int:
        """The rows the merge writes (failures too)."""
        return sum(len(part.dataset) for part in self.parts)


def plan_merge(outputs: Sequence[str | Path], merged: str | Path, storage_options: Mapping[str, Any] | None = None) -> MergePlan:
    """The merge of `outputs` (in that order; globs allowed, `output_folders`) into the new folder
    `merged`, every part checked; raises MergeError (see the class), and the reader's errors for a
    part whose index does not check out. storage_options: fsspec options for URLs."""
    folders = output_folders(outputs, storage_options)
    store = Storage.of([(folder, storage_options) for folder in [*folders, str(merged)]])
    if len(folders) < 2:
        raise MergeError(f"a merge needs at least two output folders, got {len(folders)}")
    target = str(merged) if storage.is_local(merged) else storage.absolute(merged)
    _check_destination(target, folders, store)
    parts = _parts(folders, store)
    _check_curations(parts)
    restrictions = [reason for folder in folders for reason in part_restrictions(folder, store=store)]
    return MergePlan(folders, parts, OutputLayout(target, store), restrictions)


def merge(
    outputs: Sequence[str | Path],
    merged: str | Path,
    *,
    storage_options: Mapping[str, Any] | None = None,
    on_progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Merge the output folders `outputs` into the new folder `merged` (`plan_merge`, then
    `write_merge`); returns its summary. on_progress(n): n more samples written."""
    return write_merge(plan_merge(outputs, merged, storage_options), on_progress)


def write_merge(plan: MergePlan, on_progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Write the merge `plan` (`merge`); raises the reader's errors for a member that does not check out."""
    parts, layout = plan.parts, plan.layout
    identity = {
        "fingerprint": _digest([f"{part.fingerprint}@{part.offset}" for part in parts]),
        "inputs_sha256": _digest([part.inputs_sha256 for part in parts]),
    }
    with locked_output(layout):  # a second merge into MERGED at once would empty this one's folder
        _empty_destination(layout, identity["fingerprint"])
        return _write_parts(plan, identity, on_progress)


def _write_parts(plan: MergePlan, identity: dict[str, str], on_progress: Callable[[int], None] | None) -> dict[str, Any]:
    """The merge's files into its empty folder, in a run's order (run.json first, index last)."""
    parts, layout, store = plan.parts, plan.layout, plan.layout.storage
    store.put_bytes(layout.run_marker, json.dumps({"fingerprint": identity["fingerprint"]}).encode())
    store.makedirs(layout.shards)
    if parts[0].curation is not None:  # done.json's settings are settings.json's and the bound (metric, max)
        write_settings(layout, {k: v for k, v in parts[0].curation.settings.items() if k not in ("metric", "max")})
    shards: list[int] = []
    for part in parts:
        for positions in _shard_groups(part.dataset):
            shard = int(part.dataset.index["shard"][int(positions[0])].as_py())
            _merge_shard(part, shard, positions, layout, identity)
            shards.append(part.shard_offset + shard)
            if on_progress is not None:
                on_progress(len(positions))
    index_stage.write_table(_inputs(parts), layout.inputs, store=store)
    table = join_folders(plan.folders, [part.dataset.index for part in parts])
    store.put_bytes(layout.summary, json.dumps(_summary(table, parts, len(shards)), indent=1).encode())
    _write_curation(parts, layout, table.to_pylist())  # before index.parquet: a merge cut short has none
    merged_index = index_stage.concatenated([layout.shard_index(shard) for shard in shards], store=store)
    # before index.parquet, which marks a merge finished (`_empty_destination`): one cut short writes them again
    write_merged_card(layout.root, merged_index.to_pylist(), plan.folders, plan.restrictions, store=store)
    index_stage.write_table(merged_index, layout.index, store=store)
    return {"merged": layout.root, "parts": len(parts), "samples": len(merged_index), "shards": len(shards)}


def merge_lines(
    outputs: Sequence[str], merged: str, *, progress: bool = True, storage_options: Mapping[str, Any] | None = None
) -> Iterator[str]:
    """``mfsgen merge``: `merge` under a progress bar (``progress``) that opens once the parts
    checked out (a refused merge prints its error alone), then the line it prints."""
    plan = plan_merge(outputs, merged, storage_options)
    with progress_bar(plan.rows, enabled=progress, unit="samples") as bar:
        summary = write_merge(plan, bar.update)
    yield f"merged {summary['parts']} outputs, {summary['samples']} samples in {summary['shards']} shards, into {merged}"


def _shard_groups(dataset: StereoDataset) -> list[list[int]]:
    """The positions of each shard's rows (failures too), by shard, in input order."""
    shards = dataset.index["shard"].to_pylist()
    groups: dict[int, list[int]] = {}
    for position in sorted(range(len(dataset)), key=lambda i: dataset.input_index(i)):
        groups.setdefault(int(shards[position]), []).append(position)
    return [groups[shard] for shard in sorted(groups)]
