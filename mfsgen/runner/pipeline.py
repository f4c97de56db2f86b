"""Pipelines: the top-level ``pipelines/*.yaml`` files that say *how* samples are made.

A pipeline is a description and a list of steps in data-flow order, each with only the settings
it changes from its dataclass's defaults::

    description: The paper's method (Watson et al. 2020, section 3).
    steps:
      - images
      - depth
      - synthesis: {method: mfs}
      - encode

or another pipeline with some settings changed::

    description: Ablation: occlusion holes left black.
    extends: mfs
    settings:
      synthesis: {fill: black}

A step is named by its registered name (:mod:`mfsgen.runner.registry`) or as ``module:Class``. A
manifest names one pipeline and may override any setting, by section (``synthesis: {fill:
black}``) or on the command line (``--set synthesis.fill=black``). :func:`resolve` validates the
merged values into each step's typed settings and checks that every step's needs are given by a
step before it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from mfsgen.common.confined import is_file
from mfsgen.common.settings import SettingsError, build, did_you_mean
from mfsgen.common.steps import SAMPLE_FIELDS, Step
from mfsgen.common.yamlio import YamlError, load_yaml, read_text
from mfsgen.runner.registry import (
    NO_IMPORTS,
    ImportNotAllowed,
    ImportPermission,
    UnknownStep,
    check_code_settings,
    step_class,
)

DEFAULT_PIPELINE = "mfs"
# What the shard writer takes from each sample: the pipeline's last word.
WRITER_NEEDS = ("members", "record")
log = logging.getLogger("mfsgen")


class PipelineError(ValueError):
    """A pipeline file that cannot be used; the message names the file and the key."""


def pipelines_dir() -> Path:
    """Where the pipelines are: inside the installed package (a wheel ships them as
    ``mfsgen/pipelines``), else the checkout's top-level ``pipelines/`` (the one place they are
    written)."""
    package = Path(__file__).resolve().parents[1]
    installed = package / "pipelines"
    return installed if installed.is_dir() else package.parent / "pipelines"


@dataclass(frozen=True)
class PipelineFile:
    """A pipeline as written, with ``extends`` followed: (step entry, settings written) in order."""

    name: str
    path: Path
    description: str
    steps: tuple[tuple[str, dict[str, Any]], ...]


@dataclass(frozen=True)
class ResolvedStep:
    """One step of a resolved pipeline: its section name, its class and its typed settings."""

    name: str
    step: type[Step]
    settings: Any


def list_pipelines() -> list[PipelineFile]:
    """Every pipeline in :func:`pipelines_dir`, by name."""
    return [read_pipeline(path) for path in sorted(pipelines_dir().glob("*.yaml"))]


def pipeline_lines() -> list[str]:
    """``mfsgen pipelines list``: a line per pipeline (name, description), then where they are."""
    found = list_pipelines()
    width = max(len(p.name) for p in found)
    return [*(f"{p.name:<{width}}  {p.description}" for p in found), f"({len(found)} pipelines in {pipelines_dir()})"]


def find(name_or_path: str) -> Path:
    """The file of a pipeline name (``mfs``) or path (``my/pipeline.yaml``)."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or "/" in name_or_path:
        if not is_file(path):
            shipped = pipelines_dir() / path.name
            # `pipeline: mfs.yaml` for the shipped mfs: relative paths start at the current folder
            hint = f"; the shipped pipeline of that name is `pipeline: {path.stem}`" if is_file(shipped) else ""
            raise PipelineError(f"pipeline file {path} does not exist{hint}")
        return path
    candidate = pipelines_dir() / f"{name_or_path}.yaml"
    if not is_file(candidate):
        names = [p.stem for p in sorted(pipelines_dir().glob("*.yaml"))]
        raise PipelineError(
            f"unknown pipeline {name_or_path!r}; known: {', '.join(names)} "
            f"(or give a path to a .yaml file){did_you_mean(name_or_path, names)}"
        )
    return candidate


def _step_entries(path: Path, entries: Any) -> list[tuple[str, dict[str, Any]]]:
    if not isinstance(entries, list) or not entries:
        raise PipelineError(f"pipeline {path}: 'steps' must be a non-empty list")
    steps = []
    for i, entry in enumerate(entries):
        if isinstance(entry, str):
            entry = {entry: {}}
        if not isinstance(entry, dict) or len(entry) != 1:
            raise PipelineError(f"pipeline {path}: steps[{i}] must be a step name or one 'name: {{settings}}' mapping")
        ((name, values),) = entry.items()
        if not isinstance(values, dict | None):
            raise PipelineError(f"pipeline {path}: steps[{i}].{name} must be a mapping of settings")
        steps.append((str(name), dict(values or {})))
    return steps


