"""Export an output folder in the layouts existing stereo training code reads (docs/loader.md).

The layouts are `mfsgen.loaders.exports` formats (`ExportFormat`, registered in
`mfsgen.loaders.exports.registry.FORMATS`: sceneflow, kitti, middlebury, middlebury2014,
crestereo, triplet, foundationstereo; or ``module:Class``). Each says what it writes for a sample (`ExportFormat.sample_files`)
and for the folder (`ExportFormat.folder_files`); this module streams the samples through
`open_dataset`, writes those files (`write_files`: every sample and folder file goes through it) and resumes.

Resuming: every file is written atomically, and recorded (size, SHA-256) once its task of samples
is written (`mfsgen.loaders.export_record`): a sample whose files are all recorded and unchanged is
skipped, anything else (a file planted or linked there, an edited one) is written again.
``DEST/mfsgen_export.json`` records the format and the SHA-256 of the
source's ``index.parquet``: a DEST holding an export of other data, or another format, is refused.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import os
import stat
import warnings
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, as_completed, wait
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from joblib.externals.loky import ProcessPoolExecutor, cpu_count

from mfsgen.common import storage
from mfsgen.common.atomic import atomic_write_bytes, open_folder, temporary_of, temporary_path
from mfsgen.common.confined import describe_links, links_below
from mfsgen.common.failures import UsageError
from mfsgen.common.jsonio import load_json
from mfsgen.common.locking import lock_exclusively
from mfsgen.common.parent_watch import start_worker
from mfsgen.common.progress import progress_bar
from mfsgen.common.worker_pool import start_pool, stop_pool
from mfsgen.loaders.export_record import Digests, Recorded, append_written, digests, finish_written, is_recorded, read_written
from mfsgen.loaders.exports.base import ExportError, ExportFormat, SampleFiles
from mfsgen.loaders.exports.registry import export_format, format_identity
from mfsgen.loaders.exports.triplet import DEFAULT_TRIPLET, Triplet, parse_triplet
from mfsgen.loaders.reader import StereoDataset, open_dataset, output_folders
from mfsgen.loaders.views import DEFAULT_PAIR, PAIR_FIELDS, pair_fields, pair_members, parse_pair
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import SOURCE_BASELINE, VIEW_FIELDS
from mfsgen.shards.records import first_gap
from mfsgen.synthesis.views import stored_baseline

RECORD = "mfsgen_export.json"
# What a record says of the views an export wrote, when not the source and the right view: the
# pair (--pair) or the format's own choice (the triplet's baselines).
CHOICES = ("pair", "triplet")
# Samples per parallel task: small enough for a live progress bar, large enough to amortise.
CHUNK = 32
# Threads writing a sample's files: each file is fsynced before it counts as complete, and the
# fsyncs (which release the GIL) dominate a sample's time unless they overlap.
WRITER_THREADS = 8


def write_files(dest: Path, written: SampleFiles, writers: ThreadPoolExecutor | None = None) -> None:
    """Write a sample's (or the folder's) files into `dest`: each file atomically (on `writers`'
    threads when given), then the hard links. No link below `dest` is followed, even one made
    while the export runs (`open_folder`)."""
    items = list(written.files.items())
    if writers is None:
        for path, data in items:
            atomic_write_bytes(dest / path, data, dest)
    else:
        list(writers.map(lambda item: atomic_write_bytes(dest / item[0], item[1], dest), items))
    for path, source in written.links.items():
        link_or_copy(dest / source, dest / path, dest)


def link_or_copy(source: Path, path: Path, inside: Path | None = None) -> None:
    """Make `path` a hard link of `source`, atomically; a copy where the file system has no hard
    links. inside: as `atomic_write_bytes`'s (no link below it followed to `path`)."""
    folder, tmp = open_folder(path.parent, inside), temporary_path(path).name
    try:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp, dir_fd=folder)
        os.link(source, tmp, dst_dir_fd=folder, follow_symlinks=False)
        os.replace(tmp, path.name, src_dir_fd=folder, dst_dir_fd=folder)
    except OSError:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp, dir_fd=folder)
        atomic_write_bytes(path, source.read_bytes(), inside)
    finally:
        os.close(folder)


