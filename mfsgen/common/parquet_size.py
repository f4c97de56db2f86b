"""How much memory a parquet file takes once read, bounded before it is read.

Parquet stores a column of repeated values as a dictionary and run lengths: a 34 KB index.parquet
of 20,000 rows repeating one 50 KB text decodes to 1 GB (`mfsgen verify` of that folder peaked at
3.3 GB), and a footer may declare millions of rows of null columns in a few bytes. An index or an
input list is read whole, so a file (from someone else's folder, say) is refused when its columns
would decode to more than `MAX_EXPANSION` times its size, or `MIN_ALLOWED_BYTES` for a small file:
mfsgen's own indexes decode to about 120 times their size at most (every row failed: 7 bytes a row
in the file, 900 in memory).

The footer gives the bound first, by leaf column chunk, so that values in lists and structs count
too (its number of values, a list's items and nulls included, at their width, and its
uncompressed size); only when that estimate exceeds it are the text leaf columns read as
dictionaries (a repeated value once, not once a row) to count the bytes they decode to.

A local file with holes (grown sparse: gigabytes with no disk behind them) is read whole only when
its footer, read from its tail alone, accounts for its size (`sparse_file_footer`): read whole, it
would cost that memory, and raise the bound above, which scales with the size.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from typing import IO

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

MAX_EXPANSION = 1024
# Bytes a parquet file may hold besides its column chunks and footer (its magic, a writer's padding
# or page indexes); a footer may take `MAX_FOOTER_BYTES` (a 600,000-row index's takes a few MB).
UNACCOUNTED_BYTES = 1 << 20
MAX_FOOTER_BYTES = 64 << 20
_MAGIC = b"PAR1"
MIN_ALLOWED_BYTES = 256 << 20
# Bytes a row of any column takes at least: an offset (text, lists) or a value, and validity bits.
_ROW_BYTES = 4


# The bytes a value stored as each parquet physical type takes once read (at least: an INT32
# may be read as an int8); a BYTE_ARRAY's are its offset, its text bounded apart.
_PHYSICAL_BYTES = {"BOOLEAN": 1, "INT32": 4, "INT64": 8, "INT96": 12, "FLOAT": 4, "DOUBLE": 8, "BYTE_ARRAY": _ROW_BYTES}
_DECIMAL_BYTES = 32  # a decimal stored as a BYTE_ARRAY is read as a decimal128 or decimal256


def _fixed_width(kind: pa.DataType) -> int | None:
    """The bytes a value of type ``kind`` takes when all take the same (a bool: 1), else None."""
    if pa.types.is_null(kind):
        return 0
    if pa.types.is_fixed_size_binary(kind) or pa.types.is_decimal(kind):
        return int(kind.byte_width)
    return max(kind.bit_width // 8, 1) if pa.types.is_primitive(kind) else None


def _is_text(leaf: pq.ColumnSchema) -> bool:
    """Whether a leaf column holds values of any length (text or binary, in lists and structs too)."""
    return bool(leaf.physical_type == "BYTE_ARRAY" and leaf.logical_type.type != "DECIMAL")


def _value_bytes(leaf: pq.ColumnSchema) -> int:
    """The bytes a value of a leaf column takes once read, but for a text's own bytes."""
    if leaf.physical_type == "FIXED_LEN_BYTE_ARRAY":
        return int(leaf.length)
    return _ROW_BYTES if _is_text(leaf) else _PHYSICAL_BYTES.get(leaf.physical_type, _DECIMAL_BYTES)


@dataclass
class _Sizes:
    """Decoded bytes as the footer bounds them: ``floor`` certain (every leaf value's width or
    offset; at least the pages' uncompressed bytes), ``texts`` the most of each text leaf column
    stored as a dictionary, by its path, ``others`` the most of the other leaf columns' texts."""

    floor: int = 0
    others: int = 0
    texts: dict[str, int] = field(default_factory=dict)


