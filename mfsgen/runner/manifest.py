"""Run manifests say *what*: inputs, output, seed, which pipeline, and overrides of its settings.

A manifest is YAML with ``${VAR}`` / ``${VAR:-default}`` expansion, validated completely before any
work starts; every error names the offending key (``synthesis.max_disparity``). The schema is
built from settings dataclasses: the top-level ones below and the steps' own (see
:mod:`mfsgen.runner.pipeline`).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml

from mfsgen.common import storage
from mfsgen.common.confined import NotAFileError, open_regular
from mfsgen.common.settings import (
    TEXT_KEY,
    SettingsError,
    build,
    check,
    did_you_mean,
    json_schema,
    setting,
    to_dict,
)
from mfsgen.common.yamlio import YamlError, load_yaml, read_text
from mfsgen.runner import pipeline as pipelines
from mfsgen.runner.executors import ExecutorSettings
from mfsgen.runner.registry import MODULE_PATTERN, STEPS, ImportPermission, UnknownStep, check_allowed
from mfsgen.sources.listing import IMAGE_EXTENSIONS, LIST_SUFFIXES, UNLISTED_IMAGE_EXTENSIONS
from mfsgen.sources.recipes import RECIPES

if TYPE_CHECKING:
    RecipeName = str  # statically any name; the schema checks it against RECIPES
else:
    RecipeName = Literal[tuple(sorted(RECIPES))]


class ManifestError(ValueError):
    """A manifest that cannot be run; the message names the key."""


@dataclass(frozen=True)
class InputSource:
    """One source of input images."""

    path: str = setting(minLength=1, help="a folder (recursive), or a .txt / .csv / .parquet list of images")
    glob: str = setting("", minLength=1, help="for folders: which files (default: every image extension)")
    column: str = setting("path", minLength=1, help="for .csv / .parquet lists: the column of paths")
    root: str = setting("", minLength=1, help="for lists: what relative entries are relative to (default: the list's folder)")
    recipe: RecipeName = setting("coco2017", help="a known dataset layout (its own file pattern)")
    name: str = setting("", minLength=1, help="the dataset name in the index (default: the recipe or the folder name)")
    options: dict = setting({}, help="recipe options, e.g. kitti2015_mapping")
    storage_options: dict = setting(
        {}, help="fsspec options for a URL path (s3://...): endpoint_url, key, secret, anon...; never written to the output"
    )


@dataclass(frozen=True)
class OutputSettings:
    dir: str | None = setting(
        None,
        minLength=1,
        help="the output folder: a path or an fsspec URL (s3://bucket/prefix, gs://...); "
        "may be left out when `mfsgen run --out` gives it",
    )
    samples_per_shard: int = setting(1000, minimum=1, help="samples per tar shard (the unit of work and of resume)")
    storage_options: dict = setting(
        {},
        help="fsspec options for a URL dir and the depth cache (endpoint_url, key, secret...); "
        "never written to the output (prefer the environment: AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID...)",
    )
    max_failed_fraction: float | None = setting(
        None,
        minimum=0,
        maximum=1,
        help="the run ends with an error (exit status 1; its outputs are kept, a rerun resumes) when a larger share "
        "of its inputs failed; null: when every input failed (1: never)",
    )


# Inputs keep only the keys written (listing reads what is there); their schema has no defaults.
_INPUT_SCHEMA = {k: v for k, v in json_schema(InputSource).items()} | {"required": ["path"], TEXT_KEY: "path"}
_INPUT_SCHEMA["properties"] = {k: {p: q for p, q in v.items() if p != "default"} for k, v in _INPUT_SCHEMA["properties"].items()}
TOP_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["name", "inputs"],
    "properties": {
        "name": {
            "type": "string",
            "pattern": r"^[A-Za-z0-9_.-]+$",
            "pattern_text": "letters, digits, '_', '.' and '-' only (no spaces): my_data",
            "description": "recorded in every sample",
        },
        "seed": {"type": "integer", "minimum": 0, "default": 0},
        "pipeline": {"type": "string", "minLength": 1, "default": pipelines.DEFAULT_PIPELINE},
        "inputs": {"type": "array", "minItems": 1, "items": _INPUT_SCHEMA},
        "output": {"type": "object", TEXT_KEY: "dir"},  # its keys are OutputSettings
        "executor": {"type": "object"},
        "allow_import": {
            "type": "array",
            "items": {"type": "string", "pattern": f"^{MODULE_PATTERN}$"},
            "description": "modules whose code the run may import by import path: module:Class steps, a synthesis "
            "method, an executor backend (docs/ARCHITECTURE.md, 'Adding a step')",
        },
    },
    # every other key is a step's section (overrides of its settings), checked with the pipeline
}

_VARIABLE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")
# Keys that change how fast a run goes, where it reads and writes or when it reports an error, but
# not what it writes; left out of the fingerprint so that resuming with another n_jobs, output
# folder, credentials or failure bound reuses complete shards.
_NON_CONTENT_KEYS = ("executor", "output.dir", "output.storage_options", "output.max_failed_fraction")
REDACTED = "<not recorded>"


def _expand(value: Any, where: str) -> Any:
    if isinstance(value, dict):
        return {k: _expand(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_expand(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, str):

        def substitute(match: re.Match[str]) -> str:
            name, default = match.group(1), match.group(2)
            if name in os.environ:
                return os.environ[name]
            if default is not None:
                return default
            raise ManifestError(f"{where}: environment variable {name} is not set (used as ${{{name}}})")

        expanded = _VARIABLE.sub(substitute, value)
        chained = storage.chained_url_problem(expanded)
        if chained is not None:
            raise ManifestError(f"{where}: {chained}; give the location itself (a local path, or a URL such as s3://...)")
        return expanded
    return value


@dataclass(frozen=True)
class ResolvedManifest:
    """A validated manifest: every default filled, the pipeline's steps with typed settings.

    inputs: the input sources as written (after ``${VAR}`` expansion): listing reads the keys
    that are there. :meth:`as_dict` is the form the output records (manifest.resolved.yaml) and
    the fingerprint hashes.
    """

    name: str
    seed: int
    pipeline: str
    inputs: tuple[dict[str, Any], ...]
    steps: tuple[pipelines.ResolvedStep, ...]
    output: OutputSettings
    executor: ExecutorSettings

    def settings(self, step: str) -> Any:
        """The typed settings of step ``step``; KeyError when the pipeline has no such step."""
        for resolved in self.steps:
            if resolved.name == step:
                return resolved.settings
        raise KeyError(f"pipeline {self.pipeline} has no {step} step")

    def has_step(self, step: str) -> bool:
        return any(resolved.name == step for resolved in self.steps)

    def with_output(self, directory: str) -> ResolvedManifest:
        return replace(self, output=replace(self.output, dir=directory))

    def for_output(self, out: str | None) -> ResolvedManifest:
        """This manifest writing into ``out`` (``--out``) when given, else into its output.dir;
        ManifestError when neither names a folder."""
        if out is None and self.output.dir is None:
            raise ManifestError("output.dir: required unless --out gives the output folder")
        return self if out is None else self.with_output(out)

    def with_executor(self, **changes: Any) -> ResolvedManifest:
        """Another executor for the same samples (``backend="dask", address=...``; checked as in a manifest)."""
        return replace(self, executor=build(ExecutorSettings, to_dict(self.executor) | changes, "executor"))

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "seed": self.seed,
            "pipeline": self.pipeline,
            "inputs": [dict(source) for source in self.inputs],
            **{step.name: to_dict(step.settings) for step in self.steps},
            "output": to_dict(self.output),
            "executor": to_dict(self.executor),
        }


def _resolve_steps(
    manifest: dict[str, Any], assignments: Sequence[str], permission: ImportPermission
) -> tuple[pipelines.PipelineFile, tuple[pipelines.ResolvedStep, ...]]:
    chosen = pipelines.read_pipeline(pipelines.find(manifest.get("pipeline", pipelines.DEFAULT_PIPELINE)), permission)
    sections = {key: value for key, value in manifest.items() if key not in TOP_SCHEMA["properties"]}
    known = set(STEPS) | {pipelines.section_of(entry, permission) for entry, _ in chosen.steps}
    for key in sections:
        if key not in known:
            top = list(TOP_SCHEMA["properties"])
            raise ManifestError(
                f"(top level): unknown key {key!r} (top-level keys: {', '.join(top)}; a manifest's other sections "
                f"are steps: {', '.join(sorted(known))}){did_you_mean(key, [*top, *sorted(known)])}"
            )
        if not isinstance(sections[key], dict):
            raise ManifestError(f"{key}: {sections[key]!r} is not a mapping of settings")
    return chosen, pipelines.resolve(chosen, sections, assignments, permission)


def validate(
    raw: Any,
    *,
    assignments: Sequence[str] = (),
    pipeline: str | None = None,
    allow_import: Sequence[str] = (),
    own: bool = True,
) -> ResolvedManifest:
    """Validate a parsed manifest; returns it resolved: variables expanded, the pipeline's step
    settings merged with the manifest's sections and ``assignments`` (``synthesis.fill=black``),
    every default filled. ``pipeline`` replaces the manifest's ``pipeline:``.

    ``module:Class`` steps are imported only from the modules of ``allow_import`` (the command
    line's), of `mfsgen.runner.registry.ALLOW_IMPORT_ENV` and, when the manifest is the user's
    own (``own``; not an output folder's record), of its ``allow_import`` key.

    Raises ManifestError naming the first offending key.
    """
    if not isinstance(raw, dict):
        raise ManifestError("(top level): a manifest must be a mapping of keys to values")
    if "inputs" not in raw and ("steps" in raw or "extends" in raw):
        raise ManifestError(
            "(top level): this is a pipeline file (it has 'steps' or 'extends'), not a manifest: a manifest "
            "names it with `pipeline: PATH` beside its name, inputs and output (docs/usage.md, Pipelines and manifests)"
        )
    manifest = _expand(copy.deepcopy(raw), "")
    if pipeline is not None:
        manifest["pipeline"] = pipeline
    try:
        check(manifest, TOP_SCHEMA, "")
        for i, source in enumerate(manifest["inputs"]):
            if "recipe" in source and "glob" in source:
                raise ManifestError(f"inputs[{i}].glob: a recipe defines its own file pattern")
        permission = ImportPermission.of([*allow_import, *(manifest.get("allow_import", []) if own else [])])
        chosen, steps = _resolve_steps(manifest, assignments, permission)
        output = build(OutputSettings, manifest.get("output", {}), "output")
        executor = build(ExecutorSettings, manifest.get("executor", {}), "executor")
        if ":" in executor.backend:  # an executor of the user's own is code too
            check_allowed(executor.backend, permission, f"executor.backend {executor.backend!r}")
        address = executor.address_problem() if own else None  # a record holds what its run was given
        if address is not None:
            raise ManifestError(address)
    except (SettingsError, pipelines.PipelineError, UnknownStep) as error:
        raise ManifestError(str(error)) from error
    resolved = ResolvedManifest(
        name=manifest["name"],
        seed=manifest.get("seed", 0),
        pipeline=chosen.name if chosen.path.parent == pipelines.pipelines_dir() else str(chosen.path),
        inputs=tuple(manifest["inputs"]),
        steps=steps,
        output=output,
        executor=executor,
    )
    return resolved


def _input_kind(source: dict[str, Any]) -> str:
    """What an input is, as the listing reads it: "recipe", "list" (a .txt, .csv or .parquet
    file, by its name) or "folder" (a local folder of any name is walked as one)."""
    path = str(source["path"])
    if "recipe" in source:
        return "recipe"
    folder = storage.is_local(path) and storage.local_path(path).is_dir()
    return "list" if Path(path).suffix.lower() in LIST_SUFFIXES and not folder else "folder"


def ignored_input_keys(inputs: Sequence[dict[str, Any]]) -> list[str]:
    """A line for each key of an input that its kind of input ignores: each does nothing, so a
    ``glob: "*.png"`` beside a list converts every entry, a ``root`` beside a folder changes
    nothing. Warned of, not refused: a run begun with one resumes only with it (the fingerprint
    holds it)."""
    lines = []
    for i, source in enumerate(inputs):
        kind, suffix, path = _input_kind(source), Path(str(source["path"])).suffix.lower(), source["path"]
        if kind == "list" and "glob" in source:
            lines.append(
                f"inputs[{i}].glob is ignored: it picks files of a folder, but {path} is a list, whose every entry is "
                "read: leave the glob out and list only the files you want (`find DIR -name '*.png' > list.txt`)"
            )
        if kind != "list" and "root" in source:
            lines.append(
                f"inputs[{i}].root is ignored: it is what a list's relative entries start at, but {path} is a {kind}, "
                "read from its own path: leave root out"
            )
        if "column" in source and not (kind == "list" and suffix in (".csv", ".parquet")):
            what = "a .txt list (one path a line)" if kind == "list" else f"a {kind}"
            lines.append(
                f"inputs[{i}].column is ignored: it names the path column of a .csv or .parquet list, but {path} is "
                f"{what}: leave column out"
            )
        if "options" in source and kind != "recipe":
            lines.append(
                f"inputs[{i}].options is ignored: they are a recipe's (kitti_raw_left's kitti2015_mapping), but this "
                "input has no recipe: add its recipe or leave options out"
            )
    return lines


def _not_a_manifest(path: Path) -> str | None:
    """What to write when ``path``, given for a manifest, is a folder of images, an image or an
    input list (``mfsgen run ~/photos``): they go under a manifest's ``inputs``; else None."""
    suffix = path.suffix.lower()
    if path.is_dir() or suffix in LIST_SUFFIXES:
        what, named = ("a folder" if path.is_dir() else "an input list"), path
    elif suffix in IMAGE_EXTENSIONS + UNLISTED_IMAGE_EXTENSIONS:
        what, named = "an image", path.parent  # an input is a folder or a list, not one image
    else:
        return None
    return (
        f"is {what}, not a manifest: write a manifest (YAML: name, inputs, output) with "
        f"`inputs: [{{path: {named}}}]` (README.md, One example)"
    )


def load(
    path: str | Path,
    *,
    assignments: Sequence[str] = (),
    pipeline: str | None = None,
    allow_import: Sequence[str] = (),
    own: bool = True,
) -> ResolvedManifest:
    """Read, expand and validate a manifest file; relative input and output paths stay as written.
    ``allow_import`` and ``own``: see `validate` (``own=False`` for an output folder's
    ``manifest.resolved.yaml``, whose ``allow_import`` allows nothing)."""
    path = Path(path)
    problem = _not_a_manifest(path)
    if problem is not None:
        raise ManifestError(problem)
    try:
        with open_regular(path) as handle:  # a FIFO is refused, not waited on
            raw = load_yaml(read_text(handle, str(path)), str(path))
    except NotAFileError as error:
        raise ManifestError(f"cannot read manifest {error}") from error
    except OSError as error:
        raise ManifestError(f"cannot read manifest {path}: {error.strerror}") from error
    except YamlError as error:
        raise ManifestError(error.problem) from error  # the CLI names the file
    return validate(raw, assignments=assignments, pipeline=pipeline, allow_import=allow_import, own=own)


def _content(content: dict[str, Any]) -> dict[str, Any]:
    """``content`` (`ResolvedManifest.as_dict`'s form), changed in place to what changes the
    samples written: without the executor, the output folder and the storage options."""
    for source in content.get("inputs", []):
        source.pop("storage_options", None)
    for dotted in _NON_CONTENT_KEYS:
        *parents, leaf = dotted.split(".")
        node = content
        for parent in parents:
            node = node.get(parent, {})
        node.pop(leaf, None)
    return content


def fingerprint(manifest: ResolvedManifest) -> str:
    """SHA-256 of everything in the manifest that changes the samples written."""
    return hashlib.sha256(json.dumps(_content(manifest.as_dict()), sort_keys=True).encode()).hexdigest()


def _flat(value: Any, where: str = "") -> dict[str, Any]:
    """A mapping's leaves by dotted key (``synthesis.fill``, ``inputs[0].path``)."""
    if isinstance(value, dict):
        return {k: v for key, item in value.items() for k, v in _flat(item, f"{where}.{key}" if where else str(key)).items()}
    if isinstance(value, list) and any(isinstance(item, dict) for item in value):
        return {k: v for i, item in enumerate(value) for k, v in _flat(item, f"{where}[{i}]").items()}
    return {where: value}


def changes(recorded: Any, manifest: ResolvedManifest, shown: int = 3) -> str:
    """The keys that change the samples on which ``manifest`` differs from ``recorded`` (an output
    folder's manifest.resolved.yaml, parsed), at most ``shown`` of them with both values:
    ``name 'a' there, 'b' here; seed 0 there, 1 here``; "" when ``recorded`` is no manifest record."""
    if not isinstance(recorded, dict):
        return ""
    # through JSON, as the fingerprint sees them: tuples are lists
    there = _flat(_content(json.loads(json.dumps(recorded))))
    here = _flat(_content(json.loads(json.dumps(manifest.as_dict()))))
    unset = object()
    keys = [key for key in {**there, **here} if there.get(key, unset) != here.get(key, unset)]

    def shown_value(values: dict[str, Any], key: str) -> str:
        return repr(values[key]) if key in values else "(not set)"

    def part(key: str) -> str:
        text = f"{key} {shown_value(there, key)} there, {shown_value(here, key)} here"
        if _same_local_path(there.get(key), here.get(key)):  # a resume to save, not a run to replace
            text += f": the same path, written otherwise; write it {there[key]!r} as the run did to resume it"
        return text

    return "; ".join(map(part, keys[:shown])) + (f"; {len(keys) - shown} more" if len(keys) > shown else "")


def _same_local_path(there: Any, here: Any) -> bool:
    """Whether two manifest values are spellings of one existing local path (``photos`` and
    ``/data/photos`` from /data, ``photos/`` and ``./photos``): the fingerprint holds paths as
    written."""
    if not (isinstance(there, str) and isinstance(here, str)) or not (storage.is_local(there) and storage.is_local(here)):
        return False
    first, second = (storage.local_path(value) for value in (there, here))
    return first.exists() and os.path.abspath(first) == os.path.abspath(second)


def redacted(manifest: ResolvedManifest) -> dict[str, Any]:
    """The manifest with every ``storage_options`` value replaced (they may hold credentials):
    what the output records (manifest.resolved.yaml, the dataset card)."""
    content = manifest.as_dict()
    for section in [content.get("output", {}), *content.get("inputs", [])]:
        if section.get("storage_options"):
            section["storage_options"] = {key: REDACTED for key in section["storage_options"]}
    return content


def dump(manifest: ResolvedManifest) -> str:
    """The manifest as YAML, storage options redacted (see `redacted`)."""
    return yaml.safe_dump(redacted(manifest), sort_keys=False)