def _fields(dataset: StereoDataset, pair: tuple[float, float] = DEFAULT_PAIR) -> tuple[str, ...]:
    """The members a format gets: all but the extra views', the provenance too (a format may need
    its settings); for another pair, those `pair_members` makes."""
    if pair == DEFAULT_PAIR:
        return tuple(field for field in dataset.fields if field not in VIEW_FIELDS)
    return PAIR_FIELDS


def _is_complete(dest: Path, fmt: ExportFormat, key: str, shard: int, fields: Sequence[str], recorded: Recorded) -> bool:
    """Whether each of the sample's files is one this export wrote, unchanged (`export_record`)."""
    return all(is_recorded(dest, path, recorded) for path in fmt.paths(key, shard, fields).values())


def _export_samples(
    dataset: StereoDataset, dest: str, fmt: ExportFormat, pair: tuple[float, float] = DEFAULT_PAIR
) -> tuple[int, int, Digests]:
    """Write every sample of `dataset` (its views ``pair`` as left and right); returns (samples
    written, pixels marked invalid, what was written: `export_record.digests`)."""
    shards = dataset.index["shard"].to_pylist()
    invalid = 0
    recorded: Digests = {}
    with ThreadPoolExecutor(WRITER_THREADS) as writers:
        for i in range(len(dataset)):
            # every member: a format's derived files may use one it has no slot for (occ.png)
            views = dataset.views(i)
            # the sample's own view members: merged runs of other synthesis.views store them in other slots
            members = dataset.read_members(i, fmt.reads(dataset.own_fields(i)) or pair_fields(views, pair) or _fields(dataset))
            written = fmt.sample_files(dataset.key(i), int(shards[i]), pair_members(members, views, pair))
            write_files(Path(dest), written, writers)
            files = digests(written.files)
            recorded |= files | {path: files[source] for path, source in written.links.items()}
            invalid += written.invalid
    return len(dataset), invalid, recorded


def _check_record(dest: Path, fmt: str, index_sha256: str, choices: Mapping[str, Any]) -> None:
    """ExportError unless DEST is empty or holds this export (format, source index, and the
    choices of views: `CHOICES` as ``choices`` says them) to resume."""
    links = links_below(dest, sorted(entry.name for entry in dest.iterdir())) if dest.is_dir() else []
    if links:  # a write through one would leave DEST; a file link would count as a finished sample
        raise ExportError(f"{describe_links(links, dest)}; an export writes only inside DEST: remove them or choose another DEST")
    path = dest / RECORD
    if path.is_file():
        try:
            record = load_json(storage.DEFAULT.read_text(path))  # a record's size at most: a sparse file is not read whole
        except ValueError as error:  # FileTooLargeError and UnicodeDecodeError too
            record = error
        if not isinstance(record, dict):
            raise ExportError(f"{path} is not an export record mfsgen writes ({record}): remove {dest} or choose another DEST")
        # the format's own choices too: an export made by an mfsgen that wrote another "none" lacks them
        other = [name for name in dict.fromkeys((*CHOICES, *choices)) if record.get(name) != choices.get(name)]
        if record.get("format") != fmt or record.get("index_sha256") != index_sha256 or other:
            # a choice by its values: "other no_disparity" said nothing of what differs
            changed = "".join(f"; {name} {record.get(name)!r} there, {choices.get(name)!r} here" for name in other)
            raise ExportError(
                f"{dest} holds a {record.get('format')} export of {record.get('source')} "
                f"(index SHA-256 {str(record.get('index_sha256'))[:12]}...{changed}); "
                f"resuming needs the same format, output folder and choices: remove {dest} or choose another DEST"
            )
    elif dest.exists() and any(temporary_of(entry.name) != RECORD for entry in dest.iterdir()):
        # (the record's own temporary, of an export killed as it began, is removed as it resumes)
        raise ExportError(f"{dest} is not empty and holds no mfsgen export ({RECORD}): choose an empty or new DEST")


