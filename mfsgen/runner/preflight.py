"""Checks of what a valid manifest needs from the machine: its input paths and what they list, an
output folder that overlaps none of them, and what each step checks (`Step.problems`: its depth
model, the network of a model fill).

`mfsgen validate` runs them after the schema check; a manifest can be well-formed and still
unrunnable here (a folder on another machine, a zoo model not pulled yet).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mfsgen.common import storage
from mfsgen.common.jsonio import load_json
from mfsgen.common.steps import StartUpError, StepResources
from mfsgen.runner.early import glob_hint, left_out_hints, shard_size_warning, split_folders, splits_hints
from mfsgen.runner.executors import ExecutorError, effective_jobs, executor_class, network_threads
from mfsgen.runner.manifest import ResolvedManifest, dump
from mfsgen.runner.run import cache_dirs, models_problem, resume_problem, settings_warnings
from mfsgen.runner.safety import UnsafeOutputError, check_shared_cache, link_problems, output_problems, unowned_problem
from mfsgen.shards.layout import OutputLayout
from mfsgen.sources.listing import (
    IMAGE_EXTENSIONS,
    LIST_SUFFIXES,
    IngestError,
    InputImage,
    hidden_files,
    list_inputs,
    pattern_hint,
)


@dataclass(frozen=True)
class InputCount:
    """What one manifest input lists, before any image is read: its entries and, by reason code,
    those the listing already rules out (``list.missing``, ``list.escapes_root``...)."""

    where: str  # ``inputs[0]``
    source: Mapping[str, Any]
    entries: int = 0
    failures: Counter[str] = field(default_factory=Counter)
    error: str | None = None  # the source cannot be listed at all
    left_out: tuple[str, ...] = ()  # what a local folder's walk leaves out that was likely meant (`left_out_hints`)
    repeated: int = 0  # images an input before it lists too, which the run makes once (photos/, photos/sub/)
    first_failure: str | None = None  # the first entry ruled out and why: ``'a.jpg', file not found``
    hidden: int = 0  # files a local folder's walk passes over as hidden (``._IMG_1.jpg``, ``.thumbnails/``, ``@eaDir/``)
    # a folder's images by the split its sub-folders name (``train2017/``, ``val/``): `split_folders`
    splits: Counter[str] = field(default_factory=Counter)

    def _hints(self) -> str:
        hints = list(self.left_out)
        if self.repeated:
            hints.append(f"{self.repeated} of them listed by an input before it too, made once (as that input's)")
        if self.hidden:
            hints.append(
                f"{self.hidden} hidden files passed over (names starting with '.', as macOS's ._*, __MACOSX/ and @eaDir/)"
            )
        hints += splits_hints(self.splits)
        return "".join(f"; {hint}" for hint in hints)

    def line(self) -> str:
        """``inputs[0] photos/: 12 images, 2 ruled out by listing (list.missing 2); first ruled out: 'a.jpg', file not found``"""
        if self.error is not None:
            return f"{self.where} {self.source['path']}: cannot be listed: {self.error}"
        failed = sum(self.failures.values())
        codes = ", ".join(f"{code} {n}" for code, n in self.failures.most_common())
        ruled_out = f", {failed} ruled out by listing ({codes})" if failed else ""
        first = f"; first ruled out: {self.first_failure}" if failed else ""
        return f"{self.where} {self.source['path']}: {self.entries - failed} images{ruled_out}{self._hints()}{first}"

    def problem(self) -> str | None:
        """Why this input gives a run nothing to do, else None."""
        if self.error is not None:
            return f"{self.where}.path: {self.error}"
        is_list = str(self.source["path"]).lower().endswith(LIST_SUFFIXES)
        if self.entries == 0:
            if "glob" in self.source:
                # shells expand '{jpg,png}'; pathlib's glob matches the braces themselves
                return (
                    f"{self.where}.glob: {self.source['glob']!r} matched nothing in {self.source['path']}"
                    f"{glob_hint(self.source['glob'], str(self.source['path']))}{self._hints()}"
                )
            what = "the list has no entries" if is_list else f"no file ends in {' '.join(IMAGE_EXTENSIONS)}"
            return f"{self.where}.path: {self.source['path']} lists no images ({what}){self._hints()}"
        if sum(self.failures.values()) == self.entries:
            codes = ", ".join(f"{code} {n}" for code, n in self.failures.most_common())
            hint = ""
            if "list.escapes_root" in self.failures and is_list:
                hint = "; relative entries are taken from `root` (default: the list's folder), absolute ones need none"
            elif "list.escapes_root" in self.failures:
                hint = "; a folder's links must lead inside it: list their absolute paths in a .txt to follow them"
            return (
                f"{self.where}: every one of its {self.entries} entries fails before any image is read "
                f"({codes}){hint}; first ruled out: {self.first_failure}"
            )
        return None


def count_inputs(manifest: ResolvedManifest, listed: list[InputImage] | None = None) -> list[InputCount]:
    """Each input's entries and listing failures (`InputCount`), read as a run lists them
    (``mfsgen.sources.listing``) but without reading any image; inputs whose path does not exist
    are left out (`problems` names them). ``listed`` gets the images listed."""
    counts = []
    earlier: set[str] = set()  # the images of the inputs before, as `list_inputs` tells them apart
    for i, source in enumerate(manifest.inputs):
        where, path = f"inputs[{i}]", source["path"]
        if storage.is_local(path) and not storage.local_path(path).exists():
            continue
        prefixes = [(source[key], source.get("storage_options")) for key in ("path", "root") if key in source]
        try:
            images = list_inputs([source], store=storage.Storage.of(prefixes))
        except IngestError as error:
            counts.append(InputCount(where, source, error=str(error)))
            continue
        except Exception as error:  # fsspec backends raise their own types (credentials, network)
            counts.append(InputCount(where, source, error=f"cannot list {path}: {error}"))
            continue
        found = {_identity(image) for image in images if not image.error_code}
        counts.append(_count(where, source, images, repeated=len(found & earlier)))
        earlier |= found
        if listed is not None:
            listed += images
    return counts


def _identity(image: InputImage) -> str:
    """What tells an image apart from the others a run lists: its real path, or its URL."""
    return os.path.realpath(image.path) if storage.is_local(image.path) else image.path


def _count(where: str, source: Mapping[str, Any], images: Sequence[InputImage], repeated: int = 0) -> InputCount:
    """The `InputCount` of input ``where`` that lists ``images``, ``repeated`` of them listed by
    an input before it."""
    return InputCount(
        where,
        source,
        len(images),
        Counter(image.error_code for image in images if image.error_code),
        repeated=repeated,
        first_failure=next((f"{image.source!r}, {image.error}" for image in images if image.error_code), None),
        left_out=tuple(left_out_hints(source)),
        hidden=hidden_files(source),
        splits=split_folders(source, images),
    )


def check(manifest: ResolvedManifest, overwrite: bool | None = None) -> tuple[str, list[str]]:
    """``mfsgen validate`` (and ``run --dry-run``): the text it prints (the pipeline's steps, what
    each input lists, the resolved manifest as `dump` writes it) and the manifest's `problems`.
    overwrite: ``run --dry-run``'s --overwrite (None for validate, which has none): without it,
    an output folder the run refuses to resume is one more problem, as the run itself would stop."""
    listed: list[InputImage] = []
    counts = count_inputs(manifest, listed)
    lines = [f"# pipeline {manifest.pipeline}: {' -> '.join(step.name for step in manifest.steps)}"]
    lines += [f"# {count.line()}" for count in counts]
    shards = shard_size_warning(
        sum(count.entries for count in counts), manifest.output.samples_per_shard, effective_jobs(manifest.executor)
    )
    lines += [] if shards is None else [f"# {shards}"]
    lines += [f"# {warning}" for warning in settings_warnings(manifest)]
    lines += _output_note(manifest)
    lines.append(_threads_note(manifest))
    refusal = _resume_refusal(manifest) if overwrite is False else None
    found = problems(manifest, counts) + ([] if refusal is None else [f"output.dir: {refusal}"])
    digests: dict[str, str] = {}
    found += [] if found else start_up_problems(manifest, listed, digests)
    models = _models_refusal(manifest, digests)
    if models is not None and overwrite is None:  # as the resume refusal: validate notes it, --dry-run fails
        lines.append(f"# output.dir {models}")
    elif models is not None and overwrite is False:
        found.append(f"output.dir: {models}")
    return "\n".join(lines) + "\n" + dump(manifest), found


def _threads_note(manifest: ResolvedManifest) -> str:
    """The thread count ONNX Runtime gets in every process: a setting, not the cores, because the
    networks' floats depend on it (`network_threads`)."""
    threads = network_threads(manifest.executor)
    return (
        f"# ONNX Runtime: {threads} thread{'s' * (threads > 1)} in every process (executor.threads; null: 1), "
        "whatever n_jobs and the cores: the networks' last bits depend on it, so resume a run with the same count"
    )


