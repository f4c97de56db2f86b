"""The output folder: every path, key and marker of a run, in one place (docs/ARCHITECTURE.md)."""

from __future__ import annotations

import contextlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from mfsgen.common import storage
from mfsgen.common.atomic import temporary_of
from mfsgen.common.storage import DEFAULT, Storage

KEY_DIGITS = 9
SHARD_DIGITS = 6
# Keys and tar names read back from an index are data, not trusted paths: only digits, so that no
# key or tar name (``../../x``, ``/etc/x``) can make a reader or an exporter leave its folder.
_KEY = re.compile(rf"[0-9]{{{KEY_DIGITS},}}")
_TAR_NAME = re.compile(rf"shards/[0-9]{{{SHARD_DIGITS},}}\.tar")
# The files a run writes, relative to the root ('/'-separated): what ``--overwrite`` may delete.
# Temporaries are ``.<name>.tmp-<pid>`` beside their file (mfsgen.common.atomic).
_SHARD = rf"[0-9]{{{SHARD_DIGITS},}}"
# The files of a shard in shards/: tar, parquet, stats (resume marker), depth marker.
_SHARD_SUFFIXES = r"(\.tar|\.parquet|_stats\.json|_depth\.json)"
_SHARD_FILE = re.compile(rf"^(\d{{{SHARD_DIGITS}}}){_SHARD_SUFFIXES}$")
_HEX = "[0-9a-f]"
INDEX, INPUTS, SUMMARY, RESOLVED_MANIFEST, RUN_MARKER, LOCK = (
    "index.parquet",
    "inputs.parquet",
    "summary.json",
    "manifest.resolved.yaml",
    "run.json",
    ".lock",
)
CARD, WIDS_INDEX = "README.md", "shards/wids.json"
STATS_FIGURE = "stats.png"  # `mfsgen stats`' figure, by default
PREVIEW_FIGURE = "preview.png"  # `mfsgen preview`'s sheet when drawn into the folder (as `make demo` does)
_WRITTEN = (
    *(
        re.escape(name)
        for name in (INDEX, INPUTS, SUMMARY, RESOLVED_MANIFEST, RUN_MARKER, CARD, WIDS_INDEX, STATS_FIGURE, PREVIEW_FIGURE)
    ),
    rf"shards/{_SHARD}{_SHARD_SUFFIXES}",
    rf"depth_cache/{_HEX}{{2}}/{_HEX}{{64}}\.exr",
    rf"depth_pass/{_SHARD}/{_HEX}{{2}}/{_HEX}{{64}}\.exr",
    rf"depth_cache/{_HEX}{{2}}/{_HEX}{{64}}\.conf\.exr",
    rf"depth_pass/{_SHARD}/{_HEX}{{2}}/{_HEX}{{64}}\.conf\.exr",
    r"curate/(settings|done)\.json",
    r"curate/round[0-9]+/bound\.json",
    rf"curate/round[0-9]+/{_SHARD}(\.scores\.parquet|\.tar|\.parquet|_stats\.json|_staged\.json|_regenerated\.json)",
)
_WRITTEN_RE = re.compile("|".join(f"(?:{pattern})" for pattern in _WRITTEN))
# The probe a cluster run writes at the top of a local output folder for its workers to look for
# (mfsgen.runner.executors.workers), removed at once; a run killed meanwhile leaves it.
WORKER_PROBE_PREFIX = ".worker-probe-"
_WORKER_PROBE = re.compile(rf"{re.escape(WORKER_PROBE_PREFIX)}{_HEX}{{16}}")
# A depth cache entry below its cache folder: ab/ab<62 more hex digits>.exr (mfsgen.depth.cache).
_CACHE_ENTRY = re.compile(rf"(?P<prefix>{_HEX}{{2}})/(?P=prefix){_HEX}{{62}}\.exr")
# The folders a run makes, deepest first (removed by ``--overwrite`` only once empty).
RUN_FOLDERS = ("depth_pass", "depth_cache", "shards", "curate")


