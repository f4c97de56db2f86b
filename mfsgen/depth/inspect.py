"""Inspect an ONNX model: signature, size, digest, whether normalisation is baked in, and the
spec that would fit it (`spec_yaml` writes it as a block to paste into a manifest)."""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from mfsgen.common.confined import sha256_file
from mfsgen.common.constants import IMAGENET_MEAN, IMAGENET_STD
from mfsgen.depth import zoo
from mfsgen.depth.spec import image_like, stereo_message
from mfsgen.onnx.download import external_data_files, not_a_model_file
from mfsgen.onnx.tensors import TensorSignature, layout_of, several_channels


class NotADepthModelError(ValueError):
    """The graph cannot be a monocular depth model (e.g. two image inputs: a stereo network)."""


def _value_type(value: onnx.ValueInfoProto) -> str:
    # The same spelling as onnxruntime's NodeArg.type: tensor(float), tensor(float16), ...
    name = onnx.helper.tensor_dtype_to_string(value.type.tensor_type.elem_type)
    return f"tensor({name.removeprefix('TensorProto.').lower()})"


def _value_shape(value: onnx.ValueInfoProto) -> tuple[int | str | None, ...]:
    dims = value.type.tensor_type.shape.dim
    return tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in dims)


_REFERENCE_VECTORS = {
    "imagenet mean": np.array(IMAGENET_MEAN),
    "imagenet std": np.array(IMAGENET_STD),
    "half": np.array((0.5, 0.5, 0.5)),
}


def _match_constant(values: np.ndarray) -> tuple[str, float] | None:
    """('imagenet mean' | 'imagenet std' | 'half', input scale 1 or 255) for a 3-vector, else None."""
    flat = values.astype(np.float64).ravel()
    if flat.size != 3:
        return None
    for name, ref in _REFERENCE_VECTORS.items():
        for scale in (1.0, 255.0):
            for candidate in (ref * scale, 1 / (ref * scale)):  # Div by std, or Mul by 1/std
                if np.allclose(flat, candidate, rtol=0.01):
                    return name, scale
    return None


# Nodes that pass a constant's values on unchanged but for their shape or precision: an export
# without constant folding reshapes a [3] mean with Unsqueeze, a float16 conversion may Cast it.
_SAME_VALUES = ("Cast", "Unsqueeze", "Reshape", "Squeeze", "Identity", "Flatten")


def _baked_normalisation(graph: onnx.GraphProto, input_name: str, hops: int = 8) -> list[dict[str, Any]]:
    """Sub/Div/Mul/Add nodes near the input whose constant operand looks like a normalisation."""
    constants: dict[str, np.ndarray] = {t.name: onnx.numpy_helper.to_array(t) for t in graph.initializer if _small(t)}
    for node in graph.node:  # in topological order, so a constant is known before the nodes it feeds
        if node.op_type == "Constant":
            for attribute in node.attribute:
                if attribute.name == "value" and _small(attribute.t):
                    constants[node.output[0]] = onnx.numpy_helper.to_array(attribute.t)
        elif node.op_type in _SAME_VALUES and node.input and node.input[0] in constants:
            constants[node.output[0]] = constants[node.input[0]]
    frontier, seen, found = {input_name}, set(), []
    for _ in range(hops):
        following = set()
        for node in graph.node:
            if id(node) in seen or not frontier.intersection(node.input):
                continue
            seen.add(id(node))
            following.update(node.output)
            if node.op_type in ("Sub", "Div", "Mul", "Add"):
                for operand in node.input:
                    match = _match_constant(constants[operand]) if operand in constants else None
                    if match:
                        name, scale = match
                        label = node.name or node.op_type
                        found.append({"node": label, "op": node.op_type, "matches": name, "input_scale": scale})
        frontier = following
    return found


def _small(tensor: onnx.TensorProto) -> bool:
    count = int(np.prod(tensor.dims)) if tensor.dims else 1
    return count <= 16 and tensor.data_location != onnx.TensorProto.EXTERNAL