# Pipelines an ``extends`` chain may hold: the shipped ones chain two.
MAX_EXTENDS = 64


def _extended(path: Path, extends: str) -> Path:
    """The file a pipeline's ``extends`` names: a path (as `find` takes it), or a name: the
    pipeline of that name beside it, else the shipped one (a pipeline of one's own, kept with its
    manifests, writes ``extends: mfs`` as the shipped ones do)."""
    if "/" in extends:
        return find(extends)
    for parent in (path.parent / f"{extends}.yaml", pipelines_dir() / f"{extends}.yaml"):
        if is_file(parent):
            return parent
    names = sorted({p.stem for folder in (path.parent, pipelines_dir()) for p in folder.glob("*.yaml")} - {path.stem})
    raise PipelineError(
        f"pipeline {path}: extends {extends!r}, which is neither a pipeline beside it nor a shipped one "
        f"(`mfsgen pipelines list`){did_you_mean(extends, names)}"
    )


def read_pipeline(path: Path, permission: ImportPermission = NO_IMPORTS, _seen: tuple[Path, ...] = ()) -> PipelineFile:
    """Parse one pipeline file and the files it extends (settings are checked by :func:`resolve`);
    ``permission``: the modules whose ``module:Class`` steps may be imported to find their sections."""
    source = f"pipeline {path}"
    try:
        with open(path, "rb") as handle:
            raw = load_yaml(read_text(handle, source), source)
    except OSError as error:
        raise PipelineError(f"pipeline {path}: cannot be read: {error}") from error
    except YamlError as error:
        raise PipelineError(str(error)) from error
    if isinstance(raw, dict) and "inputs" in raw:
        raise PipelineError(
            f"pipeline {path}: is a manifest (it has 'inputs'), not a pipeline: run it as `mfsgen run {path}`; "
            "`pipeline:` and --pipeline name a pipeline (`mfsgen pipelines list`) or a file of 'steps'"
        )
    if not isinstance(raw, dict) or set(raw) - {"description", "extends", "steps", "settings"}:
        raise PipelineError(f"pipeline {path}: must be a mapping of 'description', 'extends', 'steps' and 'settings'")
    if "steps" not in raw and "extends" not in raw:
        raise PipelineError(f"pipeline {path}: needs 'steps' or 'extends'")
    base: tuple[tuple[str, dict[str, Any]], ...] = ()
    if "extends" in raw:
        parent = _extended(path, str(raw["extends"]))
        if parent.resolve() in _seen or parent.resolve() == path.resolve():
            raise PipelineError(f"pipeline {path}: 'extends' makes a cycle through {parent}")
        if len(_seen) >= MAX_EXTENDS:  # read recursively: a longer chain ran out of Python's stack
            raise PipelineError(f"pipeline {path}: 'extends' chains more than {MAX_EXTENDS} pipelines")
        base = read_pipeline(parent, permission, (*_seen, path.resolve())).steps
    steps = _step_entries(path, raw["steps"]) if "steps" in raw else [(n, dict(v)) for n, v in base]
    changes = raw.get("settings") or {}
    if not isinstance(changes, dict):
        raise PipelineError(f"pipeline {path}: 'settings' must map step names to settings")
    try:
        steps = _apply_sections(steps, changes, f"pipeline {path}", warn=False, permission=permission)
    except UnknownStep as error:
        raise PipelineError(f"pipeline {path}: {error}") from error
    return PipelineFile(path.stem, path, str(raw.get("description", "")).strip(), tuple(steps))


def section_of(entry: str, permission: ImportPermission = NO_IMPORTS) -> str:
    """The settings section of a step entry: its step's ``name`` (``module:Class`` entries too,
    imported when ``permission`` allows; ImportNotAllowed otherwise)."""
    try:
        return step_class(entry, permission).name
    except ImportNotAllowed:
        raise
    except UnknownStep:
        return entry  # reported by resolve, with the pipeline's name