def _footer_sizes(metadata: pq.FileMetaData) -> _Sizes:
    """By leaf column chunk (a list's or struct's values too): its values (``num_values``: a
    list's items, nulls included) at their width; a text's bytes at most its uncompressed pages,
    or, a dictionary's, its pages once a value (no value is longer)."""
    leaves = [metadata.schema.column(i) for i in range(metadata.num_columns)]
    widths = [_value_bytes(leaf) for leaf in leaves]
    texts = [i for i, leaf in enumerate(leaves) if _is_text(leaf)]
    sizes = _Sizes()
    pages = 0  # every chunk's pages, uncompressed: what reading decompresses, whatever it decodes to
    for group in range(metadata.num_row_groups):
        row_group = metadata.row_group(group)
        chunks = [row_group.column(i) for i in range(row_group.num_columns)]
        pages += sum(max(chunk.total_uncompressed_size, 0) for chunk in chunks)
        sizes.floor += sum(max(chunk.num_values, 0) * width for chunk, width in zip(chunks, widths, strict=True))
        for i in texts:
            chunk, path = chunks[i], leaves[i].path
            if chunk.has_dictionary_page:
                sizes.texts[path] = sizes.texts.get(path, 0) + max(chunk.total_uncompressed_size, 0) * max(chunk.num_values, 0)
            else:  # its values are its pages
                sizes.others += max(chunk.total_uncompressed_size, 0)
    sizes.floor = max(sizes.floor, pages)
    return sizes


_PLAIN_TEXTS = (pa.types.is_string, pa.types.is_large_string, pa.types.is_binary, pa.types.is_large_binary)


def _dictionary_bytes(array: pa.Array) -> int:
    """The bytes the dictionary-read texts in ``array`` (in its lists, structs and maps too) decode to."""
    if isinstance(array, pa.DictionaryArray):
        lengths = pc.binary_length(array.dictionary)
        return int(pc.sum(pc.take(lengths, array.indices)).as_py() or 0)
    if pa.types.is_struct(array.type):
        return sum(_dictionary_bytes(child) for child in array.flatten())  # flatten: the children as the rows see them
    if pa.types.is_map(array.type):  # Arrow flattens no map: its keys and items, as its rows hold them
        return _dictionary_bytes(array.keys) + _dictionary_bytes(array.items)
    if pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        return _dictionary_bytes(array.flatten())
    if any(test(array.type) for test in _PLAIN_TEXTS):  # a text Arrow read whole after all: its bytes
        return int(pc.sum(pc.binary_length(array)).as_py() or 0)
    return 0


def _text_bytes(source: pa.NativeFile, metadata: pq.FileMetaData, paths: list[str]) -> int | None:
    """The bytes the text leaf columns ``paths`` of the file (footer ``metadata``) decode to, read
    as dictionaries a row group at a time: each distinct value held once, its length counted for
    every value that names it. None where Arrow cannot read them so (a list's texts whose
    dictionary spans chunks: "Nested data conversions not implemented"), which leaves their bound
    as it is."""
    # the footer given, not parsed again: 0.4 ms of an index's 140 columns, on every shard's read
    file = pq.ParquetFile(source, metadata=metadata, read_dictionary=paths)
    total = 0
    for group in range(file.num_row_groups):
        try:
            # on this thread: with Arrow's pool, a process that read a bomb so aborted at exit now
            # and then (std::terminate of a joinable thread, 4 in 150 runs; apache/arrow#34314)
            table = file.read_row_group(group, columns=paths, use_threads=False)
        except pa.ArrowNotImplementedError:
            return None
        total += sum(_dictionary_bytes(chunk) for column in table.columns for chunk in column.chunks)
    return total


def _absent_bytes(rows: int, present: pa.Schema, read_as: pa.Schema) -> int:
    """The bytes the columns of ``read_as`` that ``present`` lacks take at least: nulls, a row each."""
    names = set(present.names)
    absent = [item.type for item in read_as if item.name not in names]
    return rows * sum(_ROW_BYTES if _fixed_width(kind) is None else _fixed_width(kind) or 0 for kind in absent)


