"""`mfsgen models inspect --inpaint SPEC`: bind an inpainting graph with a spec and write the
manifest block it binds to."""

from __future__ import annotations

from pathlib import Path

import yaml

from mfsgen.common.yamlio import YamlError, load_yaml
from mfsgen.onnx.tensors import ModelSpecError
from mfsgen.synthesis.inpaint_model import InpaintModelSettings, load_inpaint_model


def inspect_inpainting(path: Path, spec_text: str) -> str:
    """The graph's tensors and a ready-to-paste ``synthesis:`` block, for ``spec_text`` (YAML or
    JSON: ``{normalisation: none, output_range: 0-1}``). Raises ModelSpecError naming the mismatch
    when the graph is not image + mask -> image under that spec."""
    try:
        spec = load_yaml(spec_text, "--inpaint")
    except YamlError as error:
        raise ModelSpecError(str(error)) from error
    if not isinstance(spec, dict):
        raise ModelSpecError(f"--inpaint must be a mapping of spec keys, got {spec!r}")
    model = load_inpaint_model(InpaintModelSettings(model=str(path), spec=spec), threads=1)
    lines = [
        f"{kind:<7} {tensor.name!r} {tensor.type} {tensor.shape}"
        for kind, values in (("input", model.session.get_inputs()), ("output", model.session.get_outputs()))
        for tensor in values
    ]
    block = {"synthesis": {"fill": "inpaint_model", "inpaint_model": {"model": str(path), "spec": model.bound.spec.to_dict()}}}
    return "\n".join([*lines, "", "# paste into the manifest:", yaml.safe_dump(block, sort_keys=False)])
