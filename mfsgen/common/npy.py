"""``.npy`` and ``.pfm`` maps from the user's files (predictions, precomputed depth, benchmarks'
ground truth), their header checked against the bytes the file holds before anything is allocated.

``np.load`` allocates what the header declares before it reads: a 128-byte file declaring a
90000 x 90000 float32 array asks for 30 GiB (an ``.npz`` member too). Here the header is read
with numpy's own parser and refused, with the reason, when it does not describe a real-valued
map ((H, W), with any leading 1s as in (1, 1, H, W), or (H, W, 1), of integers or floats),
declares more than `MAX_PIXELS_LIMIT` pixels, or declares more bytes than there are. A PFM file is
read no further than its header says (a sparse file of gigabytes behind a 128 x 80 header).
"""

from __future__ import annotations

import lzma
import os
import zipfile
import zlib
from pathlib import Path
from typing import IO

import numpy as np
from numpy.lib import format as npy_format

from mfsgen.common.codecs import decode_pfm, pfm_header
from mfsgen.common.confined import open_regular
from mfsgen.common.constants import MAX_PIXELS_LIMIT

# Bytes a PFM header is looked for in: "Pf", width, height and scale take a few dozen.
_PFM_HEADER_BYTES = 4096
_HEADER_READERS = {(1, 0): npy_format.read_array_header_1_0, (2, 0): npy_format.read_array_header_2_0}


def _map_shape(shape: tuple[int, ...]) -> tuple[int, int] | None:
    """(H, W) of an array shape that is a map, (H, W) after any leading 1s ((1, H, W); a network's
    NCHW (1, 1, H, W)) or (H, W, 1), with a pixel at least; else None."""
    if len(shape) == 3 and shape[0] != 1 and shape[-1] == 1:
        shape = shape[:-1]
    if all(n == 1 for n in shape[:-2]):
        shape = shape[-2:]
    return (shape[0], shape[1]) if len(shape) == 2 and min(shape) >= 1 else None


def read_map(handle: IO[bytes], size: int) -> np.ndarray:
    """The (H, W) map of the ``.npy`` data in ``handle`` (at its start; ``size`` bytes long), in
    its stored dtype; ValueError saying what is wrong with it."""
    version = npy_format.read_magic(handle)
    if version not in _HEADER_READERS:
        raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]} (1.0 and 2.0 are read)")
    shape, fortran, dtype = _HEADER_READERS[version](handle)
    if np.issubdtype(dtype, np.complexfloating):
        raise ValueError(f"a map is real-valued, got complex {dtype}")
    hw = _map_shape(shape)
    if hw is None or dtype.hasobject or dtype.kind not in "iuf":
        raise ValueError(f"expected a 2-D real-valued array, got {dtype} with shape {shape}")
    if hw[0] * hw[1] > MAX_PIXELS_LIMIT:
        raise ValueError(f"the header declares {hw[1]}x{hw[0]} pixels, above the {MAX_PIXELS_LIMIT} a map may have")
    needed, available = hw[0] * hw[1] * dtype.itemsize, size - handle.tell()
    if needed > available:
        raise ValueError(f"truncated: the header declares {shape} {dtype} ({needed} bytes), the file holds {available}")
    data = np.frombuffer(handle.read(needed), dtype=dtype)
    return data.reshape(hw, order="F" if fortran else "C")


def read_npy_map(path: Path) -> np.ndarray:
    """`read_map` of an ``.npy`` file."""
    with open_regular(path) as handle:  # a FIFO is refused, not waited on
        return read_map(handle, os.fstat(handle.fileno()).st_size)


def read_pfm_map(path: Path) -> np.ndarray:
    """A ``.pfm`` file -> (H, W) float32 (`mfsgen.common.codecs.decode_pfm`), its header checked
    against `MAX_PIXELS_LIMIT` and the file's size before its pixels are read; ValueError saying
    what is wrong with it."""
    with open_regular(path) as handle:  # a FIFO is refused, not waited on
        header = pfm_header(handle.read(_PFM_HEADER_BYTES))
        height, width = header.shape
        if height * width > MAX_PIXELS_LIMIT:
            raise ValueError(f"the header declares {width}x{height} pixels, above the {MAX_PIXELS_LIMIT} a map may have")
        available = os.fstat(handle.fileno()).st_size
        if header.size > available:
            declared = f"{width}x{height} ({header.size} bytes)"
            raise ValueError(f"PFM is truncated: the header declares {declared}, the file holds {available}")
        handle.seek(0)
        return decode_pfm(handle.read(header.size))


def read_npz_map(path: Path, names: tuple[str, ...]) -> np.ndarray:
    """`read_map` of an ``.npz`` file's only array, else of the first of ``names`` it holds;
    ValueError naming the arrays when it holds several and none of those."""
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as error:
        raise ValueError(f"{path.name} is not an .npz archive: {error}") from None
    with archive:
        members = {info.filename.removesuffix(".npy"): info for info in archive.infolist()}
        chosen = [name for name in names if name in members]
        if len(members) != 1 and not chosen:
            raise ValueError(f"{path.name} holds arrays {sorted(members)}; name one {', '.join(repr(n) for n in names)}")
        info = members[next(iter(members)) if len(members) == 1 else chosen[0]]
        try:
            with archive.open(info) as handle:
                return read_map(handle, info.file_size)
        # a damaged archive: a bad CRC, deflate or LZMA stream or end; a flag or method flipped to one
        # zipfile lacks (encryption: RuntimeError; a method: NotImplementedError, a RuntimeError too)
        except (zipfile.BadZipFile, zlib.error, lzma.LZMAError, EOFError, RuntimeError) as error:
            raise ValueError(f"{path.name} is a damaged .npz archive: {error}") from None
