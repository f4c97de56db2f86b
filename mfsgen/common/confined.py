"""Folders mfsgen writes into stay inside themselves: no symbolic link below them; what it
reads there is a regular file.

A link planted in an output folder (``OUT/shards -> ~/photos``, ``DEST/000001 -> ~/work``, a file
link counted as a finished sample) would make a write land outside the folder, or carry foreign
bytes into it. Writers refuse such a folder before writing anything (`mfsgen.runner.safety`,
`mfsgen.loaders.export`). Below a folder without links every real path stays inside it, so links
are all there is to find; hard links need no refusal, as every file is replaced by a rename
(`mfsgen.common.atomic`), never written through. `check_inside` checks, before a command writes,
the names it will write below a folder the user named (``mfsgen eval --out``, ``stats -o``, the
model cache): the folder itself may be reached through links (the user's choice), nothing below it.

Reading: `open_regular` opens a file mfsgen reads (an index, a record, a shard tar) only when it
is a regular file: a FIFO planted at ``OUT/index.parquet`` would block the reader forever, a
device would stream without end.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import stat
from collections.abc import Iterable
from pathlib import Path

from mfsgen.common.atomic import atomic_write_bytes

# What a non-regular file is, for the messages (stat.S_IFMT values).
_KINDS = {
    stat.S_IFIFO: "a FIFO (named pipe)",
    stat.S_IFSOCK: "a socket",
    stat.S_IFCHR: "a character device",
    stat.S_IFBLK: "a block device",
    stat.S_IFDIR: "a folder",
    stat.S_IFLNK: "a symbolic link",
    stat.S_IFREG: "a file",
}


class NotAFileError(OSError):
    """A path mfsgen reads or writes as a regular file that is something else (a FIFO, a socket, a
    device, a folder, a symbolic link); the message names it and what it is."""


class LinkedFolderError(ValueError):
    """A folder mfsgen would write into that is, or holds where it writes, a symbolic link."""


def kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words (``"a FIFO (named pipe)"``)."""
    return _KINDS.get(stat.S_IFMT(mode), "not a regular file")


def is_file(path: Path) -> bool:
    """Whether ``path`` is a file; False for a name too long for any file (a part over 255 bytes:
    ``Path.is_file`` raises OSError there, as it does not for a name merely absent)."""
    try:
        return path.is_file()
    except OSError as error:
        if error.errno != errno.ENAMETOOLONG:
            raise
        return False


def open_regular(path: str | os.PathLike[str]) -> io.BufferedReader:
    """``path`` opened for reading (binary), NotAFileError unless it is a regular file (a link to
    one is followed, as readers do). Opened without blocking (``O_NONBLOCK``), so a FIFO is refused
    instead of waiting for a writer that never comes."""
    try:
        descriptor = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:  # a socket cannot be opened at all (ENXIO)
        mode = os.stat(path).st_mode if os.path.exists(path) else stat.S_IFREG
        if stat.S_ISREG(mode):
            raise
        raise NotAFileError(f"{path} is {kind(mode)}, not a file: mfsgen reads only regular files there; remove it") from error
    mode = os.fstat(descriptor).st_mode
    if not stat.S_ISREG(mode):
        os.close(descriptor)
        raise NotAFileError(f"{path} is {kind(mode)}, not a file: mfsgen reads only regular files there; remove it")
    os.set_blocking(descriptor, True)
    return os.fdopen(descriptor, "rb")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes; NotAFileError for a FIFO or a device (reading would block)."""
    with open_regular(path) as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def links_below(root: Path, names: Iterable[str]) -> list[str]:
    """The entries named ``names`` (relative to the folder ``root``, '/'-separated) that are
    symbolic links (dangling ones too), and every link below those that are folders, as sorted
    relative paths. Walks without following links."""
    found = []
    folders = []
    for name in names:
        path = root / name
        if path.is_symlink():
            found.append(name)
        elif path.is_dir():
            folders.append((path, name))
    while folders:  # a stack rather than recursion: any depth of nested folders
        folder, relative = folders.pop()
        with os.scandir(folder) as entries:
            for entry in entries:
                name = f"{relative}/{entry.name}"
                if entry.is_symlink():
                    found.append(name)
                elif entry.is_dir(follow_symlinks=False):
                    folders.append((Path(entry.path), name))
    return sorted(found)


def describe_links(found: list[str], root: Path) -> str:
    """One line naming the links `links_below` found in ``root`` (the first five)."""
    shown = ", ".join(f"{name} -> {os.readlink(root / name)}" for name in found[:5])
    more = f" and {len(found) - 5} more" if len(found) > 5 else ""
    return f"{root} holds symbolic links where mfsgen writes: {shown}{more}"


def linked_part(root: Path, name: str) -> Path | None:
    """The first part of ``root/name`` below ``root`` ('/'-separated ``name``) that is a symbolic
    link, else None (parts that do not exist end the search)."""
    path = root
    for part in name.split("/"):
        path = path / part
        if path.is_symlink():
            return path
        if not path.exists():
            return None
    return None


def check_inside(root: Path, names: Iterable[str], what: str) -> None:
    """Before writing the files ``names`` ('/'-separated, relative to the folder ``root``; a name
    ending in '/' is a folder): raise LinkedFolderError when one of them, or a folder on the way to
    it, is a symbolic link (the write would land where the link leads), and NotAFileError when a
    folder on the way is something else, or a file name is held by something other than a regular
    file (a folder, a FIFO). Names that do not exist yet are fine. what: the command writing, for
    the message (``"mfsgen eval --out"``)."""
    for name in names:
        parts = name.rstrip("/").split("/")
        folders = len(parts) if name.endswith("/") else len(parts) - 1
        path = root
        for depth, part in enumerate(parts):
            path = path / part
            try:
                mode = os.lstat(path).st_mode
            except FileNotFoundError:
                break
            if stat.S_ISLNK(mode):
                raise LinkedFolderError(
                    f"{path} is a symbolic link (-> {os.readlink(path)}): {what} writes {name} in {root}, "
                    "never through a link; remove it or choose another folder"
                )
            wanted = stat.S_ISDIR if depth < folders else stat.S_ISREG
            if not wanted(mode):
                as_what = "a folder" if depth < folders else "a file"
                raise NotAFileError(f"{path} is {kind(mode)}: {what} writes it as {as_what} of its own; remove it")


def write_inside(root: Path, name: str, data: bytes, what: str) -> None:
    """`check_inside` ``root`` for ``name``, then write ``data`` there atomically (`atomic_write_bytes`)."""
    check_inside(root, [name], what)
    atomic_write_bytes(root / name, data)
