"""What an export wrote into DEST, so that a resumed export counts as finished only its own files.

A file at a sample's path is no proof that the export made it: a hard link planted there (to a
file of the user's, or of anyone's) would be counted as a finished sample and carried into the
dataset. So after each chunk of samples is written, the size and SHA-256 of every file it wrote
go into ``DEST/.mfsgen_export/<digest>.json`` (`record_written`; the same bytes whatever the
workers). On resume a file is complete when, looked at without following links, it is a regular
file of the recorded size and SHA-256 (`is_recorded`): anything else is written again (by rename,
never through the file). Resuming reads DEST's files once, far less work than making them.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path

from mfsgen.common.atomic import atomic_write_bytes
from mfsgen.common.confined import NotAFileError, open_regular

WRITTEN = ".mfsgen_export"

Recorded = Mapping[str, set[tuple[int, str]]]  # (size, SHA-256) by path relative to DEST ('/'-separated)


def record_written(dest: Path, files: Mapping[str, bytes]) -> None:
    """Record the files (relative path -> bytes) just written into ``dest``: one JSON file,
    named by the digest of its text, written atomically."""
    entries = {path: [len(data), hashlib.sha256(data).hexdigest()] for path, data in sorted(files.items())}
    text = json.dumps(entries, indent=0).encode()
    atomic_write_bytes(dest / WRITTEN / f"{hashlib.sha256(text).hexdigest()[:32]}.json", text)


def read_written(dest: Path) -> Recorded:
    """Every record in ``dest``, merged: each path's (size, SHA-256) entries. A record that does
    not read (cut by a full disk, edited) counts as absent: its samples are written again."""
    found: defaultdict[str, set[tuple[int, str]]] = defaultdict(set)
    folder = dest / WRITTEN
    if not folder.is_dir() or folder.is_symlink():
        return found
    for path in sorted(folder.glob("*.json")):
        try:
            with open_regular(path) as handle:
                entries = json.loads(handle.read())
            for name, (size, digest) in entries.items():
                found[name].add((int(size), str(digest)))
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return found


def _sha256(path: Path) -> str | None:
    try:
        with open_regular(path) as handle:  # a FIFO swapped in after lstat is refused, not read
            return hashlib.file_digest(handle, "sha256").hexdigest()
    except NotAFileError:
        return None


def is_recorded(dest: Path, path: str, recorded: Recorded) -> bool:
    """Whether ``dest/path`` is a file this export wrote (`record_written`), unchanged."""
    try:
        info = os.lstat(dest / path)
    except FileNotFoundError:
        return False
    digests = {digest for size, digest in recorded.get(path, ()) if size == info.st_size}
    return stat.S_ISREG(info.st_mode) and bool(digests) and _sha256(dest / path) in digests