def _merge(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """``override`` over ``base``, nested mappings merged key by key (depth.precomputed.pattern)."""
    out = dict(base)
    for key, value in override.items():
        out[key] = _merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) else value
    return out


def _assign(values: Mapping[str, Any], path: Sequence[str], value: Any) -> dict[str, Any]:
    """``values`` with the key at ``path`` set to ``value`` (it replaces what was there; the
    mappings on the way keep their other keys, one that is not a mapping yet becomes one)."""
    out = dict(values)
    head, *rest = path
    inner = out.get(head)
    out[head] = _assign(inner if isinstance(inner, Mapping) else {}, rest, value) if rest else value
    return out


def _apply_sections(
    steps: list[tuple[str, dict[str, Any]]],
    sections: Mapping[str, Any],
    where: str,
    warn: bool,
    permission: ImportPermission = NO_IMPORTS,
) -> list[tuple[str, dict[str, Any]]]:
    """Merge ``{section: settings}`` into the steps of those sections; a section naming no step of
    the pipeline is an error, or (``warn``: a manifest's) a warning."""
    if not sections:
        return steps  # listing a pipeline names no section: nothing to import
    names = [section_of(entry, permission) for entry, _ in steps]
    for section, values in sections.items():
        if section not in names:
            if not warn:
                raise PipelineError(
                    f"{where}: settings for {section!r}, which is not one of its steps "
                    f"({', '.join(names)}){did_you_mean(section, names)}"
                )
            log.warning("%s settings ignored: %s has no %s step", section, where, section)
            continue
        if not isinstance(values, Mapping):
            raise PipelineError(f"{where}: settings of {section!r} must be a mapping")
        i = names.index(section)
        steps[i] = (steps[i][0], _merge(steps[i][1], values))
    return steps


def parse_assignment(text: str, steps: Sequence[str] = ()) -> tuple[str, tuple[str, ...], Any]:
    """``synthesis.fill=black`` → ("synthesis", ("fill",), "black"), ``depth.precomputed.scale=0.5``
    → ("depth", ("precomputed", "scale"), 0.5) (a key of a mapping setting); the value is read as
    YAML. steps: the pipeline's step names, for the message of a ``--set STEP=VALUE``."""
    key, sep, value = text.partition("=")
    section, *path = key.strip().split(".")
    if not sep or not path or not all(path):
        top = ""
        if sep and not path and section in steps:  # `--set depth=...`: the step, not one of its settings
            top = f"; {section!r} is a step: set one of its settings, e.g. {section}.SETTING=VALUE"
        elif sep and not path:  # `--set seed=3`: a manifest key, which names no step
            top = f"; {section!r} names no step: a manifest key (seed, name) is set in the manifest"
        raise SettingsError(
            f"--set {text!r}: expected STEP.SETTING=VALUE, e.g. synthesis.fill=black (STEP.SETTING.KEY=VALUE "
            f"for one key of a mapping, e.g. depth.precomputed.scale=0.00390625){top}"
        )
    try:  # a manifest's checks: a value of nested aliases would take hours to check as a setting
        return section, tuple(path), load_yaml(value, "--set")
    except YamlError as error:
        cause = error.__cause__
        if not isinstance(cause, yaml.YAMLError):
            raise SettingsError(f"--set {text!r}: {error.problem}") from error
        problem = getattr(cause, "problem", None) or str(cause).splitlines()[0]  # one line, not the parser's excerpt
        raise SettingsError(
            f"--set {text!r}: the value is not valid YAML ({problem}); quote text with YAML's special characters"
        ) from error


def _typed_steps(
    pipeline: PipelineFile, merged: list[tuple[str, dict[str, Any]]], permission: ImportPermission
) -> tuple[ResolvedStep, ...]:
    resolved = []
    for entry, values in merged:
        try:
            cls = step_class(entry, permission)
        except UnknownStep as error:
            raise SettingsError(f"pipeline {pipeline.name}: {error}") from error
        try:
            check_code_settings(cls, values, permission)
        except UnknownStep as error:
            raise SettingsError(f"pipeline {pipeline.name}: {error}") from error
        try:
            settings_type = cls.settings_type(values)
        except ValueError as error:
            raise SettingsError(f"{cls.name}.{error}") from error
        resolved.append(ResolvedStep(cls.name, cls, build(settings_type, values, cls.name)))
    names = [step.name for step in resolved]
    if len(set(names)) != len(names):
        raise SettingsError(f"pipeline {pipeline.name}: a step appears twice ({', '.join(names)})")
    return tuple(resolved)


