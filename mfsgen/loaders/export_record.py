"""What an export wrote into DEST, so that a resumed export counts as finished only its own files.

A file at a sample's path is no proof that the export made it: a hard link planted there (to a
file of the user's, or of anyone's) would be counted as a finished sample and carried into the
dataset. So as each task of samples finishes, the exporting process appends the size and SHA-256
of every file the task wrote to ``DEST/mfsgen_export.files.jsonl`` (`append_written`: one JSON
line per task, opened without following links), and when the export is complete it rewrites the
file sorted by path (`finish_written`: the same bytes whatever the workers). On resume a file is
complete when, looked at without following links, it is a regular file of a recorded size and
SHA-256 (`is_recorded`); anything else is written again (by rename, never through the file).
Resuming reads DEST's files once, far less work than making them. The record is a file at DEST's
top, beside ``mfsgen_export.json``, where no loader lists samples.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections import defaultdict
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import BinaryIO

from mfsgen.common.atomic import atomic_write_bytes, open_in_place
from mfsgen.common.confined import NotAFileError, open_regular, sha256_file
from mfsgen.common.jsonio import load_json

WRITTEN = "mfsgen_export.files.jsonl"
# The most bytes of one line of the record read: a task's line names a few files of each of its
# samples (`mfsgen.loaders.export.CHUNK`), some hundred bytes each.
LINE_LIMIT = 16 << 20

Digests = dict[str, tuple[int, str]]  # (size, SHA-256) by path relative to DEST ('/'-separated)
Recorded = Mapping[str, set[tuple[int, str]]]


def digests(files: Mapping[str, bytes]) -> Digests:
    """The size and SHA-256 of each file's bytes, by path."""
    return {path: (len(data), hashlib.sha256(data).hexdigest()) for path, data in files.items()}


def _line(written: Digests) -> bytes:
    return json.dumps(dict(sorted(written.items())), separators=(",", ":")).encode() + b"\n"


def append_written(dest: Path, written: Digests) -> None:
    """Append one task's files to the record, fsynced (a line cut by a kill is ignored when read)."""
    descriptor = open_in_place(dest / WRITTEN, os.O_WRONLY | os.O_APPEND, "the export's record")
    with os.fdopen(descriptor, "ab") as handle:
        handle.write(_line(written))
        handle.flush()
        os.fsync(handle.fileno())


def _lines(dest: Path) -> list[Digests]:
    """The record's lines in the order written. Lines that do not read (cut by a kill or a full
    disk, edited) count as absent: their samples are written again."""
    path = dest / WRITTEN
    if not os.path.lexists(path) or path.is_symlink():  # a link: the export refused it already
        return []
    found = []
    with open_regular(path) as handle:
        for line in _bounded_lines(handle):
            try:
                found.append({str(name): (int(size), str(digest)) for name, (size, digest) in load_json(line).items()})
            except (ValueError, TypeError, AttributeError):
                continue
    return found


def _bounded_lines(handle: BinaryIO) -> Iterator[bytes]:
    """The lines of ``handle``, each read no further than `LINE_LIMIT` bytes: a longer one (no
    task writes one: a sparse file of gigabytes without a line end was read whole) is passed over
    in chunks of that size, as a line that does not read."""
    while line := handle.readline(LINE_LIMIT):
        if line.endswith(b"\n") or len(line) < LINE_LIMIT:
            yield line
            continue
        while (rest := handle.readline(LINE_LIMIT)) and not rest.endswith(b"\n"):
            pass


def read_written(dest: Path) -> Recorded:
    """Every recorded (size, SHA-256) of each path."""
    found: defaultdict[str, set[tuple[int, str]]] = defaultdict(set)
    for line in _lines(dest):
        for name, entry in line.items():
            found[name].add(entry)
    return found


def finish_written(dest: Path) -> None:
    """Rewrite the record as one line sorted by path, each path's last entry (what it holds now),
    atomically, once every sample is written."""
    merged: Digests = {}
    for line in _lines(dest):
        merged |= line
    atomic_write_bytes(dest / WRITTEN, _line(merged))


def _sha256(path: Path) -> str | None:
    try:
        return sha256_file(path)  # a FIFO swapped in after lstat is refused, not read
    except NotAFileError:
        return None


def is_recorded(dest: Path, path: str, recorded: Recorded) -> bool:
    """Whether ``dest/path`` is a file this export wrote (`append_written`), unchanged."""
    try:
        info = os.lstat(dest / path)
    except FileNotFoundError:
        return False
    known = {digest for size, digest in recorded.get(path, ()) if size == info.st_size}
    return stat.S_ISREG(info.st_mode) and bool(known) and _sha256(dest / path) in known
