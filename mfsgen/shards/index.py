"""The parquet index: one row per input image, failures included.

Each shard gets ``shards/NNNNNN.parquet`` with its rows; ``index.parquet`` is their concatenation
sorted by input position. Member offsets let a reader fetch one member with a single seek and read.
Every parquet file mfsgen writes carries the SHA-256 of its rows (`rows_digest`) in its key-value
metadata, so a flipped bit that still decodes (a sample's ``scale``, a ``seed``) is found by
`digest_problem`, not merged or trusted.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset
import pyarrow.parquet as pq

from mfsgen.common import storage
from mfsgen.common.jsonio import load_json
from mfsgen.common.parquet_size import check_decoded_size, sparse_file_footer
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import MEMBERS, VIEW_STAT_COLUMNS, Member, field_column, registered_members
from mfsgen.shards.writer import MemberLocation
from mfsgen.synthesis.result import FILL_TEXT_KEYS, METRIC_STAT_KEYS, METRIC_TEXT_KEYS, STATS_COLUMNS

# The per-sample summary of conf.png (depth.flip_consistency; null without it): its mean and its
# CONFIDENCE_QUANTILE quantile, a sample's worst tenth.
CONFIDENCE_QUANTILE = 0.1
CONFIDENCE_COLUMNS = ("conf_mean", "conf_p10")
# `mfsgen curate`'s scores (null until it ran): curate_<metric>, curate_invalid (% of the sample's
# valid pixels without a finite prediction), curate_round, the round that last made the sample (0:
# the run's own), and curate_keep (a valid score within the curation's bound). Metrics as
# `mfsgen eval` computes them (mfsgen.shards.curation).
CURATE_PREFIX = "curate_"
CURATE_METRICS = ("bad1", "bad2", "bad4", "epe")


def _location_columns(members: Iterable[Member]) -> list[tuple[str, pa.DataType]]:
    """``{column}_offset``, ``_size`` and ``_sha256`` of each member."""
    parts = (("offset", pa.int64()), ("size", pa.int64()), ("sha256", pa.string()))
    return [(f"{m.column}_{part}", kind) for m in members for part, kind in parts]


# The index of mfsgen's own members; `schema` adds the columns of members registered by the user's modules.
SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("key", pa.string()),
        ("shard", pa.int32()),
        ("tar", pa.string()),
        ("status", pa.string()),
        ("error", pa.string()),
        ("error_code", pa.string()),
        ("source", pa.string()),
        ("root", pa.string()),
        ("dataset", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("orig_width", pa.int32()),
        ("orig_height", pa.int32()),
        *_location_columns(MEMBERS),
        ("seed", pa.int64()),
        *[(name, pa.float32()) for name in STATS_COLUMNS],
        ("all_flying", pa.bool_()),
        *[(name, pa.string()) for name in FILL_TEXT_KEYS],
        *[(name, pa.float32()) for name in METRIC_STAT_KEYS],
        *[(name, pa.string()) for name in METRIC_TEXT_KEYS],
        ("background", pa.string()),
        ("model", pa.string()),
        ("model_sha256", pa.string()),
        ("inference_size", pa.string()),
        ("depth_cache", pa.string()),
        ("name", pa.string()),
        ("method", pa.string()),
        *[(name, pa.float32()) for name in VIEW_STAT_COLUMNS],  # null for the slots a sample has no view in
        *[(name, pa.float32()) for name in CONFIDENCE_COLUMNS],
        *[(f"{CURATE_PREFIX}{metric}", pa.float64()) for metric in CURATE_METRICS],  # as `mfsgen eval` reports them
        ("curate_round", pa.int32()),
        ("curate_invalid", pa.float64()),
        ("curate_keep", pa.bool_()),
    ]
)


# `SCHEMA`'s column names as a set: `SCHEMA.names` builds a new list at every call, and a test
# of each of a table's ~140 columns against it cost 1.2 ms per file read (thousands of shards).
SCHEMA_NAMES = frozenset(SCHEMA.names)


def schema() -> pa.Schema:
    """The index schema of this process: `SCHEMA`, then the location columns of every member
    `mfsgen.shards.members.register_member` added (an output of mfsgen's own members has none)."""
    added = registered_members()
    return pa.schema([*SCHEMA, *_location_columns(added)]) if added else SCHEMA


STATUS_OK = "ok"
STATUS_FAILED = "failed"


def member_columns(locations: Mapping[str, MemberLocation]) -> dict[str, Any]:
    """Index columns for a sample's member locations (`ShardWriter.add`'s result)."""
    columns: dict[str, Any] = {}
    for field, location in locations.items():
        prefix = field_column(field)
        columns[f"{prefix}_offset"] = location.offset
        columns[f"{prefix}_size"] = location.size
        columns[f"{prefix}_sha256"] = location.sha256
    return columns


def confidence_columns(confidence: np.ndarray | None) -> dict[str, float | None]:
    """The index columns of a sample's depth confidence, (H, W) float32 in [0, 1] (None: nulls)."""
    if confidence is None:
        return dict.fromkeys(CONFIDENCE_COLUMNS)
    values = np.asarray(confidence, np.float64)
    return {"conf_mean": float(values.mean()), "conf_p10": float(np.quantile(values, CONFIDENCE_QUANTILE))}


def rows_to_table(rows: Iterable[Mapping[str, Any]]) -> pa.Table:
    """Build a table in `schema()` from row dicts; missing columns are null, unknown ones an error."""
    rows, target = list(rows), schema()
    names = set(target.names)
    for row in rows:
        unknown = set(row) - names
        if unknown:
            raise ValueError(f"index row has unknown columns: {sorted(unknown)}")
    columns = {name: [row.get(name) for row in rows] for name in target.names}
    return pa.table(columns, schema=target)


# The merged index and the input list: zstd, the smallest. A shard's own index (tens of rows,
# read once by the merge): snappy, because zstd's set-up for each of its ~50 columns costs 4 ms a
# shard there (5.4 ms against 1.6 for 32 rows), a tenth of the time a shard spends outside its stages.
INDEX_COMPRESSION = "zstd"
SHARD_INDEX_COMPRESSION = "snappy"


# The key-value metadata entry holding `rows_digest` of a parquet file's rows.
ROWS_DIGEST_KEY = b"mfsgen.rows_sha256"
# Set by `read_parquet` (never written): the columns of the schema asked for that the file lacks,
# read as nulls. A file written before a column joined `SCHEMA` keeps the digest of its own rows.
_ABSENT_KEY = b"mfsgen.absent_columns"


# Rows per batch of pyarrow's dataset scan (`pyarrow.dataset.Scanner`'s documented default
# batch_size), hence per chunk of a table `pq.read_table` reads: a file of one row group of at most
# this many rows reads as one chunk, as `pq.ParquetFile.read` reads it.
SCAN_BATCH_ROWS = 131_072


# Variable-length types: the width of their offsets. Every other column must be fixed-width.
_OFFSET_WIDTH = {pa.string(): np.int32, pa.binary(): np.int32, pa.large_string(): np.int64, pa.large_binary(): np.int64}


def _bits(buffer: pa.Buffer, offset: int, length: int) -> np.ndarray:
    """(length,) bool of an Arrow bitmap (validity, or a boolean column's values)."""
    return np.unpackbits(np.frombuffer(buffer, np.uint8), bitorder="little")[offset : offset + length].astype(bool)


def _column_parts(chunk: pa.Array) -> tuple[bytes, bytes, bytes]:
    """(validity, values, text) of one chunk, canonical: one byte per row for validity; nulls as
    0 or empty, numbers little-endian; text as each row's length (int64) and the bytes joined.

    Read from the Arrow buffers with numpy rather than compute kernels: a shard index has ~60
    columns of ~32 rows, where a kernel call per column would cost more than the hashing."""
    n, buffers, kind = len(chunk), chunk.buffers(), chunk.type
    if pa.types.is_null(kind):  # every row null, no buffers
        return bytes(n), b"", b""
    valid = None if chunk.null_count == 0 else _bits(buffers[0], chunk.offset, n)
    validity = b"\1" * n if valid is None else valid.tobytes()
    width = _OFFSET_WIDTH.get(kind)
    if not (width or pa.types.is_boolean(kind) or pa.types.is_integer(kind) or pa.types.is_floating(kind)):
        raise TypeError(f"rows_digest: no canonical form for a column of type {kind}")
    if chunk.null_count == n:  # its value buffers may be absent: the canonical nulls directly
        return validity, bytes(n * (8 if width else 1 if pa.types.is_boolean(kind) else kind.bit_width // 8)), b""
    if width is not None:
        offsets = np.frombuffer(buffers[1], width)[chunk.offset : chunk.offset + n + 1]
        lengths = np.diff(offsets)
        if valid is not None and lengths[~valid].any():  # a null slot holding bytes (Arrow allows it)
            return validity, *_column_parts(pc.fill_null(chunk, pa.scalar(b"", kind)))[1:]
        data = buffers[2]  # may be absent when every text is empty
        text = b"" if data is None else data.slice(int(offsets[0]), int(offsets[-1] - offsets[0])).to_pybytes()
        return validity, lengths.astype("<i8").tobytes(), text
    if pa.types.is_boolean(kind):
        values = _bits(buffers[1], chunk.offset, n)
    else:
        values = np.frombuffer(buffers[1], kind.to_pandas_dtype())[chunk.offset : chunk.offset + n]
    if valid is not None:
        values = np.where(valid, values, values.dtype.type(0))  # null slots hold undefined bytes
    return validity, values.astype(values.dtype.newbyteorder("<"), copy=False).tobytes(), b""


def rows_digest(table: pa.Table) -> str:
    """SHA-256 of a table's rows: column names and types in order, then per column its validity,
    values and text (`_column_parts`), each length-prefixed. Independent of chunking and of the
    file's encoding, so the same rows give the same digest (and the same parquet bytes) whatever
    wrote them."""
    digest = hashlib.sha256(f"mfsgen-rows-1 {table.num_rows}\n".encode())
    for field, column in zip(table.schema, table.columns, strict=True):
        parts = [_column_parts(chunk) for chunk in column.chunks]
        digest.update(f"{field.name}:{field.type}:".encode())
        for i in range(3):
            joined = b"".join(part[i] for part in parts)
            digest.update(len(joined).to_bytes(8, "little") + joined)
    return digest.hexdigest()


def digest_problem(table: pa.Table) -> str | None:
    """Why a table read by `read_parquet` cannot be trusted (no digest, or rows that do not match
    it), or None."""
    metadata = table.schema.metadata or {}
    recorded = metadata.get(ROWS_DIGEST_KEY)
    if recorded is None:
        return "it records no digest of its rows"
    absent = load_json(metadata.get(_ABSENT_KEY, b"[]"))
    actual = rows_digest(table.drop_columns(absent) if absent else table)
    if recorded.decode() != actual:
        return f"its rows have SHA-256 {actual[:16]}..., it records {recorded.decode()[:16]}... (changed after it was written)"
    return None


def write_table(table: pa.Table, path: str, compression: str = INDEX_COMPRESSION, *, store: Storage = DEFAULT) -> None:
    """Write a parquet file atomically (`mfsgen.common.storage.Storage.put_bytes`: local path or
    URL, with ``store``'s options), with the digest of its rows (`rows_digest`) in its metadata."""
    buffer = io.BytesIO()
    kept = {key: value for key, value in (table.schema.metadata or {}).items() if key != _ABSENT_KEY}
    stamped = table.replace_schema_metadata({**kept, ROWS_DIGEST_KEY: rows_digest(table).encode()})
    pq.write_table(stamped, buffer, compression=compression)
    store.put_bytes(path, buffer.getvalue())


def read_table(path: str | os.PathLike[str], *, store: Storage = DEFAULT) -> pa.Table:
    """A parquet file in `SCHEMA` (local path or URL), with the location columns of the registered
    members it has and its recorded digest (`digest_problem`). ValueError for location columns of
    a member this process does not know (the module that registers it is not imported)."""
    table = read_parquet(path, store=store)
    added = {m.column: m for m in registered_members()}
    extra = [name for name in table.column_names if name not in SCHEMA_NAMES]
    unknown = sorted({name.rsplit("_", 1)[0] for name in extra} - set(added))
    if unknown:
        raise ValueError(
            f"{path} has the columns of members {', '.join(unknown)}, which no module of this process registered: "
            "import the module that defines them (mfsgen.shards.members.register_member) before reading it "
            "(a command: `mfsgen --import MODULE verify ...`)"
        )
    present = [m for m in added.values() if f"{m.column}_offset" in extra]
    target = pa.schema([*SCHEMA, *_location_columns(present)])
    return table if table.schema.remove_metadata() == target else read_parquet(path, schema=target, store=store)


def _extension_name(kind: pa.DataType) -> str | None:
    """The name of an Arrow extension type ``kind`` is or holds (a list's items, a struct's
    fields, a dictionary's values), else None. A registered extension type turns values into
    Python objects its own way (Ray Data's ``arrow_pickled_object`` unpickles them), so a file
    naming one could run code when read."""
    if isinstance(kind, pa.BaseExtensionType):
        return str(kind.extension_name)
    if isinstance(kind, pa.DictionaryType):
        return _extension_name(kind.value_type)
    found = (_extension_name(kind.field(i).type) for i in range(kind.num_fields))
    return next((name for name in found if name is not None), None)


def read_parquet(
    path: str | os.PathLike[str], schema: pa.Schema | None = None, columns: list[str] | None = None, *, store: Storage = DEFAULT
) -> pa.Table:
    """Any parquet file by local path or URL, read whole (remotely with ``store``'s options:
    indexes are small), and only a regular file (`mfsgen.common.confined.open_regular`). The whole
    table (no `columns`) keeps the file's recorded rows digest, for `digest_problem` (over the
    file's own columns: those of ``schema`` it lacks, as in a file written before they joined
    `SCHEMA`, read as nulls). ValueError for a column of an Arrow extension type (`_extension_name`),
    and for a file that would decode to far more than its size (`check_decoded_size`)."""
    data, footer = _parquet_bytes(path, store)
    source = pa.BufferReader(data)
    try:
        file = pq.ParquetFile(source, metadata=footer)
    except pa.ArrowInvalid as error:  # its words alone name no file
        raise pa.ArrowInvalid(f"{path} is no parquet file: {error}") from None
    check_decoded_size(source, file, str(path), schema)
    metadata = file.metadata
    if schema is None and columns is None and metadata.num_row_groups == 1 and metadata.num_rows <= SCAN_BATCH_ROWS:
        # A shard's index (one small row group): read_table's dataset scan costs 4 ms of set-up
        # a file, most of a resume's check of each finished shard. Same table, same single chunk.
        table = file.read()
    else:  # chunked as read_table's scan yields it: the chunks shape the bytes a rewrite writes
        table = pq.read_table(source, schema=schema, columns=columns)
    for field in table.schema:
        extension = _extension_name(field.type)
        if extension is not None:
            raise ValueError(
                f"{path}: column {field.name!r} has Arrow extension type {extension!r}, which no mfsgen index holds: "
                "refused (reading its values runs that type's code, which may unpickle them)"
            )
    if columns is None:
        recorded = (metadata.metadata or {}).get(ROWS_DIGEST_KEY)
        kept = {} if recorded is None else {ROWS_DIGEST_KEY: recorded}
        present = set(metadata.schema.to_arrow_schema().names)
        absent = [name for name in table.column_names if name not in present]
        if absent:
            kept[_ABSENT_KEY] = json.dumps(absent).encode()
        table = table.replace_schema_metadata(kept or None)
    return table


def _parquet_bytes(path: str | os.PathLike[str], store: Storage) -> tuple[bytes, pq.FileMetaData | None]:
    """A parquet file's bytes and, for a local one with holes, its footer, read first from its
    tail: one its footer does not account for is refused before it is read (`sparse_file_footer`).
    Locally too only a regular file: a FIFO is refused, not waited on."""
    if not storage.is_local(path):
        return store.read_bytes(path), None
    with store.open_file(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        footer = sparse_file_footer(handle, size, str(path))
        handle.seek(0)
        return handle.read(size), footer


def merge(shard_tables: Iterable[str], path: str, *, store: Storage = DEFAULT) -> pa.Table:
    """Concatenate shard indexes into `path`, sorted by input position (each one checked by
    `mfsgen.shards.records.complete_shard` first, or written by this run)."""
    table = concatenated(shard_tables, store=store)
    write_table(table, path, store=store)
    return table


def concatenated(shard_tables: Iterable[str], *, store: Storage = DEFAULT) -> pa.Table:
    """The shard indexes at ``shard_tables`` as one table, sorted by input position."""
    paths = list(shard_tables)
    if paths and all(storage.is_local(p) for p in paths):
        # One dataset reads the files on Arrow's threads: twice as fast as a loop of read_table
        files = [str(storage.local_path(p)) for p in paths]
        table = pyarrow.dataset.dataset(files, schema=schema(), format="parquet").to_table()
    else:
        tables = [read_table(p, store=store) for p in paths]
        table = pa.concat_tables(tables) if tables else schema().empty_table()
    return table.sort_by("index").replace_schema_metadata(None)


def ok_count(root: str, storage_options: Mapping[str, Any] | None = None) -> int | None:
    """The successful samples in the index of the output folder ``root`` (a progress bar's
    total); None when it does not read (the command that reads it then says what is wrong)."""
    layout = OutputLayout(root, Storage.of([(root, dict(storage_options or {}))]))
    try:
        return int(
            read_parquet(layout.index, columns=["status"], store=layout.storage).column("status").to_pylist().count(STATUS_OK)
        )
    except (OSError, ValueError):
        return None
