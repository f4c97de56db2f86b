"""Checks of what a valid manifest needs from the machine: its input paths, an output folder that
overlaps none of them, and what each step checks (`Step.problems`: its depth model, the network
of a model fill).

`mfsgen validate` runs them after the schema check; a manifest can be well-formed and still
unrunnable here (a folder on another machine, a zoo model not pulled yet).
"""

from __future__ import annotations

from pathlib import Path

from mfsgen.common import storage
from mfsgen.runner.manifest import ResolvedManifest
from mfsgen.runner.safety import link_problems, output_problems
from mfsgen.shards.layout import OutputLayout


def problems(manifest: ResolvedManifest) -> list[str]:
    """What stops a resolved manifest (`mfsgen.runner.manifest.validate`) from running on this
    machine, one message per problem naming its key; empty when nothing does.

    Checks that every ``inputs[i].path`` exists (a local one relative to the current folder, as
    a run takes it; a URL through its fsspec backend, with the input's ``storage_options`` and
    the environment's credentials), and what each step checks of its settings (`Step.problems`:
    ``depth.model`` pulled or an existing file, a model fill's ``synthesis.inpaint_model``
    likewise). An ``output.dir`` that a run would refuse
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
    for step in manifest.steps:
        found += step.step.problems(step.settings)
    return found