def _output_note(manifest: ResolvedManifest) -> list[str]:
    """A line when ``output.dir`` is not set (`mfsgen run` then needs --out) or a local one holds a
    run that this manifest's may not go on with (`_resume_refusal`), which `mfsgen run` refuses
    unless --overwrite replaces it (neither is a problem of validate's: a run with --out or
    --overwrite goes ahead)."""
    if manifest.output.dir is None:
        return ["# output.dir is not set: `mfsgen run` needs --out DIR"]
    refusal = _resume_refusal(manifest)
    return [] if refusal is None else [f"# output.dir {refusal}"]


def _recorded_run(manifest: ResolvedManifest) -> tuple[OutputLayout, Any] | None:
    """The local ``output.dir`` and what its run.json records (None for one that cannot be read),
    or None where there is no run.json."""
    if manifest.output.dir is None:
        return None
    layout = OutputLayout(manifest.output.dir)
    if not layout.is_local or not layout.storage.exists(layout.run_marker):
        return None
    try:
        return layout, load_json(layout.storage.read_text(layout.run_marker))
    except (OSError, ValueError):
        return layout, None


def _resume_refusal(manifest: ResolvedManifest) -> str | None:
    """Why `mfsgen run` without --overwrite refuses the local ``output.dir``: it holds a run this
    manifest's may not go on with (`mfsgen.runner.run.resume_problem`); None when it does not."""
    found = _recorded_run(manifest)
    if found is None:
        return None
    layout, recorded = found
    problem: str | None = "holds a run of a different manifest"  # a run.json that is no record mfsgen writes, too
    if isinstance(recorded, dict):
        problem = resume_problem(recorded, manifest, network_threads(manifest.executor), layout)
    if problem is None:
        return None
    return f"{layout.root} {problem}: `mfsgen run` refuses it; add --overwrite to replace it, or choose another --out"


