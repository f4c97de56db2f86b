"""How much memory a parquet file takes once read, bounded before it is read.

Parquet stores a column of repeated values as a dictionary and run lengths: a 34 KB index.parquet
of 20,000 rows repeating one 50 KB text decodes to 1 GB (`mfsgen verify` of that folder peaked at
3.3 GB), and a footer may declare millions of rows of null columns in a few bytes. An index or an
input list is read whole, so a file (from someone else's folder, say) is refused when its columns
would decode to more than `MAX_EXPANSION` times its size, or `MIN_ALLOWED_BYTES` for a small file:
mfsgen's own indexes decode to about 120 times their size at most (every row failed: 7 bytes a row
in the file, 900 in memory).

The footer gives the bound first (row counts, fixed-width types, each column chunk's uncompressed
size); only when that estimate exceeds it are the text columns read as dictionaries (a repeated
value once, not once a row) to count the bytes they decode to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

MAX_EXPANSION = 1024
MIN_ALLOWED_BYTES = 256 << 20
# Bytes a row of any column takes at least: an offset (text, lists) or a value, and validity bits.
_ROW_BYTES = 4


def _fixed_width(kind: pa.DataType) -> int | None:
    """The bytes a value of type ``kind`` takes when all take the same (a bool: 1), else None."""
    if pa.types.is_null(kind):
        return 0
    return max(kind.bit_width // 8, 1) if pa.types.is_primitive(kind) else None


def _is_text(kind: pa.DataType) -> bool:
    if pa.types.is_dictionary(kind):
        kind = kind.value_type
    return bool(
        pa.types.is_string(kind) or pa.types.is_large_string(kind) or pa.types.is_binary(kind) or pa.types.is_large_binary(kind)
    )


@dataclass
class _Sizes:
    """Decoded bytes as the footer bounds them: ``floor`` certain (values of fixed width, a row's
    offset of the others; at least the pages' uncompressed bytes), ``texts`` the most of each text
    column stored as a dictionary, ``others`` the most of the other columns."""

    floor: int = 0
    others: int = 0
    texts: dict[str, int] = field(default_factory=dict)


def _footer_sizes(metadata: pq.FileMetaData, schema: pa.Schema) -> _Sizes:
    """A column chunk of fixed width decodes to its width a row; another to at most its
    uncompressed pages, or, a dictionary's, to its pages once a row (no value is longer)."""
    kinds = {item.name: item.type for item in schema}  # Schema.names and .field(name) cost a list each call
    fixed = sum(_fixed_width(kind) or 0 for kind in kinds.values())
    leaves = [metadata.schema.column(i).path.split(".", 1)[0] for i in range(metadata.num_columns)]
    variable = [(i, name, kinds.get(name, pa.null())) for i, name in enumerate(leaves)]
    variable = [(i, name, kind) for i, name, kind in variable if _fixed_width(kind) is None]
    sizes = _Sizes(floor=(fixed + _ROW_BYTES * len(variable)) * metadata.num_rows)
    pages = 0  # every chunk's pages, uncompressed: what reading decompresses, whatever it decodes to
    for group in range(metadata.num_row_groups):
        row_group = metadata.row_group(group)
        pages += sum(max(row_group.column(i).total_uncompressed_size, 0) for i in range(row_group.num_columns))
        for i, name, kind in variable:
            chunk = row_group.column(i)
            if _is_text(kind) and chunk.has_dictionary_page:
                sizes.texts[name] = sizes.texts.get(name, 0) + max(chunk.total_uncompressed_size, 0) * row_group.num_rows
            else:  # its values are its pages
                sizes.others += max(chunk.total_uncompressed_size, 0)
    sizes.floor = max(sizes.floor, pages)
    return sizes


def _text_bytes(source: pa.NativeFile, columns: list[str]) -> int:
    """The bytes the text columns ``columns`` decode to, read as dictionaries: each distinct
    value held once, its length counted for every row that names it."""
    total = 0
    for column in pq.ParquetFile(source, read_dictionary=columns).read(columns=columns).columns:
        for chunk in column.chunks:
            lengths = pc.binary_length(chunk.dictionary)
            total += int(pc.sum(pc.take(lengths, chunk.indices)).as_py() or 0)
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
    sizes = _footer_sizes(file.metadata, file.schema_arrow)
    if read_as is not None:
        sizes.floor += _absent_bytes(file.metadata.num_rows, file.schema_arrow, read_as)
    decoded, counted = sizes.floor + sizes.others + sum(sizes.texts.values()), []
    # the columns of the largest bounds counted exactly, until the others' bounds fit
    for name, most in sorted(sizes.texts.items(), key=lambda item: -item[1]):
        if decoded <= allowed or sizes.floor + sizes.others > allowed:
            break
        decoded -= most
        counted.append(name)
    if counted:
        decoded += _text_bytes(source, counted)
    if decoded > allowed:
        raise ValueError(
            f"{where}: its {file.metadata.num_rows:,} rows would take {decoded / 1e6:,.0f} MB once read (as its footer "
            "and dictionaries bound them), over "
            f"the {allowed / 1e6:,.0f} MB a parquet file of {size:,} bytes may (values repeated, as a parquet bomb "
            "repeats them): refused"
        )
