"""Model files: the mfsgen cache folder, SHA-256 digests and verified downloads (through pooch)."""

from __future__ import annotations

import hashlib
import io
import itertools
import os
import re
import shutil
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pooch
import requests

from mfsgen import __version__
from mfsgen.common.confined import open_regular, sha256_file
from mfsgen.onnx.tensors import ModelSpecError

if TYPE_CHECKING:
    import onnx

# Server answers worth another try: rate limited, or a server-side failure that may pass.
RETRYABLE_HTTP = (429, 500, 502, 503, 504)


class DownloadError(OSError):
    """A download failed (HTTP error, connection lost after every retry)."""


class ModelDigestError(DownloadError):
    """A file's SHA-256 is not the expected one; the file is not used."""


def cache_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """The mfsgen cache: ``override``, else ``$MFSGEN_CACHE``, else ``~/.cache/mfsgen``."""
    if override is not None:
        return Path(override).expanduser()
    return Path(os.environ.get("MFSGEN_CACHE") or Path.home() / ".cache" / "mfsgen").expanduser()


def _copy_local(url: str, output_file: str, _pooch: Any) -> None:
    """pooch downloader for file:// URLs (a mirror on a mounted disk), which pooch has none for."""
    shutil.copyfile(urllib.request.url2pathname(urllib.parse.urlparse(url).path), output_file)


def _retryable(error: Exception) -> bool:
    if isinstance(error, requests.HTTPError):
        return error.response is not None and error.response.status_code in RETRYABLE_HTTP
    return isinstance(error, requests.ConnectionError | requests.Timeout | requests.exceptions.ChunkedEncodingError)


def _failure(url: str, error: Exception, attempts: int) -> DownloadError:
    if isinstance(error, requests.HTTPError) and error.response is not None:
        return DownloadError(f"HTTP {error.response.status_code} {error.response.reason} for {url}")
    return DownloadError(f"download of {url} failed after {attempts} attempt{'s' if attempts > 1 else ''}: {error}")


def download(
    url: str,
    destination: str | os.PathLike[str],
    *,
    sha256: str | None = None,
    progress: bool = True,
    retries: int = 3,
    timeout: float = 60.0,
    backoff: float = 0.5,
) -> str:
    """Download ``url`` (http(s), or file:// for a local mirror) to ``destination`` and return
    the file's SHA-256.

    pooch streams it to a temporary file beside ``destination`` and moves it into place only when
    complete and, with ``sha256``, matching (else the file is deleted and ModelDigestError raised).
    A lost connection, a timeout, 5xx and 429 are retried ``retries`` times, waiting ``backoff``
    seconds, doubled each time; other HTTP errors raise DownloadError naming the status at once.
    """
    destination = Path(destination)
    if os.path.lexists(destination):  # replaced, as a rename replaces it: never read or written through
        destination.unlink()
    if file_url := url.startswith("file://"):
        downloader: Any = _copy_local
    else:
        headers = {"User-Agent": f"mfsgen/{__version__}"}
        downloader = pooch.HTTPDownloader(progressbar=progress, timeout=timeout, headers=headers)
    known = None if sha256 is None else f"sha256:{sha256.lower()}"
    for attempt in range(retries + 1):
        try:
            pooch.retrieve(url, known, fname=destination.name, path=destination.parent, downloader=downloader)
            break
        except (requests.RequestException, OSError) as error:  # first: requests' InvalidURL is a ValueError too
            if file_url or not _retryable(error) or attempt == retries:
                raise _failure(url, error, attempt + 1) from error
        except ValueError as error:  # pooch's checksum mismatch; it deleted the download
            got = re.search(r"but got ([0-9a-f]{64})", str(error))
            raise ModelDigestError(
                f"checksum mismatch for {url}: expected sha256 {known.removeprefix('sha256:') if known else None}, "
                f"got {got.group(1) if got else 'another'}; file deleted"
            ) from error
        time.sleep(backoff * 2**attempt)
    return sha256_file(destination)


def _tensors(graph: onnx.GraphProto) -> Iterator[onnx.TensorProto]:
    """Every tensor ``graph`` holds: its initializers (sparse ones' values and indices) and those
    of its nodes' attributes (Constant values), the If/Loop bodies' included."""
    yield from graph.initializer
    for sparse in graph.sparse_initializer:
        yield from (sparse.values, sparse.indices)
    for node in graph.node:
        yield from _attribute_tensors(node)


def _attribute_tensors(node: onnx.NodeProto) -> Iterator[onnx.TensorProto]:
    for attribute in node.attribute:
        yield from [attribute.t] if attribute.HasField("t") else []
        yield from attribute.tensors
        sparse = [attribute.sparse_tensor] if attribute.HasField("sparse_tensor") else []
        for tensor in [*sparse, *attribute.sparse_tensors]:
            yield from (tensor.values, tensor.indices)
        for graph in [attribute.g] if attribute.HasField("g") else []:
            yield from _tensors(graph)
        for graph in attribute.graphs:
            yield from _tensors(graph)


def external_data_files(model: onnx.ModelProto) -> list[str]:
    """The files, as the model names them (relative to its folder), that hold the tensors it
    keeps outside itself (external data: Depth Pro's ``model.onnx_data``), in first-use order:
    those of every tensor ONNX Runtime loads, subgraphs' and functions' nodes included (onnx.save
    moves those of If/Loop bodies outside too)."""
    tensors = itertools.chain(_tensors(model.graph), *(_attribute_tensors(n) for f in model.functions for n in f.node))
    locations: dict[str, None] = {}
    for tensor in tensors:
        if tensor.data_location == tensor.EXTERNAL:
            entries = {item.key: item.value for item in tensor.external_data}
            locations.setdefault(entries.get("location", ""), None)
    return list(locations)


