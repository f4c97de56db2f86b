"""Reading a sample's members where its index row says: one seek and one read each, SHA-256 checked.

Every reader of an output folder goes through `MemberReader.read_member`: the numpy reader
(`mfsgen.loaders.reader`), ``mfsgen verify``, a retried shard's copying of its good samples and
curation's. A member is read through the folder's `mfsgen.common.storage.Storage` (a local path
or a URL: one ranged GET), from the tar its row names, and must have the size and SHA-256 the row
records.
"""

from __future__ import annotations

import hashlib
import os
import types
from collections.abc import Mapping, Sequence
from typing import IO, Any

import numpy as np

from mfsgen.common import storage
from mfsgen.common.codecs import stated_sizes
from mfsgen.common.confined import linked_part
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.shards.layout import UnsafePathError, check_tar_name
from mfsgen.shards.members import all_fields, decode_member, field_column, member


class SampleReadError(ValueError):
    """A sample that cannot be read. key, field (member; None for the whole sample), tar (path),
    offset (of the member's data in the tar; None when unknown) say where; problem says what."""

    def __init__(self, key: str, field: str | None, tar: str | None, offset: int | None, problem: str) -> None:
        if field is not None:
            at = f" at offset {offset}" if offset is not None else ""
            super().__init__(f"sample {key}: member {key}.{field} in {tar}{at}: {problem}")
        elif tar is not None:
            super().__init__(f"sample {key}: tar {tar}: {problem}")
        else:
            super().__init__(f"sample {key} {problem}")
        self.key, self.field, self.tar, self.offset, self.problem = key, field, tar, offset, problem

    def __reduce__(self) -> tuple[type[SampleReadError], tuple[str, str | None, str | None, int | None, str]]:
        # BaseException pickles `args` (the one message), which this __init__ cannot take back: a
        # worker pool (loky, multiprocessing, Ray) would fail to unpickle the error it sends.
        return type(self), (self.key, self.field, self.tar, self.offset, self.problem)


class MemberChecksumError(SampleReadError):
    """A member's bytes do not match the SHA-256 its index row records."""


def member_bound(row: Mapping[str, Any], field: str) -> int | None:
    """The most bytes member ``field`` of the row's sample can have (`Member.bound`; None: the
    row has no grid)."""
    height, width = row.get("height"), row.get("width")
    if not (isinstance(height, int) and isinstance(width, int) and height > 0 and width > 0):
        return None
    return member(field).bound(height, width)


def row_fields(row: Mapping[str, Any]) -> tuple[str, ...]:
    """The members an index row locates (the standard ones, and the optional ones its run wrote)."""
    return tuple(field for field in all_fields() if row.get(f"{field_column(field)}_offset") is not None)


