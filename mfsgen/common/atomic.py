"""Creating files without following links: atomic writes, and the files kept in place.

Every file mfsgen creates goes through this module (a model download goes through pooch, whose
temporary file Python's `tempfile` opens the same way before its rename). A new file is opened
with ``O_CREAT | O_EXCL | O_NOFOLLOW`` under a temporary name (`temporary_path`), written, fsynced
and renamed over its final name: a symbolic or hard link already at either name is replaced as a
directory entry, never written through, so a link planted in a folder mfsgen writes
(``OUT/index.parquet -> ~/.bashrc``) cannot make it change the file the link leads to. The one
file opened in place (the output's lock) is opened with ``O_NOFOLLOW`` and without ``O_TRUNC``,
and refused when it is not a regular file of its own (`open_in_place`). Below an output folder
(`open_folder`'s ``inside``) the folders on a file's way are opened one by one without following a
link, and the file is created and renamed through the last one's descriptor: a folder swapped for
a link while a command runs is never written through.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import stat
from pathlib import Path
from typing import BinaryIO

# New files get the mode open(path, "w") gives them (0o666 less the umask).
_MODE = 0o666
_NEW = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


class LinkedFileError(OSError):
    """A file mfsgen would open in place that is a symbolic link, has other hard links, or is not
    a regular file; the message names it and says why."""


def temporary_path(path: Path) -> Path:
    """A same-folder temporary name for `path`, unique per process, hidden from globbing loaders."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


_TEMPORARY = re.compile(r"\.(?P<name>[^/]+)\.tmp-[0-9]+")


def temporary_of(name: str) -> str | None:
    """The name of the file whose temporary (`temporary_path`: ``.NAME.tmp-PID``) the file name
    ``name`` is, or None when it is not one."""
    temporary = _TEMPORARY.fullmatch(name)
    return None if temporary is None else temporary["name"]


def open_in_place(path: Path, flags: int, what: str) -> int:
    """A descriptor of the file `path` opened with `flags` (plus ``O_CREAT``; pass no ``O_TRUNC``)
    without following a link; LinkedFileError when it is a symbolic link, has other hard links
    (writing it would change another name's file) or is not a regular file. what: what the file
    is, for the message (``"the output's lock"``)."""
    try:
        descriptor = os.open(path, flags | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK, _MODE)
    except OSError as error:
        if os.path.islink(path):
            raise LinkedFileError(f"{what} {path} is a symbolic link: mfsgen never writes through one; remove it") from error
        if os.path.isdir(path):
            raise LinkedFileError(f"{what} {path} is a folder: mfsgen writes it as a file of its own; remove it") from error
        raise  # permissions, a full disk: the OSError names the file
    info = os.fstat(descriptor)
    if not stat.S_ISREG(info.st_mode):
        why = "is not a regular file"
    elif info.st_nlink > 1:
        why = f"has {info.st_nlink} hard links"
    else:
        return descriptor
    os.close(descriptor)
    raise LinkedFileError(f"{what} {path} {why}: mfsgen opens it for writing, so it must be a file of its own; remove it")


_FOLDER = os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC


def open_folder(folder: Path, inside: Path | None = None) -> int:
    """A descriptor of ``folder``, made with its parents where missing. With ``inside`` (a folder
    above it: an output folder), every folder below ``inside`` on the way is opened from the one
    before without following a link (``O_NOFOLLOW``), so that a folder swapped for a link while a
    command runs (``OUT/shards -> elsewhere``) is refused (LinkedFileError), never written into:
    what is then created and renamed through the descriptor stays in the folder it names, whatever
    is swapped later. ``inside`` itself may be a link (the user's own choice of place)."""
    if inside is None or not _below(folder, inside):
        folder.mkdir(parents=True, exist_ok=True)
        return os.open(folder, _FOLDER)
    inside.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(inside, _FOLDER)
    for part in Path(os.path.abspath(folder)).relative_to(os.path.abspath(inside)).parts:
        try:
            try:
                child = os.open(part, _FOLDER | os.O_NOFOLLOW, dir_fd=descriptor)
            except FileNotFoundError:
                with contextlib.suppress(FileExistsError):  # another worker made it meanwhile
                    os.mkdir(part, dir_fd=descriptor)
                child = os.open(part, _FOLDER | os.O_NOFOLLOW, dir_fd=descriptor)
        except OSError as error:
            if error.errno not in (errno.ELOOP, errno.ENOTDIR):  # permissions, a full disk: as they are
                raise
            raise LinkedFileError(
                f"{folder}: {part} is not a folder of {inside} but a symbolic link or a file: mfsgen never writes through one"
            ) from error
        finally:
            os.close(descriptor)
        descriptor = child
    return descriptor


def _below(path: Path, root: Path) -> bool:
    return Path(os.path.abspath(path)).is_relative_to(os.path.abspath(root))


def create_new_in(folder: int, name: str) -> BinaryIO:
    """A new, empty file ``name`` in the folder of descriptor ``folder`` (`open_folder`), opened for
    writing (binary), never an existing file and never through a link (``O_EXCL | O_NOFOLLOW``).
    Whatever has the name already (a temporary of a killed process that had this pid, a planted
    link) is unlinked first: unlinking removes the name, never what a link leads to."""
    try:
        descriptor = os.open(name, _NEW, _MODE, dir_fd=folder)
    except FileExistsError:
        os.unlink(name, dir_fd=folder)
        descriptor = os.open(name, _NEW, _MODE, dir_fd=folder)
    return os.fdopen(descriptor, "wb")


def atomic_write_bytes(path: Path, data: bytes, inside: Path | None = None) -> None:
    """Write `data` to `path` via a new temporary file (`create_new_in`) and an atomic rename, both in
    the folder `open_folder` opened (with ``inside``: no link below it followed, even one made
    while this writes).

    On failure (a full disk) the temporary is removed and the OSError names `path`.
    """
    folder = open_folder(path.parent, inside)
    tmp = temporary_path(path).name
    try:
        with create_new_in(folder, tmp) as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path.name, src_dir_fd=folder, dst_dir_fd=folder)
    except OSError as error:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp, dir_fd=folder)
        raise OSError(error.errno, error.strerror or str(error), str(path)) from error
    finally:
        os.close(folder)
