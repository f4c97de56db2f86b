"""Sample encoding and the atomic WebDataset shard writer.

A sample is a group of consecutive tar members sharing a key (``000000042.left.png`` → key
``000000042``, field ``left.png``). Shards are written under a temporary name and renamed only when
complete, so a killed run never leaves a truncated tar under a final name. A shard on object storage
is written to a local temporary file and uploaded once complete (one object, visible only whole);
that file's name records the host and process that made it, so that the next writer on the machine
removes those of dead processes (a killed worker cannot remove its own).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import socket
import tarfile
import tempfile
import types
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mfsgen.common import storage
from mfsgen.common.atomic import create_new_in, open_folder, temporary_path
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.shards.layout import check_key

# tarfile copies a member in chunks of 16 KiB by default: one write per member instead saves a
# third of the write stage (0.5 ms per 640x480 sample).
_COPY_BUFFER = 1 << 24
# Linux and the BSDs; not macOS or Windows (there the fsync at close writes the whole shard).
_ADVISE = getattr(os, "posix_fadvise", None)
# Writeback starts each time this much more has been added (about 6 samples at 640x480).
WRITEBACK_BYTES = 8 << 20
# Local temporaries of remote shards: mfsgen-shard-<host>-<pid>-<random>.tar in the system's
# temporary folder (the host: a temporary folder may be shared by machines or containers).
_REMOTE_TMP_PREFIX = "mfsgen-shard-"
_REMOTE_TMP = re.compile(rf"{_REMOTE_TMP_PREFIX}(?P<host>.+)-(?P<pid>[0-9]+)-[^-]+\.tar")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9.]", "_", socket.gethostname()) or "host"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def remove_stale_remote_temporaries(folder: str | os.PathLike[str] | None = None) -> list[Path]:
    """Remove the local temporaries of remote shards that processes of this host which no longer
    run left in ``folder`` (default: the system's temporary folder); returns them. A live
    process's, another host's and anything not named by `ShardWriter` are left alone."""
    removed = []
    host = _host()
    for path in Path(folder or tempfile.gettempdir()).glob(f"{_REMOTE_TMP_PREFIX}*.tar"):
        match = _REMOTE_TMP.fullmatch(path.name)
        if match is None or match["host"] != host or _alive(int(match["pid"])):
            continue
        with contextlib.suppress(OSError):  # another process removed it first, or not ours to remove
            path.unlink()
            removed.append(path)
    return removed


_swept: set[int] = set()  # processes (pids: a fork has its own) that removed stale temporaries


@dataclass(frozen=True)
class MemberLocation:
    """Where a member's data lies in its tar: one seek to `offset`, one read of `size` bytes."""

    offset: int
    size: int
    sha256: str


class ShardWriter:
    """Writes one USTAR tar shard atomically.

    Use as a context manager: members go to a temporary file that is renamed to `path` (a local
    path or a URL) when the block ends without an exception, and deleted otherwise. For a remote
    `path` the temporary file is local (the system's temporary folder) and is uploaded on close,
    with ``store``'s options (the run's `mfsgen.common.storage.Storage`).
    """

    def __init__(self, path: str | os.PathLike[str], store: Storage = DEFAULT) -> None:
        self.path = str(path)
        self.store = store
        self._folder: int | None = None  # a local shard's folder (`open_folder`): created and renamed in it
        if storage.is_local(self.path):
            local = storage.local_path(self.path)
            self._folder = open_folder(local.parent, None if store.confine is None else Path(store.confine))
            self._tmp = temporary_path(local)
            try:
                self._file = create_new_in(self._folder, self._tmp.name)  # never through a link at the temporary's name
            except OSError:
                self._close_folder()
                raise
        else:
            if os.getpid() not in _swept:
                _swept.add(os.getpid())
                remove_stale_remote_temporaries()
            descriptor, name = tempfile.mkstemp(prefix=f"{_REMOTE_TMP_PREFIX}{_host()}-{os.getpid()}-", suffix=".tar")
            self._tmp, self._file = Path(name), os.fdopen(descriptor, "wb")
        # open for the writer's lifetime: closed by close() or abort()
        self._tar = tarfile.TarFile(fileobj=self._file, mode="w", format=tarfile.USTAR_FORMAT, copybufsize=_COPY_BUFFER)
        self.count = 0
        self._unwritten = 0  # bytes added since writeback last started

    def add(self, key: str, members: Mapping[str, bytes]) -> dict[str, MemberLocation]:
        """Append one sample; returns each field's location for the index."""
        check_key(key)
        locations = {}
        for field, data in members.items():
            info = tarfile.TarInfo(f"{key}.{field}")
            info.size = len(data)
            info.mode = 0o644
            # mtime 0 and fixed ownership keep shards byte-identical across runs
            info.mtime = 0
            header_offset = self._tar.offset
            self._tar.addfile(info, io.BytesIO(data))
            data_offset = header_offset + tarfile.BLOCKSIZE  # USTAR: one header block for names <= 100
            locations[field] = MemberLocation(data_offset, len(data), hashlib.sha256(data).hexdigest())
        self.count += 1
        self._unwritten += sum(len(data) for data in members.values())
        if self._unwritten >= WRITEBACK_BYTES:
            self._start_writeback()
        return locations

    def _start_writeback(self) -> None:
        """Start writing what the tar has so far to disk, in the background: POSIX_FADV_DONTNEED
        starts the writeback of dirty pages (and drops clean ones, which this process never reads).
        The fsync at close then waits for the last few MiB, not the whole shard (12 ms of a
        32-sample shard here, 4 % of a run's wall time), and a long run does not fill the page
        cache with output it does not read."""
        self._unwritten = 0
        if _ADVISE is not None:
            self._file.flush()  # a full disk raises here, as any write would
            with contextlib.suppress(OSError):  # a file system without it: only the fsync at close writes
                _ADVISE(self._file.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)

    def close(self) -> None:
        try:
            self._tar.close()  # the end-of-archive blocks; the file stays open (tarfile did not open it)
            with self._file:
                self._file.flush()
                if storage.is_local(self.path):
                    os.fsync(self._file.fileno())
            if not storage.is_local(self.path):
                try:
                    self.store.put_file(self._tmp, self.path)
                finally:
                    self._remove_temporary()
                return
            assert self._folder is not None
            final = storage.local_path(self.path).name
            os.replace(self._tmp.name, final, src_dir_fd=self._folder, dst_dir_fd=self._folder)
            self._close_folder()
        except OSError as error:
            with contextlib.suppress(OSError):
                self._file.close()
            self._remove_temporary()
            raise self._naming_path(error) from error

    def abort(self) -> None:
        with contextlib.suppress(OSError):  # a full disk: the temporary goes anyway
            self._tar.close()
        with contextlib.suppress(OSError):
            self._file.close()
        self._remove_temporary()

    def _remove_temporary(self) -> None:
        if self._folder is None:
            self._tmp.unlink(missing_ok=True)
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self._tmp.name, dir_fd=self._folder)
        self._close_folder()

    def _close_folder(self) -> None:
        if self._folder is not None:
            os.close(self._folder)
            self._folder = None

    def _naming_path(self, error: OSError) -> OSError:
        # tarfile's write errors (a full disk) name no file
        return OSError(error.errno, error.strerror or str(error), str(self.path))

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: types.TracebackType | None) -> None:
        if exc_type is None:
            self.close()
            return
        self.abort()
        if isinstance(exc, OSError) and exc.filename is None:
            raise self._naming_path(exc) from exc
