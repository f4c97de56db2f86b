"""Model fill: an ONNX inpainting network fills the right view's occlusion holes
(``synthesis.fill: inpaint_model``; docs/synthesis.md, "Model fill", and docs/inpaint.md).

:func:`load_inpaint_model` binds the network's spec to its graph at start-up (a zoo model must have
been pulled: its SHA-256 is checked then). :meth:`InpaintModel.fill` takes right views and their
holes, fits each to the network's size policy (resized for a fixed-size graph, padded for a
dynamic one), runs them in batches and pastes back **only the hole pixels**: the network never
changes a warped pixel. With a cache folder, each filled view is kept as a PNG named by the
content (the view, its holes, the model file and the bound spec), so a rerun skips the network.

The pre- and post-processing functions are pure array work; the session, the cache files and the
per-process model cache are the only state.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from mfsgen.common.arrays import as_rgb
from mfsgen.common.codecs import decode_rgb, encode_png
from mfsgen.common.settings import setting, to_dict
from mfsgen.common.steps import StepResources
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.depth import zoo
from mfsgen.depth.cache import cache_key, cache_path, read_entry
from mfsgen.onnx.network import OnnxNetwork
from mfsgen.onnx.runtime import create_session, provider_order
from mfsgen.onnx.sizes import InpaintSize, canvas_size, interpolation
from mfsgen.onnx.tensors import ModelSpecError, image_batch, signature, to_layout
from mfsgen.synthesis.inpaint_spec import BoundInpaintSpec, InpaintSpec, bind_inpaint_spec


def _check_zoo() -> None:
    """Check the zoo's inpainting entries against InpaintSpec at import (zoo.py, below this
    stage, checks the depth ones against ModelSpec)."""
    for entry in zoo.INPAINT_ZOO.values():
        InpaintSpec.from_dict(entry.spec, f"{zoo.ZOO_FILE.name}: inpaint {entry.name}.spec")


_check_zoo()
# Images per inference call: a 512x512 LaMa batch of 4 is ~1 GB of activations on a CPU.
DEFAULT_BATCH_SIZE = 4
CACHE_VERSION = "mfsgen-inpaint-cache-1"
# Output ranges -> (scale, offset) to 0-255.
_TO_255 = {"0-1": (255.0, 0.0), "0-255": (1.0, 0.0), "-1-1": (127.5, 127.5)}


@dataclass(frozen=True)
class InpaintModelSettings:
    """The network of ``fill: inpaint_model`` (docs/inpaint.md). Every field has a concrete
    default (``model: ""``, none) because a sample's provenance records the synthesis settings
    with no null in them."""

    model: str = setting("", help="a zoo inpainting model (lama, migan; `mfsgen models list`) or path/to/model.onnx")
    spec: dict = setting(
        {}, overrides=InpaintSpec, help="how to feed it (docs/inpaint.md); overrides a zoo entry's spec, required for a file"
    )
    providers: str | list[str] = setting("auto", help="ONNX Runtime execution providers: auto, or a list in priority order")
    batch_size: int = setting(DEFAULT_BATCH_SIZE, minimum=1, help="right views per inference call")
    cache: bool = setting(False, help="keep each filled right view (PNG, named by its content) in OUT/inpaint_cache")


class Inpainter(Protocol):
    """What synthesis needs of a model fill."""

    def fill(self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray]) -> list[np.ndarray]:
        """images: (H, W, 3) uint8 RGB; holes: (H, W) bool, True where a pixel is to be filled.
        Returns new (H, W, 3) uint8 images that differ from ``images`` only where ``holes``."""


class ModelInpainter(Inpainter, Protocol):
    """The run's model fill as a step gets it: an :class:`InpaintModel`, or the inpaint pass's
    client (``mfsgen.synthesis.inpaint_pass.InpaintClient``). sha256: the model file's digest, which
    each sample's provenance records."""

    @property
    def sha256(self) -> str: ...


class FillLater:
    """An :class:`Inpainter` that leaves the holes as they are: the synthesis step fills all of a
    batch's holes afterwards, in batched calls of the run's :class:`InpaintModel`."""

    def fill(self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray]) -> list[np.ndarray]:
        return list(images)


# ---------------------------------------------------------------------------------------------
# Pre- and post-processing (pure)
# ---------------------------------------------------------------------------------------------