# External data is named under this key (TensorProto.external_data): a file without these bytes
# keeps every tensor inside and is only hashed, never parsed (onnx.load of a 1.3 GB file holds
# 2.5 GB, in every worker process that loads the model; past 2 GB it cannot parse at all).
_LOCATION = b"location"


# The first line of a Git LFS pointer: the ~130-byte text a clone without git-lfs (a Hugging Face
# repository) leaves in place of the model.
_LFS_POINTER = b"version https://git-lfs.github.com/spec/v1"


def not_a_model_file(path: Path) -> str | None:
    """Why the file ``path`` holds no model at all: it is empty (a download cut short) or a Git LFS
    pointer; None otherwise, or when it cannot be read (the caller's loader says why)."""
    try:
        with open_regular(path) as handle:
            head = handle.read(len(_LFS_POINTER))
    except OSError:
        return None
    if not head:
        return f"{path} is empty (0 bytes; a download cut short?): download the model again"
    if head == _LFS_POINTER:
        return f"{path} is a Git LFS pointer, not the model: run git lfs pull in its repository"
    return None


# ModelProto's top-level fields (onnx.proto) and their wire types (0: a varint, 2: a length and
# its bytes); GRAPH is the one a model cannot lack.
_MODEL_FIELDS = {1: 0, 2: 2, 3: 2, 4: 2, 5: 0, 6: 2, 7: 2, 8: 2, 14: 2, 20: 2, 25: 2}
_GRAPH = 7
_FIXED = {1: 8, 5: 4}  # the other wire types' fixed lengths (fields a newer ONNX may add)


def _varint(handle: io.BufferedReader) -> int | None:
    value = 0
    for shift in range(0, 64, 7):
        byte = handle.read(1)
        if not byte:
            return None
        value |= (byte[0] & 0x7F) << shift
        if byte[0] < 0x80:
            return value
    return None


def _field_end(handle: io.BufferedReader, wire: int) -> int | None:
    """Where the field whose tag was just read ends; None for a wire type a model has not."""
    if wire == 0:
        return None if _varint(handle) is None else handle.tell()
    length = _FIXED.get(wire) if wire != 2 else _varint(handle)
    return None if length is None else handle.tell() + length


def _model_fields(path: Path) -> set[int] | None:
    """The top-level field numbers of the file read as a protobuf ModelProto, None where its wire
    format breaks. Only each field's tag and length are read (a field's bytes are sought past), so
    a model of gigabytes costs a few reads, never a parse."""
    fields: set[int] = set()
    with open_regular(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        while handle.tell() < size:
            tag = _varint(handle)
            number, wire = (0, 0) if tag is None else (tag >> 3, tag & 7)
            end = _field_end(handle, wire) if number and _MODEL_FIELDS.get(number, wire) == wire else None
            if end is None or end > size:
                return None
            handle.seek(end)
            fields.add(number)
    return fields


def not_an_onnx_model(path: Path) -> str | None:
    """Why the file ``path`` is no ONNX model: :func:`not_a_model_file`'s reasons, or its bytes are
    no ModelProto with a graph (random bytes, an HTML error page); None otherwise, or when it
    cannot be read."""
    try:
        fields = _model_fields(path)
    except OSError:
        return None
    if fields is not None and _GRAPH in fields:
        return None
    return not_a_model_file(path) or f"{path} is not an ONNX model (its bytes are no ModelProto with a graph)"


def _digest_naming(path: Path, word: bytes) -> tuple[str, bool]:
    """(hex SHA-256 of the file ``path``, whether its bytes hold ``word``), in one read."""
    digest, found, tail = hashlib.sha256(), False, b""
    with open_regular(path) as handle:
        while chunk := handle.read(1 << 24):
            digest.update(chunk)
            found = found or word in chunk or word in tail + chunk[: len(word) - 1]
            tail = chunk[1 - len(word) :]
    return digest.hexdigest(), found


def model_digest(path: Path) -> str:
    """The SHA-256 a run records for the model file ``path`` (provenance, cache keys): the file's
    own, or for a model with external data the SHA-256 of the ``sha256sum`` lines of the file and
    of each data file (so that other weights beside the same graph are another model).
    ModelSpecError for a data file that is missing or not inside the model's folder (ONNX Runtime
    refuses those too; none is read)."""
    digest, naming = _digest_naming(path, _LOCATION)
    if not naming:
        return digest
    import onnx  # here only: onnx and its ml_dtypes take about a second of a process's start

    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # not an ONNX model: creating its session says so in one line
        return digest
    # the folder of the file a link names, as ONNX Runtime's: a Hugging Face cache snapshot links
    # model.onnx and model.onnx_data to files side by side in its blobs/
    folder = path.resolve().parent
    lines = [f"{digest}  {path.name}"]
    for location in external_data_files(model):
        file = path.parent / location
        inside = file.resolve().is_relative_to(folder)
        if not inside or not file.is_file():
            problem = "missing" if inside else "outside the model's folder"
            raise ModelSpecError(f"{path}: its external data file {location!r} is {problem}; keep it beside the model")
        lines.append(f"{sha256_file(file)}  {location}")
    return digest if len(lines) == 1 else hashlib.sha256("".join(line + "\n" for line in lines).encode()).hexdigest()