def _check_destination(dest: Path, folders: Sequence[str]) -> None:
    """ExportError when DEST is an output folder being read or lies inside one: its files would be
    files the folder's run did not write (`mfsgen verify` reports them)."""
    for folder in filter(storage.is_local, folders):
        target, source = dest.resolve(), storage.local_path(folder).resolve()
        if target.is_relative_to(source):
            where = "is" if target == source else "lies inside"
            raise ExportError(
                f"DEST {dest} {where} the output folder {folder}: an export writes a folder of its own; choose one outside it"
            )


def _check_views(dataset: StereoDataset, fmt: ExportFormat, pair: tuple[float, float]) -> None:
    """ExportError, before anything is written, unless every sample has the views the export
    writes (``pair``, or the format's own): one run's samples all store the same views, a merge of
    runs with other ``synthesis.views`` may hold samples without them."""
    layouts = dataset.view_layouts()
    for views, positions in layouts.items():
        try:
            pair_fields(views, pair)
            fmt.check(views)
        except ValueError as error:
            if len(layouts) == 1:
                raise ExportError(str(error)) from None
            raise ExportError(
                f"{error} ({len(positions)} of the {len(dataset)} samples, the first {dataset.key(positions[0])}: "
                "runs of other synthesis.views merged or read as one); export each run's folder, or views every sample has"
            ) from None


def _check_members(dataset: StereoDataset, fmt: ExportFormat) -> list[str]:
    """ExportError when the format's loaders need a member the output lacks; else the notes on
    loaders that will miss one (the pipeline setting that writes it)."""
    missing = [f for f in fmt.required if f not in dataset.fields]
    if missing:
        raise ExportError(
            f"format {fmt.name} needs the member(s) {missing}, which {dataset.root} lacks: rerun its pipeline with "
            f"encode.optional_members: [{', '.join(missing)}] (e.g. --set 'encode.optional_members=[{', '.join(missing)}]')"
        )
    return fmt.notes(dataset.fields, dataset.root)


