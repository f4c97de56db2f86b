"""Model zoo: known ONNX networks (depth, and inpainting for synthesis' model fill), their
download, verification and cache. The registry is data, ``data/zoo.yaml``.

``pull`` downloads through pooch (:func:`mfsgen.onnx.download.download`: retries, a mirror from
``MFSGEN_MODEL_MIRROR``), checks the SHA-256 against the published one where there is one, and
records the verified digest beside the file (``<name>.onnx.sha256``, ``sha256sum -c`` format).
Every later use goes through :func:`verified_model_path`, which hashes the file again and refuses
it when it no longer matches. A file that fails its checksum is deleted, never moved into place.

The cache is ``$MFSGEN_CACHE`` or ``~/.cache/mfsgen``; models live in its ``models/`` folder.
"""

from __future__ import annotations

import difflib
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, get_args

from mfsgen.common.atomic import atomic_write_bytes
from mfsgen.common.confined import check_inside, is_file, open_regular, sha256_file
from mfsgen.common.failures import UsageError
from mfsgen.common.settings import did_you_mean, setting
from mfsgen.common.yamlio import load_yaml
from mfsgen.depth.spec import ModelSpec
from mfsgen.onnx.download import DownloadError, ModelDigestError, cache_dir, download, model_digest, not_an_onnx_model
from mfsgen.onnx.tensors import ModelSpecError, build_spec

log = logging.getLogger("mfsgen")


class UnknownModelError(KeyError, UsageError):
    """A name that is not in the zoo (a KeyError for the registry, a usage error for the user)."""

    def __str__(self) -> str:
        return str(self.args[0])


class ModelNotPulledError(FileNotFoundError):
    """A zoo model is used before ``mfsgen models pull NAME`` downloaded it."""


Task = Literal["depth", "inpaint"]

# The registry's data: one entry per model, shipped with the package (setup.py's package_data).
ZOO_FILE = Path(__file__).with_name("data") / "zoo.yaml"


@dataclass(frozen=True)
class ZooEntry:
    """A downloadable model (one entry of :data:`ZOO_FILE`).

    sha256: the expected digest, None where none could be verified (then the first download's
    digest is recorded and enforced from then on). non_commercial: the weights' licence forbids
    commercial use. spec: the fields of the stage's spec, as a dict: :class:`mfsgen.depth.spec.ModelSpec`
    for ``task`` depth, ``mfsgen.synthesis.inpaint_spec.InpaintSpec`` for inpaint (an image and its
    hole mask in, the filled image out). size_bytes: the file's size where it is known (shown by
    ``models list``), else None.
    """

    name: str = setting(pattern=r"^[a-z0-9_]+$", help="the model's name: its file is <cache>/models/<name>.onnx")
    description: str = setting(help="one line for `mfsgen models list`")
    url: str = setting(pattern=r"^https://", help="where the file is downloaded from (a pinned revision where there is one)")
    sha256: str | None = setting(pattern=r"^[0-9a-f]{64}$", help="the published digest (none: recorded at the first pull)")
    licence: str = setting(minLength=1, help="the weights' licence")
    non_commercial: bool = setting(help="the licence forbids commercial use")
    homepage: str = setting(help="the exporter's or the authors' page")
    spec: dict[str, Any] = setting(help="the stage's model spec (depth: ModelSpec; inpaint: InpaintSpec)")
    size_bytes: int | None = setting(None, minimum=1, help="the file's size, where it is known")
    task: Task = setting("depth", help="the section the entry is in: depth or inpaint")


def _read_zoo(path: Path) -> dict[Task, dict[str, ZooEntry]]:
    """The entries of each section of the zoo file, checked against :class:`ZooEntry` (and the
    depth entries' specs against ModelSpec; synthesis checks the inpainting ones)."""
    data = load_yaml(path.read_text(), str(path))
    if not isinstance(data, dict) or set(data) != set(get_args(Task)):
        raise ModelSpecError(f"{path}: must have the sections {', '.join(get_args(Task))}")
    zoo: dict[Task, dict[str, ZooEntry]] = {}
    for task in get_args(Task):
        zoo[task] = {}
        if not isinstance(data[task], list):
            raise ModelSpecError(f"{path}: {task} must be a list of entries")
        for i, values in enumerate(data[task]):
            where = f"{path.name}: {task}[{i}]"
            entry: ZooEntry = build_spec(ZooEntry, {**values, "task": task} if isinstance(values, dict) else values, where)
            if task == "depth":
                ModelSpec.from_dict(entry.spec, f"{where}.spec")
            if any(entry.name in entries for entries in zoo.values()):
                raise ModelSpecError(f"{where}: {entry.name!r} is named twice (zoo names are file names in one cache folder)")
            zoo[task][entry.name] = entry
    return zoo