class UnsafePathError(ValueError):
    """A sample key or tar name from an index that is not one mfsgen writes (it could name a path
    outside the output folder or the export's destination)."""


def sample_key(index: int) -> str:
    """The tar key of input ``index``: zero-padded, no dots (``000000042``)."""
    return f"{index:0{KEY_DIGITS}d}"


def check_key(key: object) -> str:
    """``key`` when it is a sample key mfsgen writes (digits only, at least `KEY_DIGITS`), else
    UnsafePathError: every path built from an index's ``key`` column goes through this check."""
    if not isinstance(key, str) or not _KEY.fullmatch(key):
        raise UnsafePathError(f"sample key {key!r} is not one mfsgen writes (at least {KEY_DIGITS} digits)")
    return key


def check_tar_name(name: object) -> str:
    """``name`` when it is a shard tar name mfsgen writes (``shards/NNNNNN.tar``, relative to the
    root), else UnsafePathError: every path built from an index's ``tar`` column goes through this."""
    if not isinstance(name, str) or not _TAR_NAME.fullmatch(name):
        raise UnsafePathError(f"tar {name!r} is not a shard name mfsgen writes (shards/NNNNNN.tar)")
    return name


def is_written(relative: str) -> bool:
    """Whether ``relative`` (a '/'-separated path inside an output folder) is a file a run writes:
    one `OutputLayout` names, its lock, or the temporary of one (``shards/.000000.tar.tmp-41``)."""
    return relative == LOCK or _WRITTEN_RE.fullmatch(relative) is not None or is_temporary(relative)


def is_temporary(relative: str) -> bool:
    """Whether ``relative`` is the temporary of a file a run writes (``shards/.000000.tar.tmp-41``)
    or a cluster run's worker probe (``.worker-probe-<16 hex digits>``, at the top)."""
    if _WORKER_PROBE.fullmatch(relative):
        return True
    folder, _, name = relative.rpartition("/")
    target = temporary_of(name)
    return target is not None and _WRITTEN_RE.fullmatch(f"{folder}/{target}".lstrip("/")) is not None


def check_depth_cache_entry(value: object) -> str:
    """``value`` when it names a depth cache entry (``.../ab/ab<62 hex digits>.exr``) with no
    ``..`` on its way and no chained fsspec URL (``simplecache::...``), else UnsafePathError: what
    a reader of an index row's ``depth_cache`` may open (where the run kept its cache,
    `check_depth_cache` checks against its manifest)."""
    parts = value.split("/") if isinstance(value, str) else []
    if len(parts) < 2 or ".." in parts or not _CACHE_ENTRY.fullmatch("/".join(parts[-2:])):
        raise UnsafePathError(f"depth_cache {value!r} is not a depth cache entry (.../ab/ab<sha256>.exr)")
    if "::" in str(value):  # fsspec's chained URLs: simplecache::http://... downloads into the system's temporary folder
        raise UnsafePathError(
            f"depth_cache {value!r} is a chained fsspec URL: mfsgen reads an index row's entry through none "
            "(its cache layer writes files outside the output folder)"
        )
    return str(value)


def check_depth_cache(value: object, cache_dir: str) -> str:
    """``value`` when it is an index row's ``depth_cache`` as a run with its depth cache in
    ``cache_dir`` writes it (``cache_dir`` relative to the output folder when inside it, else as
    the manifest gives it), else UnsafePathError: an entry's name below that folder, nothing else
    (no ``..``, no other absolute path)."""
    folder = f"{cache_dir.rstrip('/')}/"
    if isinstance(value, str) and value.startswith(folder) and _CACHE_ENTRY.fullmatch(value[len(folder) :]):
        return value
    raise UnsafePathError(f"depth_cache {value!r} is not an entry of the run's depth cache {cache_dir}")