def touched(holes: np.ndarray, canvas: tuple[int, int]) -> np.ndarray:
    """holes (H, W) bool -> (h, w) bool on a canvas (W, H): True wherever a hole pixel reaches.

    One axis at a time, each with area averaging when it shrinks and linear interpolation when it
    grows, so that every hole pixel marks at least one canvas pixel (one resize of a 1400x300 view
    to 512x512 would interpolate linearly in both axes, which skips columns shrunk by more than 2x).
    """
    height, width = holes.shape
    mask = holes.astype(np.float32)
    across = cv2.resize(mask, (canvas[0], height), interpolation=interpolation((width, height), (canvas[0], height)))
    return cv2.resize(across, canvas, interpolation=interpolation((canvas[0], height), canvas)) > 0


def fit(image: np.ndarray, holes: np.ndarray, canvas: tuple[int, int], rule: InpaintSize) -> tuple[np.ndarray, np.ndarray]:
    """An image and its holes on the network canvas (W, H).

    image: (H, W, 3) uint8; holes: (H, W) bool. Returns ((h, w, 3) uint8, (h, w) bool). Policy
    ``fixed`` resizes both; a canvas pixel is a hole when any hole pixel touches it (:func:`touched`:
    no hole pixel is ever given as known). Policy ``multiple`` pads both on the right and bottom by
    reflection, so that holes at the border stay holes at the border.
    """
    height, width = holes.shape
    if rule.policy == "fixed":
        return cv2.resize(image, canvas, interpolation=interpolation((width, height), canvas)), touched(holes, canvas)
    right, bottom = canvas[0] - width, canvas[1] - height
    if right == bottom == 0:
        return image, holes
    padded = cv2.copyMakeBorder(image, 0, bottom, 0, right, cv2.BORDER_REFLECT_101)
    padded_holes = cv2.copyMakeBorder(holes.astype(np.uint8), 0, bottom, 0, right, cv2.BORDER_REFLECT_101)
    return padded, padded_holes.astype(np.bool_)


def make_inputs(
    images: Sequence[np.ndarray], holes: Sequence[np.ndarray], bound: BoundInpaintSpec
) -> tuple[np.ndarray, np.ndarray]:
    """Fitted images (h, w, 3) uint8 and holes (h, w) bool of one canvas -> the image and mask
    batches in the graph's layout and dtypes: the image normalised as the spec says, the mask 1
    (255 for a uint8 mask) where the spec's ``mask_marks`` is, 0 elsewhere."""
    spec = bound.spec
    pixels = image_batch(np.stack(images), spec.normalisation, spec.layout, bound.image_dtype)
    marked = np.stack(holes) if spec.mask_marks == "hole" else ~np.stack(holes)
    mask: np.ndarray = marked.astype(bound.mask_dtype) * (255 if bound.mask_dtype is np.uint8 else 1)
    return pixels, to_layout(mask[..., None], spec.layout, bound.mask_dtype)


def output_images(output: np.ndarray, bound: BoundInpaintSpec, batch: int) -> np.ndarray:
    """The network's output -> (N, h, w, 3) float32 RGB in 0-255 (not yet clipped)."""
    array = np.asarray(output)
    if array.ndim != 4 or array.shape[0] != batch:
        raise ModelSpecError(f"inpainting output of shape {array.shape} is not a batch of {batch} images")
    if bound.spec.layout == "nchw":
        array = array.transpose(0, 2, 3, 1)
    if array.shape[3] != 3:
        raise ModelSpecError(f"inpainting output of shape {np.shape(output)} does not have 3 channels")
    scale, offset = _TO_255[bound.output_range]
    return np.ascontiguousarray(array, dtype=np.float32) * np.float32(scale) + np.float32(offset)


def paste_holes(image: np.ndarray, holes: np.ndarray, filled: np.ndarray, rule: InpaintSize) -> np.ndarray:
    """``image`` with its hole pixels taken from the network's ``filled`` canvas.

    image: (H, W, 3) uint8; holes: (H, W) bool; filled: (h, w, 3) float32 0-255 on the canvas.
    The canvas is brought back to the image (resized for ``fixed``, the padding cropped for
    ``multiple``, where the output must be the canvas' size: ModelSpecError otherwise), rounded
    and clipped to uint8 (a non-finite value in a hole: ModelSpecError); every pixel outside
    ``holes`` stays as it was.
    """
    height, width = holes.shape
    if rule.policy == "fixed":
        canvas = (filled.shape[1], filled.shape[0])
        filled = cv2.resize(filled, (width, height), interpolation=interpolation(canvas, (width, height)))
    else:
        canvas = canvas_size(rule, width, height)
        if filled.shape[:2] != (canvas[1], canvas[0]):
            raise ModelSpecError(
                f"inpainting output of {filled.shape[1]}x{filled.shape[0]} px is not its input's {canvas[0]}x{canvas[1]}"
            )
        filled = filled[:height, :width]
    broken = np.count_nonzero(~np.isfinite(filled[holes]).all(axis=-1))
    if broken:  # cast to uint8, NaN became 0: black holes in an ok sample
        raise ModelSpecError(
            f"inpainting output is not finite (NaN, inf) at {broken} of the {np.count_nonzero(holes)} hole pixels"
        )
    result = image.copy()
    cv2.copyTo(np.clip(np.rint(filled), 0, 255).astype(np.uint8), holes.astype(np.uint8), result)
    return result