def _write_samples(
    dataset: StereoDataset, dest: Path, fmt: ExportFormat, todo: list[int], jobs: int, bar: Any, pair: tuple[float, float]
) -> tuple[int, int]:
    """Write the samples at positions `todo`, in tasks of at most `CHUNK` (fewer so that every
    worker gets one), on no more workers than tasks; returns (written, invalid pixels)."""
    size = max(1, min(CHUNK, -(-len(todo) // jobs)))
    tasks = (dataset.subset(todo[start : start + size]) for start in range(0, len(todo), size))
    calls = ((task, str(dest), fmt, pair) for task in tasks)
    written = invalid = 0
    # `--jobs 100000` started that many processes for 4 samples (the command hung)
    with _results(calls, max(1, min(jobs, -(-len(todo) // size)))) as results:
        for count, bad, files in results:
            append_written(dest, files)  # once the task's files are all written: a task cut short is redone
            written, invalid = written + count, invalid + bad
            bar.update(count)
    return written, invalid


@contextmanager
def _results(calls: Iterable[tuple[Any, ...]], jobs: int) -> Iterator[Iterator[tuple[int, int, Digests]]]:
    """`_export_samples(*call)` of every call, in completion order: in this process (jobs 1),
    else on `jobs` worker processes that end with the block (`worker_pool`: none of them gets the
    terminal's Ctrl-C, which this process answers, nor outlives this one)."""
    if jobs == 1:
        yield (_export_samples(*call) for call in calls)
        return
    pool = start_pool(jobs, max(1, cpu_count() // jobs), start_worker, (os.getpid(), None))
    try:
        yield _completed(pool, calls, 2 * jobs)
    finally:
        stop_pool(pool)


def _completed(pool: ProcessPoolExecutor, calls: Iterable[tuple[Any, ...]], ahead: int) -> Iterator[tuple[int, int, Digests]]:
    """The results of `_export_samples(*call)` on `pool`, as they complete, with at most `ahead`
    calls submitted and not yet done (a task being pickled while another runs)."""
    pending: set[Future[tuple[int, int, Digests]]] = set()
    for call in calls:
        if len(pending) == ahead:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            yield from (future.result() for future in done)
        pending.add(pool.submit(_export_samples, *call))
    yield from (future.result() for future in as_completed(pending))


def _samples(out_dir: str | Path, dataset: StereoDataset) -> list[tuple[str, int]]:
    """(key, shard) of every sample, which its files are named by; ExportError for a row that
    names no shard or lacks what every row a run writes has (`first_gap`), or a key twice."""
    gap = first_gap(dataset.index.select(["key", "status", "dataset", "shard", "error"]).to_pylist())
    if gap is not None:
        raise ExportError(f"{out_dir}: {gap}: run `mfsgen verify {out_dir}`")
    samples = [(dataset.key(i), int(shard)) for i, shard in enumerate(dataset.index["shard"].to_pylist())]
    _check_unique_keys(out_dir, [key for key, _ in samples])
    return samples


def _check_unique_keys(out_dir: str | Path, keys: list[str]) -> None:
    """ExportError when two successful rows share a sample key (an edited index: mfsgen numbers
    every input once), whose files would overwrite each other in DEST, one sample lost unsaid."""
    counts = collections.Counter(keys)
    twice = next((key for key, count in counts.items() if count > 1), None)
    if twice is not None:
        raise ExportError(
            f"{out_dir}: {counts[twice]} rows of its index are sample {twice}, whose files would overwrite each other in "
            f"DEST; mfsgen writes every key once: `mfsgen verify {out_dir}`"
        )


def export(
    out_dir: str | Path,
    dest: str | Path,
    fmt: str | ExportFormat,
    *,
    jobs: int = 1,
    progress: bool = True,
    storage_options: Mapping[str, Any] | None = None,
    pair: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Export the successful samples of output folder `out_dir` (a local path or a URL, read with
    fsspec `storage_options`) to the local folder `dest` in format `fmt` (a registered name,
    ``module:Class``, or an `ExportFormat`).

    jobs: parallel worker processes (1: this process); the files are the same whatever their
    number. Returns a summary: samples, written, skipped (complete from an earlier export),
    invalid_pixels (finite disparities the format cannot store, marked invalid: KITTI above
    255.996 px), notes (loaders that need a member the output lacks). Raises ExportError for an
    unknown format, a DEST holding another export or a member the format needs,
    FileNotFoundError for a folder that is not an output. pair: the baselines (I, J) of the two
    views written as the format's left and right (``synthesis.views``;
    `mfsgen.loaders.views.pair_members`), None: the source and the right view (`DEFAULT_PAIR`,
    which a format choosing its own views refuses when it is given).
    """
    layout = export_format(fmt)
    chosen = pair is not None  # `--pair 0,1` with such a format would be ignored as silently as another pair
    pair = DEFAULT_PAIR if pair is None else (stored_baseline(pair[0]), stored_baseline(pair[1]))  # as views are found
    if jobs < 1:
        raise ExportError(f"jobs must be at least 1, got {jobs}")
    if not storage.is_local(dest):
        raise ExportError(f"DEST {dest} is a URL: an export is a local folder, for training code that reads files")
    dest = storage.local_path(dest)
    dataset = open_dataset(out_dir, storage_options=storage_options)
    _check_destination(dest, output_folders(out_dir, storage_options))
    if len(dataset) == 0:
        raise ExportError(f"{out_dir} has no successful samples to export: `mfsgen stats {out_dir}` lists why its inputs failed")
    notes = _check_members(dataset, layout)
    if pair[0] != SOURCE_BASELINE and layout.synthesised_left_note is not None:
        notes.append(layout.synthesised_left_note)
    if layout.reads(dataset.fields) and chosen:
        raise UsageError(f"--pair does not apply to format {layout.name}, which chooses its own views")
    _check_views(dataset, layout, pair)
    samples = _samples(out_dir, dataset)
    choices = ({} if pair == DEFAULT_PAIR else {"pair": list(pair)}) | layout.choices()
    index_sha256 = hashlib.sha256(dataset.storage.read_bytes(OutputLayout(dataset.root).index)).hexdigest()
    with _exclusive(dest):
        _check_record(dest, format_identity(layout), index_sha256, choices)
        _remove_temporaries(dest)
        record = {
            "format": format_identity(layout),
            "source": storage.absolute(out_dir),
            "index_sha256": index_sha256,
            "samples": len(dataset),
        }
        record |= choices
        atomic_write_bytes(dest / RECORD, json.dumps({**record, "complete": False}, indent=1).encode())
        summary = record | _write_export(dataset, dest, layout, samples, jobs, progress, pair)
        atomic_write_bytes(dest / RECORD, json.dumps(summary | {"notes": notes}, indent=1).encode())
    return {**summary, "notes": notes, "dest": str(dest)}


def _write_export(
    dataset: StereoDataset,
    dest: Path,
    layout: ExportFormat,
    samples: list[tuple[str, int]],
    jobs: int,
    progress: bool,
    pair: tuple[float, float],
) -> dict[str, Any]:
    """Write the samples an earlier export did not finish, then the folder's files; the record's
    counts (complete, written, skipped, invalid_pixels)."""
    fields = _fields(dataset, pair)
    recorded = read_written(dest)
    todo = [i for i, (key, shard) in enumerate(samples) if not _is_complete(dest, layout, key, shard, fields, recorded)]
    # a bar at a terminal, a line every 30 s in a log (as every command's)
    with progress_bar(len(dataset), len(dataset) - len(todo), enabled=progress, unit="samples") as bar:
        written, invalid = _write_samples(dataset, dest, layout, todo, jobs, bar, pair)
    write_files(dest, SampleFiles(layout.folder_files(samples, fields), {}))
    finish_written(dest)
    return {"complete": True, "written": written, "skipped": len(dataset) - len(todo), "invalid_pixels": invalid}


@contextmanager
def _exclusive(dest: Path) -> Iterator[None]:
    """Refuse two exports writing DEST at once (ExportError). The lock is on the folder itself,
    which is made here: no lock file that a loader listing DEST could take for a sample. Where the
    file system cannot lock a folder (`lock_exclusively`), a warning says so and the export goes on."""
    storage.DEFAULT.makedirs(dest)
    descriptor = os.open(dest, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        try:
            unlockable = lock_exclusively(descriptor)
        except BlockingIOError as error:
            raise ExportError(f"another mfsgen export is writing {dest}") from error
        if unlockable is not None:
            warnings.warn(
                f"{dest} cannot be locked on its file system ({unlockable}): two exports into it at once are "
                "not refused there; run one at a time",
                UserWarning,
                stacklevel=4,
            )
        yield
    finally:
        os.close(descriptor)


def _remove_temporaries(dest: Path) -> None:
    """Remove the files a killed export was writing (``.NAME.tmp-PID``, `temporary_of`): hidden
    from globs, but a loader that lists a folder (STTR's occlusion masks) would take them for
    samples. Regular files only, in folders walked without following links (`_check_record`
    refused DEST holding any), under the lock: no other export is writing them."""
    for folder, _, names in os.walk(dest):
        for name in filter(temporary_of, names):
            path = Path(folder, name)
            if stat.S_ISREG(path.lstat().st_mode):
                path.unlink()


def export_lines(
    out_dir: str | Path, dest: str | Path, fmt: str | ExportFormat, *, pair: str | None, triplet: str | None, **options: Any
) -> tuple[str, list[str]]:
    """``mfsgen export``: `export` (``options``: its jobs, progress, storage_options) with the
    views ``pair`` as typed (``"I,J"``; None: not given) and, for format triplet only, its baselines ``triplet``
    (``"L,C,R"``, None: `DEFAULT_TRIPLET`); returns the line it prints and its notes (``"note:
    ..."``, for stderr). Raises what `export`, `parse_pair` and `parse_triplet` raise (ValueError,
    OSError)."""
    layout = export_format(fmt)
    if isinstance(layout, Triplet):
        layout = Triplet(DEFAULT_TRIPLET if triplet is None else parse_triplet(triplet))
    elif triplet is not None:  # it would be ignored: the user meant another format or no --triplet
        raise UsageError(f"--triplet applies to --format triplet only, not {layout.name}: use --pair I,J for its two views")
    summary = export(out_dir, dest, layout, pair=None if pair is None else parse_pair(pair), **options)
    invalid = f"; {summary['invalid_pixels']} pixels above 255.996 px marked invalid" if summary["invalid_pixels"] else ""
    line = f"{summary['written']} samples written, {summary['skipped']} already complete, to {dest}{invalid}"
    return line, [f"note: {note}" for note in summary["notes"]]