def _models_refusal(manifest: ResolvedManifest, digests: Mapping[str, str]) -> str | None:
    """Why `mfsgen run` refuses to resume the local ``output.dir`` with the networks of these file
    digests (`mfsgen.runner.run.models_problem`: a model file replaced at its path); else None."""
    found = _recorded_run(manifest)
    if found is None or not digests or not isinstance(found[1], dict):
        return None
    problem = models_problem(found[1], digests)
    return None if problem is None else f"{found[0].root} {problem}: `mfsgen run` refuses it"


def problems(manifest: ResolvedManifest, counts: list[InputCount] | None = None) -> list[str]:
    """What stops a resolved manifest (`mfsgen.runner.manifest.validate`) from running on this
    machine, one message per problem naming its key; empty when nothing does.

    Checks that every ``inputs[i].path`` exists (a local one relative to the current folder, as
    a run takes it; a URL through its fsspec backend, with the input's ``storage_options`` and
    the environment's credentials), and what each step checks of its settings (`Step.problems`:
    ``depth.model`` pulled or an existing file, a model fill's ``synthesis.inpaint_model``
    likewise). An ``output.dir`` that a run would refuse
    (`mfsgen.runner.safety.output_problems`: it overlaps an input, or is ``/``, home or the
    current folder; `link_problems`: a file or folder a run writes there is a symbolic link) is
    reported too, and so is an input that lists no image, or only entries the listing rules out
    (`InputCount.problem`; ``counts``: `count_inputs`' result, if already made).
    """
    found = []
    if manifest.output.dir is not None:
        found += [f"output.dir: {problem}" for problem in output_problems(manifest.inputs, manifest.output.dir)]
        layout = OutputLayout(manifest.output.dir)
        found += [f"output.dir: {problem}" for problem in link_problems(layout)]
        unowned = unowned_problem(layout) if layout.is_local else None
        found += [] if unowned is None else [f"output.dir: {unowned}"]
    for i, source in enumerate(manifest.inputs):
        location = source["path"]
        if storage.is_local(location):
            path = storage.local_path(location)
            if not path.exists():
                found.append(
                    f"inputs[{i}].path: {path} does not exist (relative paths start at {Path.cwd()}){pattern_hint(location)}"
                )
            continue
        try:
            reachable = storage.Storage.of([(location, source.get("storage_options"))]).exists(location)
        except Exception as error:  # fsspec backends raise their own types (credentials, network)
            found.append(f"inputs[{i}].path: cannot check {location}: {error}")
            continue
        if not reachable:
            found.append(f"inputs[{i}].path: {location} does not exist")
    for count in count_inputs(manifest) if counts is None else counts:
        problem = count.problem()
        if problem is not None:
            found.append(problem)
    for step in manifest.steps:
        found += step.step.problems(step.settings)
        for purpose, folder in step.step.caches(step.settings).items():  # one shared by runs, as a run checks it
            try:
                check_shared_cache(folder, purpose, manifest.output.dir or ".") if folder is not None else None
            except UnsafeOutputError as error:
                found.append(f"{step.name}.cache_dir: {error}")
    try:  # a backend of one's own (allowed by now): imported as a run imports it
        executor_class(manifest.executor.backend)
    except ExecutorError as error:
        found.append(str(error))
    return found


def start_up_problems(
    manifest: ResolvedManifest, inputs: Sequence[InputImage] = (), digests: dict[str, str] | None = None
) -> list[str]:
    """What each step's start-up refuses (`Step.start_up`, as a run does before any image: a
    model file that is no ONNX model, a spec that does not fit its graph; given the ``inputs``
    listed, a precomputed pattern that finds none of their files), one message per step; the
    sessions it made are let go. ``digests`` gets the SHA-256 of each network loaded."""
    resources = StepResources(
        run_name=manifest.name,
        seed=manifest.seed,
        threads=network_threads(manifest.executor),
        inputs=tuple(inputs),
        settings={step.name: step.settings for step in manifest.steps},
        cache_dirs=cache_dirs(manifest, OutputLayout(manifest.output.dir or ".")),  # named, not made
        storage=storage.DEFAULT,
    )
    found = []
    for step in manifest.steps:
        try:
            step.step.start_up(step.settings, resources)
        except StartUpError as error:
            found.append(str(error))
        except (ValueError, OSError) as error:  # what a run prints in one line too (a zoo file's checksum)
            found.append(f"{step.name}: {error}")
    resources.release()
    if digests is not None:
        digests.update(resources.model_digests)
    return found