_ZOO = _read_zoo(ZOO_FILE)
ZOO: dict[str, ZooEntry] = _ZOO["depth"]
# Inpainting networks for synthesis' `fill: inpaint_model` (docs/inpaint.md, "Zoo").
INPAINT_ZOO: dict[str, ZooEntry] = _ZOO["inpaint"]


def list_models() -> list[ZooEntry]:
    """The zoo, in a stable order: depth models, then inpainting models."""
    return [*ZOO.values(), *INPAINT_ZOO.values()]


def get_entry(name: str) -> ZooEntry:
    """The entry called ``name`` (depth or inpainting); UnknownModelError naming the known ones
    otherwise (the nearest first, and what ``builtin``, a depth.model that is no file, is)."""
    entry = ZOO.get(name) or INPAINT_ZOO.get(name)
    if entry is None:
        if name == "builtin":
            raise UnknownModelError(f"'builtin' is no zoo model: {WEIGHT_FREE['depth']}, so there is nothing to pull")
        names = [*ZOO, *INPAINT_ZOO]
        raise UnknownModelError(f"unknown zoo model {name!r}; known: {', '.join(names)}{did_you_mean(name, names)}")
    return entry


def _size_text(size: dict[str, Any]) -> str:
    if size["policy"] == "fixed":
        return "fixed {}x{}".format(*size["size"])
    if size["policy"] == "multiple" and "short_side" not in size:  # an inpainting graph: padded, never resized
        return "any size" + (f", sides x{size['multiple']}" if size["multiple"] > 1 else "")
    if size["policy"] == "multiple":
        return f"shorter side {size['short_side']}, sides x{size['multiple']}"
    return "padded into {}x{}".format(*size["size"])


# (title, width) of each column of `describe`; the licence comes last because it can be long.
DESCRIBE_COLUMNS = (
    ("name", 32),
    ("inference size", 30),
    ("output", 14),
    ("file", 8),
    ("sha256", 14),
    ("cache", 11),
    ("licence", 0),
)


def describe_header() -> str:
    """The column titles matching :func:`describe`'s lines."""
    return " ".join(f"{title:<{width}}" for title, width in DESCRIBE_COLUMNS).rstrip()


def describe(entry: ZooEntry, cache_dir: str | os.PathLike[str] | None = None) -> str:
    """One line for `mfsgen models list`: name, size policy, output kind (``inpainting`` for an
    inpainting model), file size (the known size, else the pulled file's), whether the SHA-256 is
    pinned, pulled or not, and the licence (``NON-COMMERCIAL`` first where it is)."""
    path = model_file(entry.name, cache_dir)
    pulled = path.is_file()
    size = entry.size_bytes if entry.size_bytes is not None or not pulled else path.stat().st_size
    values = (
        entry.name,
        _size_text(entry.spec["size"]),
        entry.spec["output_kind"] if entry.task == "depth" else "inpainting",
        "?" if size is None else f"{size / 1e6:.0f} MB",
        "pinned" if entry.sha256 else "first pull",
        "pulled" if pulled else "not pulled",
        ("NON-COMMERCIAL " if entry.non_commercial else "") + entry.licence,
    )
    return " ".join(f"{v:<{width}}" for v, (_, width) in zip(values, DESCRIBE_COLUMNS, strict=True)).rstrip()


def model_file(name: str, directory: str | os.PathLike[str] | None = None) -> Path:
    """Where the zoo model ``name`` is kept: ``<cache>/models/<name>.onnx``."""
    return cache_dir(directory) / "models" / f"{name}.onnx"