def check_decoded_size(source: pa.NativeFile, file: pq.ParquetFile, where: str, read_as: pa.Schema | None = None) -> None:
    """ValueError naming ``where`` when parquet file ``file``, opened on ``source`` (seekable),
    would decode to more than its bound (see the module doc); ``read_as``: the schema it is read
    with, whose columns the file lacks are read as nulls, a value a row each."""
    size = source.size()
    allowed = max(MIN_ALLOWED_BYTES, MAX_EXPANSION * size)
    sizes = _footer_sizes(file.metadata)
    if read_as is not None:
        sizes.floor += _absent_bytes(file.metadata.num_rows, file.schema_arrow, read_as)
    decoded, counted = sizes.floor + sizes.others + sum(sizes.texts.values()), []
    # the columns of the largest bounds counted exactly, until the others' bounds fit
    for name, most in sorted(sizes.texts.items(), key=lambda item: -item[1]):
        if decoded <= allowed or sizes.floor + sizes.others > allowed:
            break
        decoded -= most
        counted.append(name)
    exact = _text_bytes(source, file.metadata, counted) if counted else None
    decoded += sum(sizes.texts[name] for name in counted) if exact is None else exact
    if decoded > allowed:
        raise ValueError(
            f"{where}: its {file.metadata.num_rows:,} rows would take {decoded / 1e6:,.0f} MB once read (as its footer "
            "and dictionaries bound them), over "
            f"the {allowed / 1e6:,.0f} MB a parquet file of {size:,} bytes may (values repeated, as a parquet bomb "
            "repeats them): refused"
        )


def _first_hole(descriptor: int) -> int:
    """Where the file's first hole starts (its size when it has none); a file system that cannot
    say (a FUSE mount may refuse SEEK_HOLE) counts as without."""
    try:
        return os.lseek(descriptor, 0, os.SEEK_HOLE)
    except OSError:
        return 1 << 62


def sparse_file_footer(handle: IO[bytes], size: int, where: str) -> pq.FileMetaData | None:
    """None for a local parquet file open as ``handle`` (``size`` bytes) that has no holes (its
    bytes are on the disk: reading them costs what writing them did); for one with holes, its
    footer, read from its tail alone. pa.ArrowInvalid naming ``where`` when the tail is no parquet
    footer; ValueError for a file of more bytes than its column chunks and footer take
    (`UNACCOUNTED_BYTES` more). Leaves ``handle`` at an unknown position."""
    # SEEK_HOLE: the first hole, or the end; one system call, where parsing the footer of a
    # shard's index costs half a millisecond of every resume's check of it
    if size < 12 or _first_hole(handle.fileno()) >= size:
        return None
    handle.seek(size - 8)
    tail = handle.read(8)
    length = struct.unpack("<I", tail[:4])[0]
    if tail[4:] != _MAGIC or length > min(size - 12, MAX_FOOTER_BYTES):
        raise pa.ArrowInvalid(f"{where} is no parquet file: no footer at its end")
    handle.seek(size - 8 - length)
    try:
        metadata = pq.read_metadata(pa.BufferReader(handle.read(length) + tail))
    except (pa.ArrowException, OSError) as error:
        raise pa.ArrowInvalid(f"{where} is no parquet file: {error}") from None
    chunks = (metadata.row_group(g).column(c) for g in range(metadata.num_row_groups) for c in range(metadata.num_columns))
    accounted = len(_MAGIC) + sum(chunk.total_compressed_size for chunk in chunks) + length + 8
    if size > accounted + UNACCOUNTED_BYTES:
        raise ValueError(
            f"{where}: its footer accounts for {accounted:,} of its {size:,} bytes (its column chunks and itself), "
            "the rest holes (a file grown sparse): refused before it is read"
        )
    return metadata