# ---------------------------------------------------------------------------------------------
# Runner
# ---------------------------------------------------------------------------------------------


@dataclass
class InpaintModel(OnnxNetwork[BoundInpaintSpec]):
    """A bound inpainting network (an :class:`Inpainter`). Build it with :func:`load_inpaint_model`."""

    batch_size: int = DEFAULT_BATCH_SIZE

    def fill(self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Each image with its holes filled by the network (see :class:`Inpainter`).

        Images without holes are returned as copies without inference; with the cache on, cached
        views are read instead of inferred and new ones are stored.
        """
        if len(images) != len(holes):
            raise ValueError(f"{len(images)} images but {len(holes)} hole masks")
        for i, (image, hole) in enumerate(zip(images, holes, strict=True)):
            as_rgb(image, f"images[{i}]")
            if np.shape(hole) != image.shape[:2] or np.asarray(hole).dtype != np.bool_:
                raise ValueError(
                    f"holes[{i}] must be (H, W) = {image.shape[:2]} bool, got {np.shape(hole)} {np.asarray(hole).dtype}"
                )
        results: list[np.ndarray | None] = [
            image.copy() if not hole.any() else None for image, hole in zip(images, holes, strict=True)
        ]
        with_holes = [i for i, result in enumerate(results) if result is None]
        paths = self._lookup(images, holes, results)
        if all(results[i] is not None for i in with_holes):
            return results  # type: ignore[return-value]
        # the views with holes go to the network together, as without the cache: its floats depend
        # on the batch a view runs in, so a run resumed with part of a call's views cached writes
        # the bytes of an uninterrupted one; only the views not cached take the new fills
        for i, filled in zip(
            with_holes, self.infer([images[i] for i in with_holes], [holes[i] for i in with_holes]), strict=True
        ):
            path = paths[i]
            if results[i] is None:
                results[i] = filled
                if path is not None:
                    self.storage.put_bytes(path, encode_png(filled))
        return results  # type: ignore[return-value]

    def _lookup(
        self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray], results: list[np.ndarray | None]
    ) -> list[str | None]:
        """Fill ``results`` from the cache where it has the view; each view's cache file (None: no cache)."""
        paths: list[str | None] = [None] * len(images)
        if self.cache_dir is None:
            return paths
        for i, (image, hole) in enumerate(zip(images, holes, strict=True)):
            if results[i] is not None:
                continue
            key = cache_key(CACHE_VERSION, self.sha256, self.bound.spec.to_dict(), image, np.packbits(hole).tobytes())
            path = paths[i] = cache_path(self.cache_dir, key, ".png")
            data = read_entry(path, image.shape[:2], self.storage)
            try:
                cached = None if data is None else decode_rgb(data)
            except ValueError:
                cached = None
            if cached is None:
                continue  # absent, unreadable or not a view of the image's size: inferred again and rewritten
            results[i] = cached if cached.shape == image.shape else None
        return paths

    def infer(self, images: Sequence[np.ndarray], holes: Sequence[np.ndarray]) -> list[np.ndarray]:
        """Run the network (no cache): views of one canvas size go together, ``batch_size`` (or the
        graph's limit) per call."""
        rule = self.bound.size
        groups: dict[tuple[int, int], list[int]] = {}
        for i, hole in enumerate(holes):
            groups.setdefault(canvas_size(rule, hole.shape[1], hole.shape[0]), []).append(i)
        step = min(self.batch_size, self.bound.max_batch or self.batch_size)
        results: list[np.ndarray | None] = [None] * len(images)
        for canvas, members in groups.items():
            for start in range(0, len(members), step):
                chunk = members[start : start + step]
                fitted = [fit(images[i], holes[i], canvas, rule) for i in chunk]
                pixels, mask = make_inputs([f[0] for f in fitted], [f[1] for f in fitted], self.bound)
                (raw,) = self.run({"image": pixels, "mask": mask}, ["fill"])
                for i, filled in zip(chunk, output_images(raw, self.bound, len(chunk)), strict=True):
                    results[i] = paste_holes(images[i], holes[i], filled, rule)
        return results  # type: ignore[return-value]


def model_fill(synthesis: Any) -> InpaintModelSettings | None:
    """The network settings of a synthesis method's settings when it fills with a model, else None
    (only the mfs method has a model fill)."""
    settings = getattr(synthesis, "inpaint_model", None)
    used = getattr(synthesis, "fill", None) == "inpaint_model"  # a model named for another fill is not loaded
    return settings if used and settings is not None and settings.model else None


def _resolve(model: str, override: Mapping[str, Any]) -> tuple[Path, str, InpaintSpec]:
    """(model file, its SHA-256, spec) for a zoo name or a path; override: spec keys ({}: none)."""
    path, digest, base = zoo.resolve(model, "inpaint", override, "synthesis.inpaint_model")
    if base is None and not override:
        raise ModelSpecError(f"inpaint_model.spec is required for the model file {model!r} (normalisation, mask_marks, ...)")
    return path, digest, InpaintSpec.from_dict({**(base or {}), **override}, "synthesis.inpaint_model.spec")


def load_inpaint_model(
    settings: InpaintModelSettings,
    *,
    threads: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    store: Storage = DEFAULT,
) -> InpaintModel:
    """The bound network of ``settings``: a pulled zoo model (its recorded SHA-256 checked now;
    ModelNotPulledError naming ``mfsgen models pull NAME`` when it was never pulled) or a file
    with a spec. The spec is bound to the graph here, so a mismatch fails before any image.
    threads: ONNX Runtime's intra-op threads; cache_dir: where ``cache: true`` keeps filled views
    (read and written with ``store``, the run's storage options).
    """
    path, digest, spec = _resolve(settings.model, settings.spec)
    if settings.cache and cache_dir is None:
        raise ModelSpecError("inpaint_model.cache is true but no cache folder was given")
    order = provider_order(settings.providers, spec.size is None or spec.size.policy == "fixed")
    session = create_session(path, order, threads)
    bound = bind_inpaint_spec(spec, signature(session.get_inputs()), signature(session.get_outputs()))
    return InpaintModel(
        name=settings.model,
        path=path,
        sha256=digest,
        bound=bound,
        provider_order=order,
        threads=threads,
        batch_size=settings.batch_size,
        cache_dir=str(cache_dir) if settings.cache else None,
        storage=store,
        _session=session,
    )


def inpaint_network(settings: InpaintModelSettings, resources: StepResources) -> InpaintModel:
    """The network of ``settings``, loaded once per process (like the depth step's network):
    ``resources.cache_dirs["inpaint"]`` holds its cache when it is on."""
    cache_dir = resources.cache_dirs.get("inpaint")
    key = ("inpaint", json.dumps(to_dict(settings), sort_keys=True), resources.threads, cache_dir)
    return resources.shared(
        key, lambda: load_inpaint_model(settings, threads=resources.threads, cache_dir=cache_dir, store=resources.storage)
    )


# The key of ``StepResources.provided`` under which the runner hands steps the inpaint pass's client.
PROVIDED_KEY = "inpaint"


def run_inpainter(settings: InpaintModelSettings, resources: StepResources) -> ModelInpainter:
    """The model fill a step of this process uses: the inpaint pass's client when the runner
    provides one (the network then runs only in the run's process; docs/inpaint.md, "The inpaint
    pass"), else this process's own network (:func:`inpaint_network`)."""
    provided: ModelInpainter | None = resources.provided.get(PROVIDED_KEY)
    return provided if provided is not None else inpaint_network(settings, resources)


def check_inpaint_model(synthesis: Any, resources: StepResources) -> None:
    """Load the model fill's network of a run's synthesis settings, if it has one, so that a model
    not pulled (ModelNotPulledError, naming ``mfsgen models pull NAME``) or a spec that does not fit
    the graph (ModelSpecError) stops the run at start-up (``resources.release()`` frees it when
    workers load their own)."""
    settings = model_fill(synthesis)
    if settings is not None:
        inpaint_network(settings, resources)