@dataclass(frozen=True)
class OutputLayout:
    """Locations (local paths or URLs such as ``s3://bucket/out``, see `mfsgen.common.storage`)
    in an output folder ``root``.

    index.parquet (one row per input), inputs.parquet (the listing), summary.json,
    manifest.resolved.yaml, run.json (the manifest fingerprint: a marker that the folder holds an
    mfsgen run), .lock (local folders only), shards/NNNNNN.tar + .parquet + _stats.json (the
    shard's resume marker, written last), depth_cache/ (with depth.cache), inpaint_cache/ (with
    synthesis.inpaint_model.cache: filled right views, docs/inpaint.md). A depth pass
    (``executor.depth: pass``) adds shards/NNNNNN_depth.json (the shard's maps are cached: written
    last by the pass) and, without depth.cache, depth_pass/NNNNNN/ (the shard's maps in transit,
    removed once it is complete). README.md (the dataset card) and shards/wids.json (the shard
    list) come last. ``mfsgen stats`` writes stats.png (its figure), ``mfsgen preview`` preview.png
    when asked to draw there. ``mfsgen curate`` adds curate/
    (its scores and staged shards, docs/curation.md).
    `is_written` tells these files (and their temporaries) from anything else. storage: the
    storage options every read and write of the folder uses (`mfsgen.common.storage.Storage`).
    """

    root: str
    storage: Storage = DEFAULT

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", str(self.root))
        object.__setattr__(self, "storage", self.storage.confined(self.root))  # a link swapped in is never written through

    def _at(self, *parts: str) -> str:
        return storage.join(self.root, *parts)

    @property
    def is_local(self) -> bool:
        return storage.is_local(self.root)

    @property
    def index(self) -> str:
        return self._at(INDEX)

    @property
    def inputs(self) -> str:
        return self._at(INPUTS)

    @property
    def summary(self) -> str:
        return self._at(SUMMARY)

    @property
    def resolved_manifest(self) -> str:
        return self._at(RESOLVED_MANIFEST)

    @property
    def run_marker(self) -> str:
        return self._at(RUN_MARKER)

    @property
    def stats_figure(self) -> str:
        return self._at(STATS_FIGURE)

    @property
    def preview_figure(self) -> str:
        return self._at(PREVIEW_FIGURE)

    @property
    def lock(self) -> str:
        return self._at(LOCK)

    @property
    def card(self) -> str:
        return self._at(CARD)

    @property
    def shard_list(self) -> str:
        return self._at(*WIDS_INDEX.split("/"))

    @property
    def shards(self) -> str:
        return self._at("shards")

    def cache(self, purpose: str) -> str:
        """A run cache's default folder (``depth_cache``, ``inpaint_cache``: a step's `caches`)."""
        return self._at(f"{purpose}_cache")

    @property
    def depth_cache(self) -> str:
        return self.cache("depth")

    @property
    def inpaint_cache(self) -> str:
        return self.cache("inpaint")

    def shard_name(self, shard: int) -> str:
        """The tar of shard ``shard`` relative to the root, as the index's ``tar`` column says."""
        return f"shards/{shard:0{SHARD_DIGITS}d}.tar"

    def shard_tar(self, shard: int) -> str:
        return self._at(*self.shard_name(shard).split("/"))

    def shard_index(self, shard: int) -> str:
        return self._at("shards", f"{shard:0{SHARD_DIGITS}d}.parquet")

    def shard_stats(self, shard: int) -> str:
        return self._at("shards", f"{shard:0{SHARD_DIGITS}d}_stats.json")

    def shard_marker(self, shard: int, service: str) -> str:
        """A step's service's marker of shard ``shard`` (the depth pass's ``shards/NNNNNN_depth.json``)."""
        return self._at("shards", f"{shard:0{SHARD_DIGITS}d}_{service}.json")

    def service_folder(self, service: str, shard: int | None = None) -> str:
        """A service's run-private folder (``depth_pass/``), or its folder of one shard (``depth_pass/NNNNNN``)."""
        return self._at(f"{service}_pass", *(() if shard is None else (f"{shard:0{SHARD_DIGITS}d}",)))

    def top_level(self) -> frozenset[str]:
        """The names this layout gives entries at the folder's top (the dataset card, README.md,
        is `mfsgen.shards.card`'s)."""
        records = (self.index, self.inputs, self.summary, self.resolved_manifest, self.run_marker, self.lock)
        paths = (*records, self.stats_figure, self.preview_figure)
        return frozenset(
            self.relative(path)
            for path in (*paths, self.shards, self.depth_cache, self.service_folder("depth"), self.inpaint_cache, self.curation)
        )

    @staticmethod
    def shard_of(name: str) -> int | None:
        """The shard a file name in shards/ belongs to (``000042.tar``, ``.parquet``, ``_stats.json``,
        ``_depth.json``: 42), or None."""
        match = _SHARD_FILE.match(name)
        return None if match is None else int(match.group(1))

    @property
    def curation(self) -> str:
        """``mfsgen curate``'s folder (docs/curation.md)."""
        return self._at("curate")

    def curate_bound(self, round_: int) -> str:
        """``curate/round<R>/bound.json``: the bound a regeneration round made its samples against."""
        return self._at("curate", f"round{round_}", "bound.json")

    def curate_file(self, round_: int, shard: int, suffix: str) -> str:
        """``curate/round<R>/NNNNNN<suffix>``: a round's file of one shard."""
        return self._at("curate", f"round{round_}", f"{shard:0{SHARD_DIGITS}d}{suffix}")

    def relative(self, path: str) -> str:
        """``path`` relative to the root when inside it (portable output), else as it is."""
        inside = storage.relative_to(path, self.root)
        return str(path) if inside is None else inside

    def remove_written(self, folder: str) -> None:
        """Delete the files below ``folder`` (one of the layout's) that a run writes (`is_written`),
        then the folders left empty: anything else there is not mfsgen's and stays, with its folders."""
        for path in self.storage.list_files(folder):  # links to folders are not walked
            if is_written(self.relative(path)):
                self.storage.remove(path)  # a link itself, never what it leads to
        if self.is_local:
            for below, _, _ in sorted(os.walk(storage.local_path(folder)), key=lambda entry: -len(Path(entry[0]).parts)):
                with contextlib.suppress(OSError):  # not empty
                    os.rmdir(below)

    def figure_problem(self, path: Path, own: str, noun: str = "the figure") -> str | None:
        """What is wrong with ``path`` as the local PNG a command draws of this folder (``noun``
        names it), None when nothing: it must be named .png (a viewer would take PNG bytes under
        another name for damaged) and lie outside the folder when it holds a run, but for the
        command's own figure there, ``own`` (`stats_figure`, `preview_figure`: any other file
        there is one `mfsgen verify` reports as not written by mfsgen)."""
        if path.suffix.lower() != ".png":
            return f"{noun} is a PNG: name it {path.with_suffix('.png').name}"
        own_path = path.resolve() == storage.local_path(own).resolve() if self.is_local else True
        if own_path or not (self.storage.exists(self.index) or self.storage.exists(self.run_marker)):
            return None  # another folder's files are not mfsgen's to judge (its reader says what it is)
        if path.resolve().is_relative_to(storage.local_path(self.root).resolve()):
            return (
                f"it lies inside the output folder {self.root}, where `mfsgen verify` reports any file mfsgen does not "
                "write: choose another with -o"
            )
        return None

    def missing_index(self) -> str:
        """The message for a folder without index.parquet: `unfinished_reason`, after the index's path."""
        return f"{self.index} does not exist: {self.unfinished_reason()}"

    def unfinished_reason(self) -> str:
        """Why ``root``, which holds no index.parquet, is not a finished output folder, and what to do:
        a run still going or killed part-way (its run.json is there) is finished by rerunning it;
        anything else (no such folder, a file, another folder) is not an output folder."""
        if self.storage.exists(self.run_marker):
            return (
                f"the run in {self.root} has not finished (index.parquet is written when every shard is done): "
                "rerun `mfsgen run` with its manifest to finish it (it resumes)"
            )
        found = self.storage.is_dir(self.root), self.storage.is_file(self.root)
        what = "" if found[0] else " (it is a file)" if found[1] else " (no such folder)"
        return f"{self.root} is not an mfsgen output folder{what}: name the folder `mfsgen run` wrote (its --out or output.dir)"
