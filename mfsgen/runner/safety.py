"""What keeps a run away from the user's files: where it may write, what it may delete.

- `output_problems`: an output folder that overlaps an input (either contains the other, after
  resolving symbolic links and comparing folders by device and inode, so that a bind mount or
  another alias of an input folder is that folder: a folder input, the folders a list's entries
  are in, a list file), or that is (or contains) ``/``, the home folder or the current folder, is
  refused before anything is written or deleted (`mfsgen run`) and reported by `mfsgen validate`.
- `clear_output` (``--overwrite``) deletes only the files a run writes there (those
  `mfsgen.shards.layout.is_written` names), never anything else, and only in a folder that holds
  a run.
- `unowned_problem`: a folder that holds no run but files of the names a run writes (a user's
  README.md) is refused: the run would replace them.
- `check_links`: a file or folder a run writes (``shards/``, ``depth_cache/``, ``curate/``,
  ``depth_pass/``, ``inpaint_cache/``, the top-level files, anything below those folders) that is a
  symbolic link is refused before anything is written (`mfsgen.common.confined`): a write through
  it would land outside the output folder, a read would carry foreign bytes into the run.
  `check_shared_cache` does the same for a cache shared by runs (``depth.cache_dir``).
- `remove_temporaries`: the temporaries (``.NAME.tmp-PID``) that killed processes left in the
  output folder, at the start of a run and again at its end (a worker killed mid-shard leaves
  one that its retry does not reuse).
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from mfsgen.common import storage
from mfsgen.common.confined import describe_links, linked_part, links_below
from mfsgen.common.jsonio import load_json
from mfsgen.runner.errors import RunError
from mfsgen.shards.layout import CARD, LOCK, RUN_FOLDERS, WORKER_PROBE_PREFIX, OutputLayout, is_temporary, is_written
from mfsgen.sources.listing import LIST_SUFFIXES, IngestError, list_folders

log = logging.getLogger("mfsgen")


class UnsafeOutputError(RunError):
    """An output folder a run must not write or empty; the message says why."""


def _real(location: str) -> Path:
    # realpath, unlike Path.resolve, stops at a symbolic link loop instead of raising
    return Path(os.path.realpath(storage.local_path(location)))


def _remote(location: str) -> str:
    return storage.absolute(location).rstrip("/") + "/"


def _identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of an existing local path, else None."""
    try:
        info = os.stat(path)
    except (OSError, ValueError):
        return None
    return info.st_dev, info.st_ino


def _same(one: Path | str, other: Path | str) -> bool:
    """Whether two locations are one: the same folder or file (device and inode) locally, else equal."""
    if isinstance(one, Path) and isinstance(other, Path):
        return one == other or (_identity(one) or (-1, -1)) == _identity(other)
    return one == other


def _inside(inner: Path | str, outer: Path | str) -> bool:
    """Whether ``inner`` is ``outer`` or below it: locally, whether ``inner`` or one of its folders
    is ``outer`` by device and inode (a bind mount, a case-insensitive or other alias of a folder
    is the folder; path strings would miss it); remote URLs (ending in '/') by prefix."""
    if isinstance(inner, Path) and isinstance(outer, Path):
        if inner.is_relative_to(outer):
            return True
        folder = _identity(outer)
        return folder is not None and any(_identity(path) == folder for path in (inner, *inner.parents))
    return isinstance(inner, str) and isinstance(outer, str) and inner.startswith(outer)


def lies_inside(inner: str, outer: str) -> bool:
    """Whether location ``inner`` is ``outer`` or lies below it, compared as a run compares its
    output with its inputs (`_inside`): local paths resolved (links, ``..``) and by device and
    inode, URLs by prefix; a local path is never inside a URL, nor a URL inside a local path."""
    if storage.is_local(inner) != storage.is_local(outer):
        return False
    if storage.is_local(inner):
        return _inside(_real(inner), _real(outer))
    return _inside(_remote(inner), _remote(outer))


