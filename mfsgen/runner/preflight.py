"""Checks of what a valid manifest needs from the machine: its input paths, an output folder that
overlaps none of them, its depth model and the network of a model fill.

`mfsgen validate` runs them after the schema check; a manifest can be well-formed and still
unrunnable here (a folder on another machine, a zoo model not pulled yet).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mfsgen.common import storage
from mfsgen.depth import zoo
from mfsgen.depth.builtin import BUILTIN
from mfsgen.depth.step import PRECOMPUTED
from mfsgen.runner.manifest import ResolvedManifest
from mfsgen.runner.safety import link_problems, output_problems
from mfsgen.shards.layout import OutputLayout


def problems(manifest: ResolvedManifest) -> list[str]:
    """What stops a resolved manifest (`mfsgen.runner.manifest.validate`) from running on this
    machine, one message per problem naming its key; empty when nothing does.

    Checks that every ``inputs[i].path`` exists (a local one relative to the current folder, as
    a run takes it; a URL through its fsspec backend, with the input's ``storage_options`` and
    the environment's credentials), that ``depth.model`` is the built-in model, precomputed
    maps, a pulled zoo model (in ``$MFSGEN_CACHE``) or an existing file, and that a model fill's ``synthesis.inpaint_model`` is
    a pulled zoo inpainting model or an existing file. An ``output.dir`` that a run would refuse
    (`mfsgen.runner.safety.output_problems`: it overlaps an input, or is ``/``, home or the
    current folder; `link_problems`: a file or folder a run writes there is a symbolic link) is
    reported too.
    """
    found = []
    if manifest.output.dir is not None:
        found += [f"output.dir: {problem}" for problem in output_problems(manifest.inputs, manifest.output.dir)]
        found += [f"output.dir: {problem}" for problem in link_problems(OutputLayout(manifest.output.dir))]
    for i, source in enumerate(manifest.inputs):
        location = source["path"]
        if storage.is_local(location):
            path = storage.local_path(location).expanduser()
            if not path.exists():
                found.append(f"inputs[{i}].path: {path} does not exist (relative paths start at {Path.cwd()})")
            continue
        try:
            reachable = storage.Storage.of([(location, source.get("storage_options"))]).exists(location)
        except Exception as error:  # fsspec backends raise their own types (credentials, network)
            found.append(f"inputs[{i}].path: cannot check {location}: {error}")
            continue
        if not reachable:
            found.append(f"inputs[{i}].path: {location} does not exist")
    # pipelines of methods that need no depth have no depth step
    model = manifest.settings("depth").model if manifest.has_step("depth") else BUILTIN
    if model in zoo.ZOO:
        if not zoo.model_file(model).is_file():
            found.append(f"depth.model: {zoo.not_available(zoo.ZOO[model], zoo.model_file(model))}")
    elif model not in (BUILTIN, PRECOMPUTED) and not Path(model).expanduser().is_file():
        found.append(f"depth.model: {zoo.unknown_model(model, 'depth')}")
    if manifest.has_step("synthesis"):
        found.extend(_inpaint_model_problems(manifest.as_dict()["synthesis"]))
    return found


def _inpaint_model_problems(synthesis: dict[str, Any]) -> list[str]:
    """The model fill's network (``synthesis.inpaint_model``, short or long form) not pulled or missing."""
    section = synthesis.get("inpaint_model")
    model = section.get("model") if isinstance(section, dict) else section
    if synthesis.get("fill") != "inpaint_model" or not model:
        return []
    where = "synthesis.inpaint_model"
    if model in zoo.INPAINT_ZOO:
        path = zoo.model_file(model)
        if not path.is_file():
            return [f"{where}: {zoo.not_available(zoo.INPAINT_ZOO[model], path)}"]
    elif not Path(model).expanduser().is_file():
        return [f"{where}: {zoo.unknown_model(model, 'inpaint')}"]
    return []
