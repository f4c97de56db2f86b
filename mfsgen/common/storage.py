"""Files by path or URL: local folders keep plain os calls, ``s3://``, ``gs://``... go through fsspec.

A location is a string: a local path (``out/x``, ``/data``, ``file:///data``) or an fsspec URL
(``s3://bucket/out``). Local locations use the same calls as before this module existed (same bytes,
same speed); remote ones are fsspec filesystems, found with `fsspec.core.url_to_fs`.

Credentials and endpoints come from fsspec's usual configuration (``FSSPEC_S3_ENDPOINT_URL``,
``~/.config/fsspec/*.json``, the backend's own: ``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``...), and
from a `Storage`: a frozen value holding fsspec storage options by URL prefix (the longest matching
prefix wins) whose methods are the file operations (``store.read_bytes(url)``, ``store.put_bytes``,
``store.glob``...). There is no process-wide registry: whoever knows the options makes a `Storage`
and hands it on. A run makes one from its manifest's ``storage_options`` (`RunPlan.storage`); it
travels in the `RunContext` to every worker, in `OutputLayout.storage` to everything that reads or
writes the output folder, and in `StepResources.storage` to the steps (input images, the depth and
inpainting caches); `open_dataset(storage_options=...)` makes one per dataset, so two datasets of
one process keep their own. Methods of one value, rather than functions taking options, keep call
sites as short as before (``layout.storage.put_bytes(path, data)``) and make the options one
picklable object to pass down, which cannot be forgotten for one call and not another. `DEFAULT`
(no options: local paths, and URLs with fsspec's own configuration) serves callers that are local
by nature. Path arithmetic needs no options and stays module functions (`join`, `is_local`,
`local_path`, `absolute`, `relative_to`). A `Storage`'s repr names prefixes and option keys, never
their values (credentials).

`Storage.put_bytes` is atomic: locally a temporary name, fsync and rename (`atomic_write_bytes`);
on an object store a single PUT of the complete bytes (an object is never visible half-written).
Object stores have no rename, so there is no atomic *replace of a set* of objects: completion is
signalled by writing a marker object last (see docs/ARCHITECTURE.md, "Object storage and clusters").

A remote backend's own errors (botocore's ``EndpointConnectionError`` when the store is down,
credential errors...) become `StorageError` naming the URL, so that callers handle one type
(OSError) and the CLI prints one ``mfsgen: error:`` line; OSErrors (FileNotFoundError...) pass.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import posixpath
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any, TypeVar, cast

import fsspec
from fsspec.core import split_protocol, url_to_fs

from mfsgen.common.atomic import atomic_write_bytes, open_folder
from mfsgen.common.confined import NotAFileError, open_regular

_LOCAL_PROTOCOLS = (None, "file", "local")
# The largest record (JSON, YAML) a folder's reader takes: a run's summary of 600,000 inputs is a
# few MB; a sparse file of gigabytes (no disk) was read whole, twice its size in memory.
RECORD_LIMIT = 256 * 2**20
# fsspec's chaining: ``proto::...`` or ``proto://path::...`` (not an IPv6 host, ``http://[::1]/``)
_CHAINED_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*(://[^\s\[\]]*?)?::")


class StorageError(OSError):
    """A location that cannot be used at all (unknown protocol, missing fsspec backend, a store
    that cannot be reached); the message starts with the URL."""


class FileTooLargeError(ValueError):
    """A file of more bytes than its reader takes (`Storage.read_bytes`'s limit)."""


@contextlib.contextmanager
def _naming(url: str | os.PathLike[str]) -> Iterator[None]:
    """Turn a remote backend's own exception types into StorageError naming ``url``."""
    try:
        yield
    except (OSError, FileTooLargeError):
        raise
    except Exception as error:  # fsspec backends raise their own types (botocore, aiohttp, google.auth)
        if is_local(url):
            raise
        raise StorageError(f"{url}: {type(error).__name__}: {error}") from error


_F = TypeVar("_F", bound=Callable[..., Any])


def _names_url(method: _F) -> _F:
    """`_naming` around a method whose first argument after ``self`` is the location."""

    @functools.wraps(method)
    def wrapper(self: Any, url: Any, *args: Any, **kwargs: Any) -> Any:
        with _naming(url):
            return method(self, url, *args, **kwargs)

    return wrapper  # type: ignore[return-value]


def chained_url_problem(url: object) -> str | None:
    """Why mfsgen opens nothing at ``url`` when it is an fsspec chained URL (``simplecache::s3://...``,
    ``filecache::file://...``): their cache layers copy what they read into folders outside the
    output folder (the system's temporary one by default, left there by a killed run); else None."""
    if _CHAINED_URL.match(str(url)) is None:
        return None
    return (
        f"{url} is a chained fsspec URL, which mfsgen opens through none: its cache layer copies what it reads "
        "outside the output folder"
    )


def is_local(url: str | os.PathLike[str]) -> bool:
    """Whether ``url`` is a local path (plain or ``file://``)."""
    return split_protocol(str(url))[0] in _LOCAL_PROTOCOLS


def local_path(url: str | os.PathLike[str]) -> Path:
    """The local path of a local location (``file:///a/b`` -> ``/a/b``), a leading ``~`` or
    ``~user`` expanded as a shell would (YAML, ``--out=~/x`` and quoted arguments reach mfsgen
    with it: a literal ``./~`` folder is never meant)."""
    url = str(url)
    protocol, path = split_protocol(url)
    if protocol not in _LOCAL_PROTOCOLS:
        raise ValueError(f"{url} is not a local path")
    return Path(os.path.expanduser(path if protocol else url))


def join(url: str | os.PathLike[str], *parts: str) -> str:
    """``url`` with '/'-separated ``parts`` appended (a local location becomes a native path:
    ``Path`` alone would make ``file:///a`` the relative ``file:/a``)."""
    if is_local(url):
        return str(local_path(url).joinpath(*parts))
    return posixpath.join(str(url).rstrip("/"), *parts)


def absolute(url: str | os.PathLike[str]) -> str:
    """A local path made absolute (from the current folder); a URL as it is."""
    return str(local_path(url).absolute()) if is_local(url) else str(url).rstrip("/")


def relative_to(url: str | os.PathLike[str], root: str | os.PathLike[str]) -> str | None:
    """``url`` relative to ``root`` ('/'-separated) when inside it, else None."""
    url, root = str(url), str(root)
    if is_local(url) != is_local(root):
        return None
    if is_local(url):
        path, base = local_path(url), local_path(root)
        return path.relative_to(base).as_posix() if path.is_relative_to(base) else None
    root = root.rstrip("/")
    return url[len(root) + 1 :] if url.startswith(root + "/") else None


def parse_options(values: Iterable[str]) -> dict[str, Any]:
    """``KEY=VALUE`` texts (``--storage-option``) as fsspec storage options, each value read as
    YAML (``anon=true`` a bool, a number a number) with the manifests' checks (aliases, nesting,
    duplicate keys: `mfsgen.common.yamlio.load_yaml`); ValueError for a text that is not
    KEY=VALUE or not such YAML."""
    from mfsgen.common.yamlio import load_yaml

    options = {}
    for value in values:
        key, equals, text = value.partition("=")
        if not equals or not key:
            raise ValueError(f"{value!r} is not KEY=VALUE (e.g. endpoint_url=http://localhost:9000)")
        options[key] = load_yaml(text, f"--storage-option {key}")
    return options


def _to_url(template: str, fs: fsspec.AbstractFileSystem, path: str) -> str:
    # fsspec lists paths without their protocol; give them back the one the caller used.
    protocol = split_protocol(template)[0]
    return f"{protocol}://{path}" if protocol else fs.unstrip_protocol(path)


@dataclass(frozen=True, repr=False)
class Storage:
    """fsspec storage options by URL prefix, and the file operations that use them.

    prefixes: (URL prefix without a trailing '/', options) pairs; build it with :meth:`of`, which
    drops local prefixes and empty options and keeps the last options given for a prefix. A URL
    under none of the prefixes gets no options (fsspec's configuration and environment apply).
    """

    prefixes: tuple[tuple[str, Mapping[str, Any]], ...] = ()
    # a local folder (an output folder) below which writes follow no link, even one made while they
    # run (`mfsgen.common.atomic.open_folder`); `confined` sets it
    confine: str | None = None

    @classmethod
    def of(cls, pairs: Iterable[tuple[str | os.PathLike[str], Mapping[str, Any] | None]]) -> Storage:
        """The storage with fsspec ``options`` (``endpoint_url``, ``key``, ``secret``, ``anon``...)
        for every URL under each ``prefix`` of ``pairs``; empty options and local prefixes add nothing."""
        table: dict[str, dict[str, Any]] = {}
        for prefix, options in pairs:
            if options and not is_local(prefix):
                table[str(prefix).rstrip("/")] = dict(options)
        return cls(tuple(table.items()))

    def with_options(self, prefix: str | os.PathLike[str], options: Mapping[str, Any] | None) -> Storage:
        """This storage with ``options`` for URLs under ``prefix`` too (replacing that prefix's)."""
        return replace(Storage.of([*self.prefixes, (prefix, options)]), confine=self.confine)

    def confined(self, root: str | os.PathLike[str]) -> Storage:
        """This storage writing no file below the local folder ``root`` through a link (a URL: itself)."""
        return replace(self, confine=str(local_path(root).absolute())) if is_local(root) else self

    def __hash__(self) -> int:  # options are dicts: equal storages have equal prefixes
        return hash(tuple(prefix for prefix, _ in self.prefixes))

    def __repr__(self) -> str:  # option keys only: the values may be credentials
        shown = ", ".join(f"{prefix}: [{', '.join(sorted(options))}]" for prefix, options in self.prefixes)
        return f"Storage({shown})"

    def options(self, url: str | os.PathLike[str]) -> dict[str, Any]:
        """The options for ``url`` (those of the longest matching prefix), else ``{}``."""
        url = str(url)
        matches = [(prefix, options) for prefix, options in self.prefixes if url == prefix or url.startswith(prefix + "/")]
        return dict(max(matches, key=lambda match: len(match[0]))[1]) if matches else {}

    def filesystem(self, url: str | os.PathLike[str], fresh: bool = False) -> tuple[fsspec.AbstractFileSystem, str]:
        """The fsspec filesystem and the path within it for a remote ``url``.

        fresh: forget cached listings of ``url`` first (another process may have written it since).
        """
        chained = chained_url_problem(url)
        if chained is not None:
            raise StorageError(chained)
        try:
            fs, path = url_to_fs(str(url), **self.options(url))
        except (ImportError, ValueError) as error:
            protocol = split_protocol(str(url))[0]
            hint = (
                " (for s3:// install the s3 extra: pip install -e '.[s3]' in the mfsgen checkout)"
                if protocol in ("s3", "s3a")
                else ""
            )
            raise StorageError(f"{url}: cannot open this location: {error}{hint}") from error
        if fresh:
            fs.invalidate_cache(path)
        return fs, path

    @_names_url
    def open_file(self, url: str | os.PathLike[str], mode: str = "rb", **remote: Any) -> IO[Any]:
        """An open file (a context manager). Remote writes become visible when the file is closed.

        remote: options of the remote file only (``cache_type="none"``: each read is one ranged GET).
        """
        if is_local(url):
            # a FIFO or device where mfsgen reads a file would block or stream without end
            return open_regular(local_path(url)) if mode == "rb" else open(local_path(url), mode)
        fs, path = self.filesystem(url)
        return cast(IO[Any], fs.open(path, mode, **remote))

    @_names_url
    def read_bytes(self, url: str | os.PathLike[str], limit: int | None = None) -> bytes:
        """The file's bytes; with a ``limit``, FileTooLargeError for a file of more bytes (at most
        limit + 1 are read: a file of gigabytes costs no more memory than that)."""
        if limit is None and not is_local(url):
            fs, path = self.filesystem(url)
            return bytes(fs.cat_file(path))
        with self.open_file(url) as handle:
            want = -1 if limit is None else limit + 1
            if limit is not None and is_local(url):
                # read(n) reserves n bytes first: a 1 GB limit cost every 100 KB image an mmap
                want = min(want, os.fstat(handle.fileno()).st_size + 1)
            data = handle.read(want)
        if limit is not None and len(data) > limit:
            raise FileTooLargeError(f"{url} holds more than {limit} bytes")
        return bytes(data)

    def read_text(self, url: str | os.PathLike[str], limit: int = RECORD_LIMIT) -> str:
        """A record's text (an output folder's JSON and YAML), FileTooLargeError above ``limit`` bytes."""
        return self.read_bytes(url, limit).decode()

    @_names_url
    def put_bytes(self, url: str | os.PathLike[str], data: bytes) -> None:
        """Write ``data`` to ``url`` atomically: never visible incomplete under its final name.

        Local: `atomic_write_bytes` (temporary name, fsync, rename). Remote: one PUT of the whole object.
        """
        if is_local(url):
            atomic_write_bytes(local_path(url), data, None if self.confine is None else Path(self.confine))
            return
        fs, path = self.filesystem(url)
        fs.pipe_file(path, data)

    def put_file(self, local: str | os.PathLike[str], url: str | os.PathLike[str]) -> None:
        """Upload the complete local file ``local`` to the remote ``url``. S3 makes the object visible
        only when the upload (single or multipart) completes, so readers never see part of it."""
        with _naming(url):
            fs, path = self.filesystem(url)
            fs.put_file(str(local), path)

    @_names_url
    def exists(self, url: str | os.PathLike[str]) -> bool:
        if is_local(url):
            return local_path(url).exists()
        fs, path = self.filesystem(url, fresh=True)
        return bool(fs.exists(path))

    @_names_url
    def is_file(self, url: str | os.PathLike[str]) -> bool:
        if is_local(url):
            return local_path(url).is_file()
        fs, path = self.filesystem(url, fresh=True)
        return bool(fs.isfile(path))

    @_names_url
    def is_dir(self, url: str | os.PathLike[str]) -> bool:
        if is_local(url):
            return local_path(url).is_dir()
        fs, path = self.filesystem(url, fresh=True)
        return bool(fs.isdir(path))

    @_names_url
    def size(self, url: str | os.PathLike[str]) -> int:
        """Size in bytes; raises FileNotFoundError when absent."""
        if is_local(url):
            return local_path(url).stat().st_size
        fs, path = self.filesystem(url, fresh=True)
        return int(fs.size(path))

    @_names_url
    def glob(self, url: str | os.PathLike[str], pattern: str) -> list[str]:
        """Sorted locations under ``url`` matching the relative glob ``pattern`` (``**`` recurses)."""
        if is_local(url):
            return sorted(str(p) for p in local_path(url).glob(pattern))
        fs, path = self.filesystem(url, fresh=True)
        return sorted(_to_url(str(url), fs, p) for p in fs.glob(posixpath.join(path.rstrip("/"), pattern)))

    @_names_url
    def list_files(self, url: str | os.PathLike[str]) -> list[str]:
        """Every file under the folder ``url``, recursively, sorted."""
        if is_local(url):
            return sorted(str(p) for p in local_path(url).rglob("*") if p.is_file())
        fs, path = self.filesystem(url, fresh=True)
        return sorted(_to_url(str(url), fs, p) for p in fs.find(path))

    @_names_url
    def list_dir(self, url: str | os.PathLike[str]) -> list[str]:
        """The entries directly under the folder ``url`` (files and folders), sorted; [] when absent."""
        if is_local(url):
            folder = local_path(url)
            return sorted(str(p) for p in folder.iterdir()) if folder.is_dir() else []
        fs, path = self.filesystem(url)
        try:
            entries = fs.ls(path, detail=False, refresh=True)
        except FileNotFoundError:
            return []
        return sorted(_to_url(str(url), fs, p) for p in entries if p.rstrip("/") != path.rstrip("/"))

    def makedirs(self, url: str | os.PathLike[str]) -> None:
        """Create a local folder and its parents; nothing to do on object stores (no folders).
        OSError naming what is in the way: a file (or a FIFO) at the name, or a place where no
        folder can be made (``/proc/x``; the system's bare "File exists" or "No such file" said neither)."""
        if not is_local(url):
            return
        folder = local_path(url)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise NotADirectoryError(errno.ENOTDIR, "a file is there, not a folder", str(folder)) from None
        except NotADirectoryError:  # a file on its way: "Not a directory" says it
            raise
        except OSError as error:
            raise OSError(error.errno, f"cannot make this folder ({error.strerror})", str(folder)) from None

    @_names_url
    def remove(self, url: str | os.PathLike[str]) -> None:
        """Delete a file (a link itself, not what it leads to); nothing when absent. A local folder
        at the name is refused (NotAFileError), never emptied, and an object store's objects below
        the name stay: what is there is not the file mfsgen wrote."""
        if is_local(url):
            local = local_path(url)
            if local.is_dir() and not local.is_symlink():
                raise NotAFileError(f"{local} is a folder, not a file: mfsgen deletes only the file it wrote there; remove it")
            if self.confine is None or not local.parent.exists():
                local.unlink(missing_ok=True)
                return
            folder = open_folder(local.parent, Path(self.confine))  # no link below the output followed, as a write
            try:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(local.name, dir_fd=folder)
            finally:
                os.close(folder)
            return
        fs, path = self.filesystem(url)
        with contextlib.suppress(FileNotFoundError):
            fs.rm(path)


# No options: local paths, and URLs with fsspec's own configuration (immutable, shared).
DEFAULT = Storage()