def _input_locations(i: int, source: Mapping[str, Any]) -> Iterator[tuple[str, Path | str, bool]]:
    """(what, location, a folder of images) of manifest input ``i``: a folder (or a recipe's)
    holds images anywhere below it; a local list file's images are below the ``root`` it is given
    and in the folders its entries name (not the list's own folder: absolute entries are their
    own roots), a remote one's below its root."""
    path = source["path"]
    if not storage.is_local(path):
        yield f"inputs[{i}].path", _remote(path), not path.rsplit("/", 1)[-1].lower().endswith(LIST_SUFFIXES)
        if "root" in source:
            yield f"inputs[{i}].root", _remote(source["root"]), True
        return
    real = _real(path)
    if not real.is_file():
        yield f"inputs[{i}].path", real, True
        return
    yield f"inputs[{i}].path", real, False
    if source.get("root"):  # given: the relative entries' images lie below it
        yield f"inputs[{i}].root", _real(source["root"]), True
    try:
        folders = list_folders(source)
    except (IngestError, OSError):  # an unreadable list: the run says so when it lists its inputs
        return
    for folder in folders:
        yield f"the folder of inputs[{i}]'s images", folder, True


def output_problems(inputs: Sequence[Mapping[str, Any]], out: str) -> list[str]:
    """Why a run of the manifest ``inputs`` must not write the output folder ``out`` (a path or a
    URL), one message per problem; empty when it may."""
    local = storage.is_local(out)
    target: Path | str = _real(out) if local else _remote(out)
    found = []
    if local:
        for name, folder in (
            ("the file system's root", Path("/")),
            ("the home folder", Path.home()),
            ("the current folder", Path.cwd()),
        ):
            if _inside(Path(os.path.realpath(folder)), target):
                what = "is" if _same(Path(os.path.realpath(folder)), target) else "contains"
                found.append(f"output folder {target} {what} {name}: a run writes there and --overwrite deletes there")
    for i, source in enumerate(inputs):
        for what, location, images_below in _input_locations(i, source):
            if _inside(location, target):
                relation = "is" if _same(location, target) else "contains"
            elif images_below and _inside(target, location):
                relation = "is inside"
            else:
                continue
            found.append(
                f"output folder {target} {relation} {what} {location}: "
                "outputs and inputs must not overlap (--overwrite would delete input files); choose another output folder"
            )
            break  # one message per input (a list's images may lie in thousands of folders)
    return found


def check_output(inputs: Sequence[Mapping[str, Any]], layout: OutputLayout) -> None:
    """Raise UnsafeOutputError when a run of the manifest ``inputs`` must not write ``layout``'s folder."""
    found = output_problems(inputs, layout.root)
    if found:
        raise UnsafeOutputError("; ".join(found))


def link_problems(layout: OutputLayout) -> list[str]:
    """Why a run must not write ``layout``'s (local) folder because something it writes there is,
    or holds, a symbolic link (`mfsgen.common.confined.links_below`); empty when nothing does.
    Object stores have no links."""
    if not layout.is_local:
        return []
    root = storage.local_path(layout.root)
    found = links_below(root, sorted(layout.top_level() | {CARD}))
    if not found:
        return []
    shared = (
        " (a depth cache shared by runs is set as depth.cache_dir)" if any(n.startswith("depth_cache") for n in found) else ""
    )
    return [f"{describe_links(found, root)}; a run writes only inside its output folder: remove them{shared}"]


def holds_run(layout: OutputLayout) -> bool:
    """Whether the folder holds a run: a ``run.json`` that is a record mfsgen writes (a JSON
    object with a fingerprint), not merely a file of that name."""
    try:
        recorded = load_json(layout.storage.read_text(layout.run_marker))
    except (OSError, ValueError):  # none, unreadable, not JSON
        return False
    return isinstance(recorded, dict) and isinstance(recorded.get("fingerprint"), str)