class MemberReader:
    """Reads members of the output folder ``root`` by their index rows, keeping the last tar open.

    verify: check each member's SHA-256 against its row (`MemberChecksumError`). sequential: read
    a remote tar ahead (iterating a shard) rather than one ranged GET per member (random access).
    Use as a context manager, or call `close`.
    """

    def __init__(self, root: str, store: Storage = DEFAULT, *, verify: bool = True, sequential: bool = False) -> None:
        self.root, self.store, self.verify = str(root), store, verify
        self._remote: dict[str, Any] = {} if sequential else {"cache_type": "none"}
        self._handle: IO[bytes] | None = None
        self._tar: str | None = None
        self._tar_size = 0

    def tar_path(self, row: Mapping[str, Any]) -> str:
        """The path of the row's tar; SampleReadError for a failed row, a tar name that would
        leave the folder (an index row never decides where mfsgen reads) or a tar that is, or lies
        through, a symbolic link (its bytes would be another folder's)."""
        tar = row.get("tar")
        if tar is None:
            raise SampleReadError(row["key"], None, None, None, f"failed ({row.get('error')}); it has no members to read")
        try:
            check_tar_name(tar)
        except UnsafePathError as error:
            raise SampleReadError(row["key"], None, None, None, str(error)) from error
        path = storage.join(self.root, *tar.split("/"))
        if storage.is_local(self.root) and (link := linked_part(storage.local_path(self.root), tar)) is not None:
            why = f"is read through the symbolic link {link} (-> {os.readlink(link)}): mfsgen reads only the output's own files"
            raise SampleReadError(row["key"], None, path, None, why)
        return path

    def _file(self, row: Mapping[str, Any]) -> tuple[IO[bytes], str]:
        path = self.tar_path(row)
        if self._handle is None or path != self._tar:
            self.close()
            try:
                self._handle = self.store.open_file(path, "rb", **self._remote)
            except OSError as error:
                raise SampleReadError(row["key"], None, path, None, f"cannot be opened: {error.strerror or error}") from error
            self._tar, self._tar_size = path, self._handle.seek(0, os.SEEK_END)
        return self._handle, path

    def read_member(self, row: Mapping[str, Any], field: str) -> bytes:
        """The bytes of member ``field`` of the sample of index row ``row`` (SampleReadError if
        they cannot be read whole, MemberChecksumError if they are not those the row records)."""
        prefix = field_column(field)
        offset, size = row.get(f"{prefix}_offset"), row.get(f"{prefix}_size")
        handle, path = self._file(row)
        key = row["key"]
        if offset is None or size is None:
            raise SampleReadError(key, field, path, None, "no location in its index row")
        if offset < 0 or size < 0:
            raise SampleReadError(key, field, path, offset, f"offset {offset} and size {size} in its index row are no location")
        bound = member_bound(row, field)
        if bound is not None and size > bound:
            problem = f"{size} bytes in its index row, more than a {row['width']}x{row['height']} sample's member can be"
            raise SampleReadError(key, field, path, offset, problem)
        try:
            handle.seek(offset)
            # read(size) reserves size bytes up front: never more than the tar holds past offset
            data = handle.read(min(size, max(self._tar_size - offset, 0)))
        except OSError as error:
            raise SampleReadError(key, field, path, offset, f"cannot be read: {error}") from error
        if len(data) != size:
            raise SampleReadError(key, field, path, offset, f"truncated: needs {size} bytes, got {len(data)}")
        if self.verify:
            expected, actual = row.get(f"{prefix}_sha256"), hashlib.sha256(data).hexdigest()
            if actual != expected:
                raise MemberChecksumError(key, field, path, offset, f"SHA-256 {actual}, but the index records {expected}")
        kind, sizes = stated_sizes(data)
        grid = (row.get("height"), row.get("width"))
        other = [size for size in sizes if size != grid]
        if other:  # before anything decodes it: a 1 MB PNG may state 20000 x 20000
            raise SampleReadError(
                key, field, path, offset, f"{kind} of {other[0][1]}x{other[0][0]}, but the index records {grid[1]}x{grid[0]}"
            )
        return data

    def read_value(self, row: Mapping[str, Any], field: str) -> Any:
        """Member ``field`` decoded (`Member.decode`), checked to lie on the row's (H, W) grid and,
        for the json, to be this sample's (even unverified); SampleReadError otherwise."""
        data, key = self.read_member(row, field), row["key"]
        where = (field, self.tar_path(row), row[f"{field_column(field)}_offset"])
        grid = (row["height"], row["width"])
        try:
            value = decode_member(field, data)
        except (ValueError, OSError) as error:  # json.JSONDecodeError and UnicodeDecodeError too
            raise SampleReadError(key, *where, f"cannot be decoded: {error}") from error
        if isinstance(value, np.ndarray) and value.shape[:2] != grid:
            raise SampleReadError(key, *where, f"shape {value.shape}, but the index records {grid} (H, W)")
        if field == "json" and value.get("key", key) != key:
            raise SampleReadError(key, *where, f"provenance of sample {value.get('key')!r}")
        return value

    def read_members(self, row: Mapping[str, Any], fields: Sequence[str] | None = None) -> dict[str, bytes]:
        """Members ``fields`` of the row's sample by field (default: every one it locates)."""
        return {field: self.read_member(row, field) for field in (row_fields(row) if fields is None else fields)}

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
        self._handle, self._tar = None, None

    def __enter__(self) -> MemberReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: types.TracebackType | None) -> None:
        self.close()