def _record_file(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def _write_record(path: Path, digest: str) -> None:
    atomic_write_bytes(_record_file(path), f"{digest}  {path.name}\n".encode())


def _recorded(path: Path) -> str:
    """The digest the record beside ``path`` holds ("" for an empty one: a mismatch)."""
    with open_regular(_record_file(path)) as handle:
        return (handle.read().decode(errors="replace").split() or [""])[0].lower()


def _check(entry: ZooEntry, path: Path) -> str:
    """The digest of a cached model after checking it against its record and the published one."""
    record = _record_file(path)
    if not record.is_file():  # a FIFO too: never read
        raise ModelDigestError(f"{path} has no recorded checksum ({record.name}); run `mfsgen models pull {entry.name}` again")
    recorded, digest = _recorded(path), sha256_file(path)
    if entry.sha256 is None and digest != recorded:
        # the file first pulled is the only reference: the record, not this file, may be the wrong one
        raise ModelDigestError(
            f"{path} differs from the file first pulled: sha256 {digest}, the first pull's {recorded} "
            f"(recorded in {record}); if this file is the right one, remove {record} and run "
            f"`mfsgen models pull {entry.name}` to record it, else remove {path} and run it to download the model again"
        )
    expected = (entry.sha256 or recorded).lower()
    if digest != recorded or digest != expected:
        raise ModelDigestError(
            f"{path} is corrupted or was modified: sha256 {digest}, expected {expected}; "
            f"run `mfsgen models pull {entry.name}` to download it again"
        )
    return digest


# What a pipeline can use instead of a zoo network it does not have: nothing to download.
WEIGHT_FREE: dict[Task, str] = {
    "depth": "the built-in depth model needs no file (`--set depth.model=builtin`: a heuristic for demos and tests)",
    "inpaint": (
        "the fills without a network need no file (`--set synthesis.fill=inpaint`, the depth-aware fill, "
        "or `--set synthesis.fill=background`, the paper's)"
    ),
}


def by_hand(entry: ZooEntry, path: Path) -> str:
    """How to install ``entry`` without a download, on a machine with no internet access."""
    return (
        f"without internet access, download {entry.url} on another machine and copy it to {path} "
        f"(`mfsgen models pull {entry.name}` then checks its SHA-256 and downloads nothing), or set "
        f"MFSGEN_MODEL_MIRROR to a folder (https:// or file://) that holds {entry.name}.onnx"
    )


def not_available(entry: ZooEntry, path: Path) -> str:
    """Why a run cannot use the zoo model ``entry`` that is not at ``path``, and what to do."""
    return (
        f"zoo model {entry.name!r} is not downloaded ({path}); run `mfsgen models pull {entry.name}`, or "
        f"{by_hand(entry, path)}; {WEIGHT_FREE[entry.task]}"
    )


def unknown_model(model: str, task: Task) -> str:
    """Why ``model``, neither a zoo name nor an existing file, is no ``task`` model: a path (it has a
    folder or a ``.onnx`` suffix) is a file not found; a bare name gets the nearest zoo names."""
    path = Path(model).expanduser()
    if path.suffix == ".onnx" or len(path.parts) > 1:
        return f"file not found: {path}"
    names = list(ZOO if task == "depth" else INPAINT_ZOO) + (["builtin"] if task == "depth" else [])
    near = difflib.get_close_matches(model, names, n=3)
    hint = f"did you mean {' or '.join(repr(n) for n in near)}? " if near else ""
    return f"unknown {task} model {model!r}: {hint}`mfsgen models list` shows the zoo; a file is path/to/model.onnx"


HUGGING_FACE = "https://huggingface.co"
_TRUE = ("1", "true", "yes", "on")


def offline() -> bool:
    """Whether downloads are off: ``MFSGEN_OFFLINE`` or Hugging Face's ``HF_HUB_OFFLINE`` is set."""
    return any(os.environ.get(name, "").lower() in _TRUE for name in ("MFSGEN_OFFLINE", "HF_HUB_OFFLINE"))


def source_url(entry: ZooEntry) -> str:
    """Where ``entry`` is downloaded from: ``MFSGEN_MODEL_MIRROR/<name>.onnx`` when a mirror of the
    zoo is set (an http(s) or file:// folder), a Hugging Face URL under ``HF_ENDPOINT`` (Hugging
    Face's mirror setting), else the entry's own pinned URL. The digest is checked all the same."""
    mirror = os.environ.get("MFSGEN_MODEL_MIRROR")
    if mirror:
        return f"{mirror.rstrip('/')}/{entry.name}.onnx"
    endpoint = os.environ.get("HF_ENDPOINT")
    if endpoint and entry.url.startswith(HUGGING_FACE + "/"):
        return endpoint.rstrip("/") + entry.url[len(HUGGING_FACE) :]
    return entry.url


def _unusable(entry: ZooEntry, path: Path) -> str | None:
    """Why the file at ``path`` is not ``entry``'s model, None when it is: checked against the
    published digest (then its record is written again), else against its first pull's record;
    a file without either is recorded as the first pull if it is an ONNX model. A mismatch with a
    first pull's record raises (the user decides which of the two is right)."""
    if entry.sha256 is None and _record_file(path).is_file():
        _check(entry, path)
        return None
    digest = sha256_file(path)
    if entry.sha256 is not None and digest != entry.sha256:
        return f"{path} has sha256 {digest}, not the published {entry.sha256}"
    if entry.sha256 is None and (problem := not_an_onnx_model(path)):
        return problem
    if entry.sha256 is None:
        log.warning("%s has no published checksum; recorded sha256 %s of %s", entry.name, digest, path)
    _write_record(path, digest)
    return None


def _remove(path: Path) -> None:
    """Remove the model file ``path`` and its record (a record of no file would refuse the next one)."""
    for file in (path, _record_file(path)):
        file.unlink(missing_ok=True)


def _download(entry: ZooEntry, path: Path, progress: bool) -> str:
    """Download ``entry`` to ``path``; the digest of a file that is an ONNX model."""
    digest = download(source_url(entry), path, sha256=entry.sha256, progress=progress)
    if entry.sha256 is None and (problem := not_an_onnx_model(path)):
        _remove(path)  # a first pull records what it keeps: never a file that is no model
        raise DownloadError(f"{source_url(entry)}: {problem}; removed it")
    if entry.sha256 is None:
        log.warning("%s has no published checksum; recorded sha256 %s of this download and will enforce it", entry.name, digest)
    return digest


def pull(name: str | ZooEntry, cache_dir: str | os.PathLike[str] | None = None, progress: bool = True) -> Path:
    """Make the zoo model available locally and return its path.

    An already pulled file is re-verified and kept (one copied there by hand is checked against
    the published digest); one that fails verification is removed and downloaded again, and the
    errors say it was removed. Models without a published digest get their first pull's digest
    recorded (with a warning), of an ONNX model only; a later file that differs is refused, never
    removed. Non-commercial licences are warned about.
    """
    entry = get_entry(name) if isinstance(name, str) else name
    path = model_file(entry.name, cache_dir)
    # the cache may be reached through a link (MFSGEN_CACHE on a big disk); nothing pull writes below it
    check_inside(path.parent.parent, [f"models/{p.name}" for p in (path, _record_file(path))], "mfsgen models pull")
    if entry.non_commercial:
        log.warning("%s is licensed %s: non-commercial use only", entry.name, entry.licence)
    removed = ""
    if path.exists():
        if (problem := _unusable(entry, path)) is None:
            return path
        _remove(path)
        removed = f"{problem}: removed it; "
        log.warning("%sdownloading again", removed)
    if offline():
        raise DownloadError(
            f"{removed}{entry.name} is not in the cache and downloads are off (MFSGEN_OFFLINE / HF_HUB_OFFLINE); "
            f"{by_hand(entry, path)}"
        )
    try:
        digest = _download(entry, path, progress)
    except ModelDigestError as error:
        raise ModelDigestError(f"{removed}{error}") from error
    except DownloadError as error:
        raise DownloadError(f"{removed}{error}; {by_hand(entry, path)}") from error
    _write_record(path, digest)
    return path


# How messages name each task's networks: with an article, and alone.
_KINDS: dict[Task, tuple[str, str]] = {"depth": ("a depth", "depth"), "inpaint": ("an inpainting", "inpainting")}


def resolve(model: str, task: Task, override: Any, where: str) -> tuple[Path, str, dict[str, Any] | None]:
    """(file, SHA-256, the zoo entry's spec, None for a file) of ``model``, a ``task`` zoo name
    (pulled, its digest checked now) or a model file. override: the manifest's spec section, which
    must be a mapping (or None); where: the setting, ``depth`` or ``synthesis.inpaint_model``."""
    if override is not None and not isinstance(override, Mapping):
        raise ModelSpecError(f"{where}.spec must be a mapping, got {override!r}")
    ours, others = (ZOO, INPAINT_ZOO) if task == "depth" else (INPAINT_ZOO, ZOO)
    if model in ours:
        return (*verified_model_path(ours[model]), ours[model].spec)
    if model in others:
        other: Task = "inpaint" if task == "depth" else "depth"
        (ours_a, word), (others_a, _) = _KINDS[task], _KINDS[other]
        raise ModelSpecError(f"zoo model {model!r} is {others_a} network, not {ours_a} model; {word} models: {', '.join(ours)}")
    path = Path(model).expanduser()
    if not is_file(path):
        raise ModelSpecError(f"{where}.model: {unknown_model(model, task)}")
    return path, model_digest(path), None


def verified_model_path(name: str | ZooEntry, cache_dir: str | os.PathLike[str] | None = None) -> tuple[Path, str]:
    """(path, SHA-256) of a pulled zoo model, after checking the file against its recorded digest.

    Raises ModelNotPulledError when it was never pulled, ModelDigestError when it changed since.
    """
    entry = get_entry(name) if isinstance(name, str) else name
    path = model_file(entry.name, cache_dir)
    if not path.is_file():
        raise ModelNotPulledError(not_available(entry, path))
    return path, _check(entry, path)


def model_problems(model: str, task: Task, where: str) -> list[str]:
    """What ``mfsgen validate`` says of the setting ``where`` naming the ``task`` model ``model``:
    a zoo model not downloaded, or neither a zoo model nor an existing file; empty when it can load."""
    registry = ZOO if task == "depth" else INPAINT_ZOO
    if model in registry:
        path = model_file(model)
        return [] if path.is_file() else [f"{where}: {not_available(registry[model], path)}"]
    if not is_file(Path(model).expanduser()):
        return [f"{where}: {unknown_model(model, task)}"]
    return []