def unowned_problem(layout: OutputLayout) -> str | None:
    """Why a run must not start in ``layout``'s folder: it holds no run (no ``run.json``) but
    files of the names a run writes at its top or in its ``shards/`` (a README.md or a
    summary.json of the user's, the shards of a run whose run.json is gone), which the run would
    replace; None when it holds a run (those are the run's files) or none of them."""
    store = layout.storage
    if holds_run(layout):
        return None
    # links are left to `check_links`, under the lock (its message names where they lead)
    names = [entry.rstrip("/").rsplit("/", 1)[-1] for entry in store.list_dir(layout.root) if not os.path.islink(entry)]
    if "shards" in names:
        shards = [entry for entry in store.list_dir(layout.shards) if not os.path.islink(entry)]
        names += [f"shards/{entry.rstrip('/').rsplit('/', 1)[-1]}" for entry in shards]
    clashes = [name for name in names if is_written(name) and name != LOCK and not is_temporary(name)]
    if len(clashes) > 5:
        clashes[5:] = [f"{len(clashes) - 5} more"]
    if not clashes:
        return None
    why = f"{layout.run_marker} is not a run record mfsgen writes" if "run.json" in names else "no run.json"
    return (
        f"{layout.root} holds no mfsgen run ({why}) but {', '.join(clashes)}, which a run would replace: "
        "move them or choose another --out (--overwrite refuses it too: they are not a run's files)"
    )


def check_owned(layout: OutputLayout) -> None:
    """Raise UnsafeOutputError when `unowned_problem` finds a problem."""
    problem = unowned_problem(layout)
    if problem is not None:
        raise UnsafeOutputError(problem)


def remove_if_only_lock(layout: OutputLayout) -> None:
    """Remove the local output folder a run made when it holds nothing but the run's lock (the
    run stopped before writing anything): a folder holding anything else is kept as it is."""
    root = storage.local_path(layout.root)
    if [entry.name for entry in root.iterdir()] == [LOCK] and _regular_file(layout.lock, layout.root):
        os.unlink(layout.lock)
        with contextlib.suppress(OSError):  # something appeared meanwhile
            root.rmdir()


def check_links(layout: OutputLayout) -> None:
    """Raise UnsafeOutputError when `link_problems` finds any, or when a folder holds the name of
    a record a run, a curation or a merge writes (index.parquet, summary.json, the card,
    shards/wids.json: replaced by a rename, which a folder refuses, once every shard is done): the
    command would fail there only after all its work."""
    found = link_problems(layout)
    if found:
        raise UnsafeOutputError(found[0])
    records = (layout.index, layout.inputs, layout.summary, layout.resolved_manifest, layout.run_marker)
    for path in (*records, layout.card, layout.shard_list) if layout.is_local else ():
        if storage.local_path(path).is_dir():  # no link: link_problems refused those
            raise UnsafeOutputError(f"{path} is a folder: mfsgen writes it as a file of its own; remove it")


def _unwritable(folder: Path) -> str | None:
    """Why a run could not make local ``folder``: the nearest part of it that exists is a file, or
    a folder above it this process may not write; None when it could, or when it exists. A cache
    that exists may be read-only: one that other runs filled is read, and a run whose maps are all
    in it writes nothing there."""
    existing = next((part for part in (folder, *folder.parents) if part.exists()), None)
    if existing is None or existing == folder and existing.is_dir():
        return None
    if not existing.is_dir():
        return f"{existing} is a file, not a folder"
    if not os.access(existing, os.W_OK | os.X_OK):
        return f"{existing} is a folder this user may not write"
    return None


def check_shared_cache(cache_dir: str, purpose: str, out: str) -> None:
    """Raise UnsafeOutputError when a cache shared by runs (local; ``depth.cache_dir`` for the
    ``depth`` purpose) holds a symbolic link where a run writes (its ``xx/`` folders and maps):
    the folder itself may be reached through a link, nothing below it, unless it lies inside the
    output folder ``out``, which a run writes into through no link (every image failed there);
    or when it cannot be made or written (a file in its path)."""
    if not storage.is_local(cache_dir):
        return
    inside = storage.relative_to(storage.absolute(cache_dir), storage.absolute(out)) if storage.is_local(out) else None
    if inside and (link := linked_part(storage.local_path(out), inside)) is not None:
        raise UnsafeOutputError(
            f"the {purpose} cache {cache_dir} lies in the output folder through the symbolic link {link}: a run writes "
            "into its output folder through none; name the folder it leads to, or remove the link"
        )
    root = storage.local_path(cache_dir)
    unwritable = _unwritable(root)
    if unwritable is not None:  # else every image fails as depth.unexpected, once its depth is made
        raise UnsafeOutputError(f"the {purpose} cache {cache_dir}: {unwritable}: name a folder the run can write")
    found = links_below(root, sorted(entry.name for entry in root.iterdir())) if root.is_dir() else []
    if found:
        raise UnsafeOutputError(f"the {purpose} cache: {describe_links(found, root)}; a run writes only inside it: remove them")