def _load(path: Path) -> onnx.ModelProto:
    """The model at ``path`` without its external data; ValueError for a file that holds none."""
    problem = not_a_model_file(path)  # onnx reads an empty file as a model without a graph
    if problem is not None:
        raise ValueError(problem)
    try:
        return onnx.load(str(path), load_external_data=False)
    except Exception as error:  # onnx raises DecodeError/RuntimeError variants for bad files
        raise ValueError(f"{path} is not a readable ONNX model: {error}") from error


def inspect_model(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A JSON-able description of an ONNX model: inputs, outputs, shapes, size, SHA-256, and a
    guess of whether normalisation is baked into the graph (Sub/Div by ImageNet mean/std or 0.5
    right after the input), with the spec that would fit.
    """
    path = Path(path)
    model = _load(path)
    graph = model.graph
    initialisers = {t.name for t in graph.initializer}
    inputs = [v for v in graph.input if v.name not in initialisers]
    signatures = [TensorSignature(v.name, _value_type(v), _value_shape(v)) for v in inputs]
    stereo = stereo_message(signatures)
    if stereo is not None:
        raise NotADepthModelError(f"{path}: {stereo}")

    def describe(value: onnx.ValueInfoProto) -> dict[str, Any]:
        return {"name": value.name, "type": _value_type(value), "shape": list(_value_shape(value))}

    images = [v for v, t in zip(inputs, signatures, strict=True) if image_like(t)]
    evidence = _baked_normalisation(graph, images[0].name) if len(images) == 1 else []
    kinds = {e["matches"] for e in evidence}
    baked = "imagenet" if kinds & {"imagenet mean", "imagenet std"} else ("half" if "half" in kinds else None)
    input_range = None
    if evidence:
        input_range = "0-255" if any(e["input_scale"] == 255.0 for e in evidence) else "0-1"
    suggestion = None
    if baked is not None:
        suggestion = "raw255" if input_range == "0-255" else "none"
    output_signatures = [TensorSignature(v.name, _value_type(v), _value_shape(v)) for v in graph.output]
    digest = sha256_file(path)
    entry = next((e for e in zoo.ZOO.values() if e.sha256 == digest), None)
    spec, notes = _suggest_spec(graph, signatures, output_signatures, suggestion)
    if entry is not None and spec is not None:
        spec, notes = _zoo_spec(entry, spec, output_signatures[0].name)
    external = _external_data(model, path.parent)
    notes += _external_notes(external)
    return {
        "path": str(path),
        "sha256": digest,
        "zoo_entry": None if entry is None else entry.name,
        "size_bytes": path.stat().st_size,
        "ir_version": model.ir_version,
        "opsets": {imp.domain or "ai.onnx": imp.version for imp in model.opset_import},
        "producer": f"{model.producer_name} {model.producer_version}".strip(),
        "inputs": [describe(v) for v in inputs],
        "outputs": [describe(v) for v in graph.output],
        "nodes": len(graph.node),
        "external_data": external,
        "normalisation_baked": baked is not None,
        "baked_normalisation": baked,
        "baked_input_range": input_range,
        "normalisation_evidence": evidence,
        "suggested_normalisation": suggestion,
        "dynamic_size": spec is not None and spec["size"]["policy"] == "multiple",
        "suggested_spec": spec,
        "notes": notes,
    }


def _external_data(model: onnx.ModelProto, folder: Path) -> list[dict[str, Any]]:
    """The files beside the model that hold its weights (external data: Depth Pro's
    ``model.onnx_data``), each with its size in bytes (None: the file is not there)."""
    found = []
    for location in external_data_files(model):
        file = folder / location
        found.append({"file": location, "bytes": file.stat().st_size if file.is_file() else None})
    return found


def _external_notes(external: list[dict[str, Any]]) -> list[str]:
    """What the external data files mean for a run: they must stay beside the model, and the
    model's SHA-256 a run records covers them (:func:`mfsgen.onnx.download.model_digest`)."""
    if not external:
        return []
    sizes = ["missing" if e["bytes"] is None else f"{e['bytes']:,} bytes" for e in external]
    files = ", ".join(f"{e['file']!r} ({size})" for e, size in zip(external, sizes, strict=True))
    return [
        f"the weights are in external data beside the model: {files}; keep them in its folder under these names "
        "(ONNX Runtime reads them from there); the SHA-256 above is the .onnx file's alone, runs record one of "
        "the model and these files together"
    ]


def _zoo_spec(entry: zoo.ZooEntry, suggested: dict[str, Any], first_output: str) -> tuple[dict[str, Any], list[str]]:
    """The spec of the zoo entry whose published SHA-256 the file has, and a note saying so:
    what the graph cannot tell (output kind, normalisation outside it, Metric3D's padding and
    focal length) is the entry's, checked against its exporter. The tensor names and layout the
    entry leaves to the graph are the graph's (``suggested``: the spec read from it; an entry
    without ``output`` reads the first)."""
    names = {"input": suggested["input"], "output": first_output, "layout": suggested["layout"]}
    return {**names, **copy.deepcopy(dict(entry.spec))}, [
        f"this file is the zoo's {entry.name} ({entry.description}): its SHA-256 is the one published for it, "
        f"so the spec is the zoo entry's; to use it by name, copy it to {zoo.model_file(entry.name)} and run "
        f"mfsgen models pull {entry.name}"
    ]


def _patch_size(graph: onnx.GraphProto) -> int | None:
    """The patch size of a ViT-style graph (a Conv with kernel = stride, or SpaceToDepth), or None."""
    for node in graph.node:
        attributes = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "SpaceToDepth" and attributes.get("blocksize", 0) > 2:
            return int(attributes["blocksize"])
        kernel, strides = attributes.get("kernel_shape"), attributes.get("strides")
        if node.op_type == "Conv" and kernel and list(kernel) == list(strides or []) and kernel[0] > 2:
            return int(kernel[0])
    return None


def _single_value(tensor: TensorSignature) -> bool:
    """A scalar (or all-ones shape) input that ``spec.extra_inputs`` can feed a constant."""
    return all(isinstance(d, int) and d == 1 for d in tensor.shape)


# Words in an output's name: a depth map's, and those of a map exported beside the depth
# (UniDepth's and Metric3D's confidence, an uncertainty's sigma or std, a validity mask).
_DEPTH_WORDS = ("depth", "disp")
_AUXILIARY_WORDS = ("conf", "uncert", "sigma", "mask", "std")


def _one_value(tensor: TensorSignature) -> bool:
    """An output with one value per image ([N] or [N, 1]), such as a focal length."""
    dims = [d if isinstance(d, int) and d > 0 else None for d in tensor.shape]
    return len(dims) <= 2 and all(d in (None, 1) for d in dims[1:])


def _name_rank(tensor: TensorSignature) -> int:
    """0 for a name that says depth, 2 for one that says confidence/uncertainty/mask, else 1."""
    name = tensor.name.lower()
    if any(word in name for word in _AUXILIARY_WORDS):
        return 2
    return 0 if any(word in name for word in _DEPTH_WORDS) else 1


def _chosen_map(outputs: list[TensorSignature]) -> tuple[TensorSignature, list[str]]:
    """The output the spec should read: of those with one map per image, the first whose name
    says depth, else one whose name does not say confidence (the first output when none is one
    map); with notes when the first output has several channels or several outputs are maps."""
    first = outputs[0]
    maps = [t for t in outputs if not several_channels(t) and not _one_value(t)]
    chosen = min(maps, key=_name_rank) if maps else first  # min keeps the first of equal ranks
    notes = []
    if several_channels(first) and chosen is not first:
        notes.append(
            f"the first output {first.name!r} {list(first.shape)} has several channels: the spec reads "
            f"{chosen.name!r} {list(chosen.shape)}, an output with one map per image"
        )
    if len(maps) > 1:
        names = ", ".join(repr(t.name) for t in maps)
        reason = (
            "its name says depth"
            if _name_rank(chosen) == 0
            else "the first of them"
            if chosen is maps[0]
            else "the first whose name says no confidence, uncertainty or mask"
        )
        notes.append(
            f"outputs {names} are each one map per image: the spec reads {chosen.name!r} ({reason}); if another is "
            "the depth (a confidence or uncertainty map beside it makes wrong disparities), set output: to it"
        )
    return chosen, notes


def _suggest_output(outputs: list[TensorSignature]) -> tuple[str, str | None, list[str]]:
    """The output the spec should read (`_chosen_map`), the output with one value per image
    named as a focal length (Depth Pro's ``focallength_px``; None: none), and notes on them and
    on the other outputs that give one value per image."""
    first = outputs[0]
    if len(first.shape) == 4 and first.shape[3] == 3:
        return (
            first.name,
            None,
            [
                f"output {first.name!r} {list(first.shape)} is a point map: the spec needs points "
                "(its mask and scale outputs) and output_kind depth or metric_depth (docs/depth.md)"
            ],
        )
    chosen, notes = _chosen_map(outputs)
    focal = None
    for value in outputs:
        if value is chosen or not _one_value(value):
            continue
        if focal is None and "focal" in value.name.lower():
            focal = value.name
            notes.append(
                f"output {value.name!r} {list(value.shape)} is one value per image named as a focal length: the spec "
                f"reads it as focal_output, so output_kind is metric_depth (Depth Pro's focallength_px: pixels at "
                f"the input's scale, with {chosen.name!r} in metres); check the model card"
            )
        else:
            notes.append(
                f"output {value.name!r} {list(value.shape)} is one value per image: if it is a focal length in "
                f"pixels (Depth Pro's focallength_px), set output_kind: metric_depth and focal_output: {value.name}"
            )
    return chosen.name, focal, notes


def _layout_guess_note(tensor: TensorSignature) -> str:
    """Why the spec's layout nchw is a guess for an image input whose shape shows no 3 channels."""
    return (
        f"the input {tensor.name!r} {list(tensor.shape)} does not show where its 3 channels are, so the spec's "
        "layout nchw (channels first, [N, 3, H, W]: PyTorch exports) is a guess; set layout: nhwc if the model "
        "takes channels last ([N, H, W, 3]: TensorFlow exports, or a graph whose first node is a Transpose "
        "with perm [0, 3, 1, 2])"
    )


def _suggest_spec(
    graph: onnx.GraphProto, inputs: list[TensorSignature], outputs: list[TensorSignature], normalisation: str | None
) -> tuple[dict[str, Any] | None, list[str]]:
    """The `ModelSpec` dict that fits the graph (None when no spec can), and notes on what had to
    be guessed."""
    images = [t for t in inputs if image_like(t)]
    others = [t for t in inputs if t not in images]
    # a uint8 input takes the pixels as they are, the one normalisation the loader lets it have
    uint8 = len(images) == 1 and images[0].type == "tensor(uint8)"
    notes: list[str] = []
    spec: dict[str, Any] = {"normalisation": "raw255" if uint8 else normalisation or "imagenet", "output_kind": "inverse_depth"}
    if uint8:
        notes.append("the input is uint8: it takes RGB in 0-255 as it is (normalisation raw255)")
    elif normalisation is None:
        notes.append(
            "no normalisation found in the graph: the spec says imagenet (most networks); use half or "
            "none if the model card says so"
        )
    notes.append(
        "output_kind cannot be read from a graph: inverse_depth suits MiDaS/DPT/Depth Anything; use metric_depth "
        "for metric models (metres: Depth Anything V2 metric, Metric3D, Depth Pro), depth for relative depth, "
        "disparity for pixel disparity"
    )
    if len(images) != 1 or not all(_single_value(t) for t in others):
        names = ", ".join(f"{t.name!r} {list(t.shape)}" for t in inputs) or "none"
        notes.append(f"the graph's inputs ({names}) are not one 4-D image batch: it is not usable as a depth model")
        return None, notes
    tensor = images[0]
    spec["input"] = tensor.name
    for other in others:
        notes.append(
            f"the graph also takes {other.name!r} ({other.type} {list(other.shape)}): the spec needs "
            f"extra_inputs: {{{other.name}: VALUE}}, a constant from the exporter's documentation"
        )
    if outputs:
        spec["output"], focal, output_notes = _suggest_output(outputs)
        if focal is not None:
            spec.update(output_kind="metric_depth", focal_output=focal)
        notes += output_notes
    shape = [d if isinstance(d, int) and d > 0 else None for d in tensor.shape]
    layout = layout_of(shape)
    if layout is None:  # the run refuses such an input without a layout, so the spec states one
        layout = "nchw"
        notes.append(_layout_guess_note(tensor))
    spec["layout"] = layout
    height, width = (shape[2], shape[3]) if layout == "nchw" else (shape[1], shape[2])
    if height is not None and width is not None:
        spec["size"] = {"policy": "fixed", "size": [width, height]}
    else:
        patch = _patch_size(graph)
        multiple, short_side = (patch, 518 if patch == 14 else 384) if patch else (32, 384)
        spec["size"] = {"policy": "multiple", "short_side": short_side, "multiple": multiple}
        found = f"patch size {patch} found in the graph" if patch else "no patch size found, 32 fits CNN strides"
        notes.append(
            f"the input has a dynamic height/width, so the spec needs size: suggested shorter side "
            f"{short_side} rounded to multiples of {multiple} ({found}); use the resolution the model was "
            "trained at"
        )
    return spec, notes


def inspect_lines(path: Path, as_json: bool = False) -> Iterator[str]:
    """``mfsgen models inspect``: `describe` (or the JSON of) `inspect_model`'s result, then a
    ready-to-paste `spec_yaml` block (not with ``as_json``). Raises ValueError, after the
    description, when the graph cannot be a depth model."""
    description = inspect_model(path)
    yield json.dumps(description, indent=2) if as_json else describe(description)
    if description["suggested_spec"] is None:
        hint = "; an image + mask inpainting graph is checked with --inpaint SPEC" if len(description["inputs"]) == 2 else ""
        raise ValueError(f"{description['path']} cannot be used as a depth model: {description['notes'][-1]}{hint}")
    if not as_json:
        yield "\n# paste into the manifest (check the notes above):"
        yield spec_yaml(description)


def describe(description: dict[str, Any]) -> str:
    """`mfsgen models inspect`'s report of an `inspect_model` result: file, graph, tensors,
    normalisation found, notes."""
    lines = [
        f"{description['path']}: {description['size_bytes']:,} bytes, sha256 {description['sha256']}",
        f"opsets {description['opsets']}, {description['nodes']} nodes, producer {description['producer'] or '?'}",
    ]
    for kind in ("inputs", "outputs"):
        lines += [f"{kind[:-1]:<7} {tensor['name']!r} {tensor['type']} {tensor['shape']}" for tensor in description[kind]]
    baked = description["baked_normalisation"]
    found = f"{baked} (inputs {description['baked_input_range']})" if baked else "none found"
    lines.append(f"normalisation baked in: {found}")
    lines += [f"note: {note}" for note in description["notes"]]
    return "\n".join(lines)


def spec_yaml(description: dict[str, Any]) -> str:
    """A ready-to-paste ``depth:`` block (model path and spec) from an `inspect_model` result
    whose ``suggested_spec`` is not None: every key of the spec, the names first."""
    spec = description["suggested_spec"]
    lines = ["depth:", f"  model: {_scalar(description['path'])}", "  spec:"]
    first = [key for key in ("input", "output", "layout", "normalisation", "output_kind") if key in spec]
    lines += [f"    {key}: {_scalar(spec[key])}" for key in first + [key for key in spec if key not in first]]
    for tensor in description["inputs"]:
        if tensor["name"] != spec["input"] and tensor["name"] not in spec.get("extra_inputs", {}):
            lines.append(f"    # extra_inputs: {{{tensor['name']}: VALUE}}   # required: see the notes")
    return "\n".join(lines)


def _scalar(value: Any) -> str:
    """A YAML scalar, flow list or flow mapping; tensor names are quoted (``0`` must stay a
    string), as are mapping keys that are not identifiers."""
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_scalar(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k if k.isidentifier() else _scalar(k)}: {_scalar(v)}" for k, v in value.items()) + "}"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return str(value)