def check_order(steps: Sequence[ResolvedStep], pipeline: str) -> None:
    """Every step's needs are given by a step before it, the writer's by the last ones; a step
    whose output nothing after it reads is a mistake too (a depth step before a method that
    makes geometry without depth). Raises SettingsError naming the step."""
    given: set[str] = set()
    requirements = [step.step.requirements(step.settings) for step in steps]
    for i, (step, (needs, gives)) in enumerate(zip(steps, requirements, strict=True)):
        # a name beyond SAMPLE_FIELDS is an extension field of the user's own (Sample.extra)
        wrong = sorted(str(f) for f in (*needs, *gives) if f not in SAMPLE_FIELDS and not str(f).isidentifier())
        if wrong:
            raise SettingsError(f"{step.name}: declares {', '.join(wrong)}, which are neither sample fields nor identifiers")
        missing = [field for field in needs if field not in given]
        if missing:
            settable = [f"{s.name}.{s.step.gives_with[f]}" for f in missing for s in steps[:i] if f in s.step.gives_with]
            raise SettingsError(
                f"{step.name}: needs {', '.join(missing)}, which no step before it gives (pipeline {pipeline}: "
                f"{' -> '.join(s.name for s in steps)})" + (f"; set {', '.join(settable)}" if settable else "")
            )
        given |= set(gives)
    missing = [field for field in WRITER_NEEDS if field not in given]
    if missing:
        raise SettingsError(f"pipeline {pipeline}: no step gives {', '.join(missing)}, which the shard writer needs")
    for i, (step, (_, gives)) in enumerate(zip(steps, requirements, strict=True)):
        later = {field for needs, _ in requirements[i + 1 :] for field in needs} | set(WRITER_NEEDS)
        if gives and not set(gives) & later:
            raise SettingsError(f"{step.name}: gives {', '.join(gives)}, which no later step uses (pipeline {pipeline})")


def resolve(
    pipeline: PipelineFile,
    overrides: Mapping[str, Mapping[str, Any]],
    assignments: Sequence[str] = (),
    permission: ImportPermission = NO_IMPORTS,
) -> tuple[ResolvedStep, ...]:
    """Typed settings per step: the pipeline's, then the manifest's sections, then ``--set``.

    Raises SettingsError naming ``step.key`` for an unknown key, a wrong type or value, and the
    step whose needs nothing before it gives. Overrides of a step the pipeline does not have (a
    dataset manifest's ``depth:`` under ``--pipeline affine``) are left out, with a warning.
    ``module:Class`` steps are imported only when ``permission`` allows their module.
    """
    try:
        where = f"pipeline {pipeline.name}"
        merged = _apply_sections([(n, dict(v)) for n, v in pipeline.steps], overrides, where, warn=True, permission=permission)
        sections = [section_of(entry, permission) for entry, _ in merged]
    except (PipelineError, UnknownStep) as error:
        raise SettingsError(str(error)) from error
    given: dict[tuple[str, ...], str] = {}
    for text in assignments:
        section, path, value = parse_assignment(text, sections)
        key = (section, *path)
        # the last would win silently: a sweep's second value undoing its first, or a whole mapping
        # (depth.precomputed={...}) the key set in it before (depth.precomputed.scale)
        earlier = next((before for before in given if before[: len(key)] == key), None)
        if earlier is not None:
            again = "set twice" if earlier == key else f"set after {'.'.join(earlier)}, whose value it replaces"
            first = given[earlier]
            raise SettingsError(f"--set {text!r}: {'.'.join(key)} is {again} (--set {first!r} before it): give each key once")
        given[key] = text
        if section not in sections:
            manifest_only = (
                f"; {section} is a manifest section, not a step's: set it in the manifest (--n-jobs and --out for the usual two)"
                if section in ("executor", "output")
                else did_you_mean(section, sections)
            )
            raise SettingsError(
                f"--set {text!r}: {section!r} is not a step of pipeline {pipeline.name} ({', '.join(sections)}){manifest_only}"
            )
        i = sections.index(section)
        merged[i] = (merged[i][0], _assign(merged[i][1], path, value))
    steps = _typed_steps(pipeline, merged, permission)
    check_order(steps, pipeline.name)
    return steps