def _files(layout: OutputLayout) -> list[str]:
    """Every file under the layout's root ('/'-separated, relative); symbolic links are not followed."""
    root = layout.root
    if not storage.is_local(root):
        return [name for url in layout.storage.list_files(root) if (name := storage.relative_to(url, root)) is not None]
    base = storage.local_path(root)
    found = []
    for folder, folders, files in os.walk(base, followlinks=False):
        # a link to a folder is listed as an entry (removing it removes the link, not what it leads to)
        links = [name for name in folders if (Path(folder) / name).is_symlink()]
        for name in [*files, *links]:
            found.append((Path(folder) / name).relative_to(base).as_posix())
    return found


def clear_output(layout: OutputLayout) -> list[str]:
    """``--overwrite``: delete an earlier run's files (those `is_written` names) from the output
    folder, and its folders once empty; returns what is kept (anything else, relative paths).

    Raises UnsafeOutputError for a non-empty folder that holds no run (`holds_run`).
    """
    entries = [entry for entry in layout.storage.list_dir(layout.root) if entry != layout.lock]
    if not entries:
        return []
    if not holds_run(layout):
        raise UnsafeOutputError(
            f"--overwrite refuses to empty {layout.root}: it does not hold an mfsgen run (no run.json that mfsgen wrote)"
        )
    kept = []
    for name in _files(layout):
        if name == LOCK:
            continue
        if is_written(name):
            layout.storage.remove(storage.join(layout.root, *name.split("/")))
        else:
            kept.append(name)
    if layout.is_local:
        _remove_empty_folders(storage.local_path(layout.root))
    if kept:
        shown = ", ".join(kept[:5]) + (f" and {len(kept) - 5} more" if len(kept) > 5 else "")
        log.warning("--overwrite kept %d files in %s that no run writes: %s", len(kept), layout.root, shown)
    return kept


def _remove_empty_folders(root: Path) -> None:
    for name in RUN_FOLDERS:
        top = root / name
        if top.is_symlink() or not top.is_dir():
            continue
        for folder, _, _ in sorted(os.walk(top, followlinks=False), key=lambda entry: -len(Path(entry[0]).parts)):
            with contextlib.suppress(OSError):  # not empty: something no run writes is in it
                os.rmdir(folder)


def remove_temporaries(layout: OutputLayout) -> list[str]:
    """Remove the temporaries (``.NAME.tmp-PID`` of a file a run or a curation writes, a cluster
    run's worker probe) in the
    output folder, its ``shards/``, ``curate/``, ``curate/round<R>/`` and its own depth cache's
    ``depth_cache/ab/`` (a shared cache elsewhere may have writers of its own); returns them. Only regular files (a
    link is never followed nor removed), and only while holding the output's lock: then no other
    process writes there. Object stores get none (a remote shard is written locally and uploaded whole)."""
    if not layout.is_local:
        return []
    patterns = [(folder, ".*.tmp-*") for folder in (layout.root, layout.shards, layout.curation)]
    patterns.append((layout.root, f"{WORKER_PROBE_PREFIX}*"))
    patterns += [(layout.curation, "round*/.*.tmp-*"), (layout.depth_cache, "*/.*.tmp-*")]
    stale = [
        path
        for folder, pattern in patterns
        for path in layout.storage.glob(folder, pattern)
        if is_written(storage.relative_to(path, layout.root) or "") and _regular_file(path, layout.root)
    ]
    for path in stale:
        layout.storage.remove(path)
    return stale


def _regular_file(path: str, root: str) -> bool:
    """Whether ``path`` is a regular file itself (not a link, whatever it points at), in folders
    below ``root`` that are no links either (a linked ``curate/`` leads outside the output)."""
    local, base = storage.local_path(path), storage.local_path(root)
    folders = [parent for parent in local.parents if parent.is_relative_to(base) and parent != base]
    return stat.S_ISREG(local.lstat().st_mode) and not any(folder.is_symlink() for folder in folders)
