"""Monocular depth from any ONNX depth network -> relative inverse depth (precomputed maps: ``mfsgen.depth.precomputed``).

A :class:`ModelSpec` says how to feed a network (input name, layout, size policy, normalisation)
and what its output means (inverse depth, depth, metric depth or pixel disparity, or a point map). :func:`load_depth_model`
binds a spec to the graph at start-up, so that a model whose signature does not match fails before
any image is processed; :meth:`DepthModel.predict` then batches images of equal inference size and
returns, per image, a map aligned with the image. A per-image problem (a NaN or constant output)
becomes ``DepthPrediction.error``, never an exception.

Everything here is pure array work except the ONNX Runtime session and the depth cache's reads and
writes (:func:`mfsgen.depth.cache.load_cached`, :func:`mfsgen.depth.cache.store_cached`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from mfsgen.common.arrays import as_rgb
from mfsgen.common.confined import sha256_file
from mfsgen.common.settings import SettingsError, build
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.depth import builtin, zoo
from mfsgen.depth.cache import (
    CACHE_VERSION,
    cache_key,
    cache_path,
    load_cached,
    load_cached_with_focal,
    store_cached,
)
from mfsgen.depth.confidence import as_inverse_depth, flip_confidence
from mfsgen.depth.kinds import DepthKind
from mfsgen.depth.points import PointMapError, points_to_inverse_depth
from mfsgen.depth.preprocess import DepthError, focal_to_image, make_batch, output_to_image, split_maps
from mfsgen.depth.settings import DEFAULT_BATCH_SIZE, PRECOMPUTED, DepthSettings
from mfsgen.depth.spec import BoundSpec, ModelSpec, bind_spec
from mfsgen.onnx.network import OnnxNetwork
from mfsgen.onnx.runtime import create_session, provider_order
from mfsgen.onnx.sizes import Placement, place
from mfsgen.onnx.tensors import ModelSpecError, signature

# The cached confidence of a map sits beside it: ``<key>.exr`` and ``<key>.conf.exr``.
CONFIDENCE_SUFFIX = ".conf.exr"


@dataclass
class DepthPrediction:
    """One image's depth.

    depth: (H, W) float32 at the image's resolution: relative inverse depth, pixel disparity
    when ``kind`` is ``disparity``, metres when it is ``metric_depth``. inference_size: the network
    canvas (W, H). error: why the map is unusable (then ``depth`` holds what the model gave, for
    inspection only). cache_path: the cached map's file when the depth cache is on. focal_px: the
    focal length, pixels of the image, that a metric model gives or assumes (None: unknown).
    confidence: (H, W) float32 in [0, 1], the flip consistency of ``depth`` when the model runs
    with ``flip_consistency`` (:mod:`mfsgen.depth.confidence`), else None.
    """

    depth: np.ndarray
    kind: DepthKind
    inference_size: tuple[int, int]
    error: str | None = None
    cache_path: str | None = None
    focal_px: float | None = None
    confidence: np.ndarray | None = None


@dataclass
class DepthModel(OnnxNetwork[BoundSpec]):
    """A bound depth network. Build it with :func:`load_depth_model`.

    flip_consistency: also predict each mirrored image (predictions carry a confidence).
    """

    batch_size: int = DEFAULT_BATCH_SIZE
    flip_consistency: bool = False

    @property
    def spec(self) -> ModelSpec:
        return self.bound.spec

    @property
    def kind(self) -> DepthKind:
        """What :meth:`predict` returns: ``disparity`` (pixels) and ``metric_depth`` (metres) as the
        model gives them, everything else as ``inverse_depth``."""
        kind = self.spec.output_kind
        return kind if kind in ("disparity", "metric_depth") else "inverse_depth"

    def inference_size(self, width: int, height: int) -> tuple[int, int]:
        """The network canvas (W, H) for an image of ``width`` x ``height``."""
        return place(self.bound.size, width, height).canvas

    def predict(self, images: Sequence[np.ndarray]) -> list[DepthPrediction]:
        """Depth for each image, in order.

        images: (H, W, 3) uint8 RGB, any sizes. Images of equal inference size are batched
        together, ``batch_size`` at a time (1 for a graph with a fixed batch). A non-finite or
        constant output makes that image's prediction carry ``error``; other images are unaffected.
        With the cache on, cached maps are returned without inference and new ones are stored.
        A spec with ``focal_output``, ``focal_px`` or ``points`` sets each prediction's ``focal_px``.
        """
        if self.cache_dir is None:
            return self.infer(images)
        results, paths = self.lookup(images, self.cache_dir)
        for i, prediction in self.infer_missing(images, results).items():
            results[i] = prediction if prediction.error else self.store(prediction, paths[i])
        return results  # type: ignore[return-value]

    def infer_missing(self, images: Sequence[np.ndarray], found: Sequence[DepthPrediction | None]) -> dict[int, DepthPrediction]:
        """The predictions of the images whose cached map ``found`` lacks (None), by position.
        The network's floats depend on the batch an image runs in (ONNX Runtime's kernels), so the
        images are inferred together as a run without the cache infers them: a run resumed with
        part of a batch's maps cached writes the bytes of an uninterrupted one."""
        if all(hit is not None for hit in found):
            return {}
        return {i: prediction for i, prediction in enumerate(self.infer(images)) if found[i] is None}

    def cache_file(self, image: np.ndarray, cache_dir: str | os.PathLike[str]) -> str:
        """Where ``image``'s map is cached under ``cache_dir`` (its key hashes the pixels)."""
        return cache_path(cache_dir, cache_key(CACHE_VERSION, self.sha256, self.spec.to_dict(), image))

    def lookup(
        self, images: Sequence[np.ndarray], cache_dir: str | os.PathLike[str], paths: Sequence[str] | None = None
    ) -> tuple[list[DepthPrediction | None], list[str]]:
        """The cached prediction of each image under ``cache_dir`` (None where absent or of another
        size) and each image's cache file (``paths``: already known, from :meth:`cache_file`).
        Never runs the network (no session is opened)."""
        for i, image in enumerate(images):
            as_rgb(image, f"images[{i}]")
        results: list[DepthPrediction | None] = []
        paths = list(paths) if paths is not None else [self.cache_file(image, cache_dir) for image in images]
        for image, path in zip(images, paths, strict=True):
            cached = load_cached_with_focal(path, self.storage, image.shape[:2])
            if cached is None or cached[0].shape != image.shape[:2]:
                results.append(None)
                continue
            depth, focal = cached
            confidence = load_cached(confidence_path(path), self.storage, depth.shape) if self.flip_consistency else None
            if self.flip_consistency and (confidence is None or confidence.shape != depth.shape):
                results.append(None)
                continue
            placement = place(self.bound.size, image.shape[1], image.shape[0])
            if focal is None and self.spec.focal_px is not None:
                focal = focal_to_image(self.spec.focal_px, placement, image.shape[1])
            results.append(DepthPrediction(depth, self.kind, placement.canvas, None, str(path), focal, confidence))
        return results, paths

    def infer(self, images: Sequence[np.ndarray]) -> list[DepthPrediction]:
        """Run the network over ``images`` (no cache), batched by inference size as in :meth:`predict`."""
        for i, image in enumerate(images):
            as_rgb(image, f"images[{i}]")
        results: list[DepthPrediction | None] = [None] * len(images)
        placements = [place(self.bound.size, im.shape[1], im.shape[0]) for im in images]
        groups: dict[tuple[int, int], list[int]] = {}
        for i, placement in enumerate(placements):
            groups.setdefault(placement.canvas, []).append(i)
        step = self.bound.max_batch or self.batch_size
        if self.flip_consistency:
            step = max(1, step // 2)  # each image goes in with its mirror: the same inputs per call
        for members in groups.values():
            for start in range(0, len(members), step):
                chunk = members[start : start + step]
                found = self._infer_chunk([images[i] for i in chunk], [placements[i] for i in chunk])
                for i, prediction in zip(chunk, found, strict=True):
                    results[i] = prediction
        return results  # type: ignore[return-value]

    def _infer_chunk(self, images: Sequence[np.ndarray], placements: Sequence[Placement]) -> list[DepthPrediction]:
        """Predictions for images of one canvas size. With flip consistency their mirrors join the
        batch (one more network input per image) and each prediction carries its confidence
        (:func:`mfsgen.depth.confidence.flip_confidence`); a graph with a smaller fixed batch
        gets the inputs over several calls."""
        inputs, places = list(images), list(placements)
        if self.flip_consistency:
            inputs += [np.ascontiguousarray(image[:, ::-1]) for image in images]
            places += places
        per_call = self.bound.max_batch or len(inputs)
        found: list[DepthPrediction] = []
        for start in range(0, len(inputs), per_call):
            window = slice(start, start + per_call)
            outputs = self.run({"image": make_batch(inputs[window], places[window], self.bound)}, self._output_roles())
            found += self._decode(outputs, places[window], inputs[window])
        if not self.flip_consistency:
            return found
        return [
            with_flip_confidence(direct, mirrored)
            for direct, mirrored in zip(found[: len(images)], found[len(images) :], strict=True)
        ]

    def _output_roles(self) -> list[str]:
        """The outputs one call reads: the map, then focal length or point-map mask and scale."""
        return [role for role in ("depth", "mask", "scale", "focal") if role in self.bound.roles.outputs]

    def _decode(
        self, outputs: list[np.ndarray], placements: Sequence[Placement], images: Sequence[np.ndarray]
    ) -> list[DepthPrediction]:
        """The predictions of one call's outputs (see :meth:`_output_roles`)."""
        if self.spec.points is not None:
            return self._from_points(outputs, placements, images)
        batch = len(images)
        focals = _focal_values(outputs[1], batch) if self.spec.focal_output else [self.spec.focal_px] * batch
        return [
            self._finish(raw, placement, image, focal)
            for raw, placement, image, focal in zip(split_maps(outputs[0], batch), placements, images, focals, strict=True)
        ]

    def _from_points(
        self, outputs: list[np.ndarray], placements: Sequence[Placement], images: Sequence[np.ndarray]
    ) -> list[DepthPrediction]:
        """Predictions from a point-map graph's outputs (point maps, then mask and scale as the
        spec names them) for one batch: depth and focal length from the shift-and-focal fit."""
        points, rest = np.asarray(outputs[0]), list(outputs[1:])
        batch = len(images)
        if points.ndim != 4 or points.shape[0] != batch or points.shape[3] != 3:
            raise ModelSpecError(f"point map output of shape {points.shape} is not (N, H, W, 3) for a batch of {batch}")
        names = self.spec.points
        assert names is not None, "a point-map graph's spec names its outputs (bind_spec)"
        masks = split_maps(rest.pop(0), batch) if names.mask is not None else [None] * batch
        scales = _focal_values(rest.pop(0), batch) if names.scale is not None else [None] * batch
        predictions = []
        for raw, mask, scale, placement, image in zip(points, masks, scales, placements, images, strict=True):
            try:
                inverse, focal = points_to_inverse_depth(raw, mask, scale)
                inverse_image = output_to_image(inverse, placement, (image.shape[1], image.shape[0]), "inverse_depth")
            except (PointMapError, DepthError) as error:
                predictions.append(DepthPrediction(raw[..., 2], self.kind, placement.canvas, str(error)))
                continue
            depth = inverse_image
            if self.kind == "metric_depth":
                with np.errstate(divide="ignore"):
                    depth = np.reciprocal(inverse_image)  # metres; inverse depth 0 (no point) -> +inf
            focal_canvas = focal * placement.canvas[0] / inverse.shape[1]  # map pixels -> canvas pixels
            focal_px = focal_to_image(focal_canvas, placement, image.shape[1])
            predictions.append(DepthPrediction(depth, self.kind, placement.canvas, None, None, focal_px))
        return predictions

    def store(self, prediction: DepthPrediction, path: str | os.PathLike[str]) -> DepthPrediction:
        """Cache a valid prediction at ``path``; returns it with ``cache_path`` set. The focal
        length is kept only when the model outputs it, directly or through its point map (a
        spec's ``focal_px`` is recomputed)."""
        outputs_focal = self.spec.focal_output is not None or self.spec.points is not None
        if prediction.confidence is not None:  # first: a map without its confidence is a miss anyway
            store_cached(confidence_path(path), prediction.confidence, store=self.storage)
        store_cached(path, prediction.depth, prediction.focal_px if outputs_focal else None, store=self.storage)
        return replace(prediction, cache_path=str(path))

    def _finish(self, raw: np.ndarray, placement: Placement, image: np.ndarray, focal: float | None) -> DepthPrediction:
        try:
            depth = output_to_image(raw, placement, (image.shape[1], image.shape[0]), self.spec.output_kind)
        except DepthError as error:
            return DepthPrediction(raw, self.kind, placement.canvas, str(error))
        focal_px = None if focal is None else focal_to_image(focal, placement, image.shape[1])
        if focal_px is not None and not (np.isfinite(focal_px) and focal_px > 0):
            return DepthPrediction(depth, self.kind, placement.canvas, f"depth model returned focal length {focal_px}")
        return DepthPrediction(depth, self.kind, placement.canvas, None, None, focal_px)


def confidence_path(path: str | os.PathLike[str]) -> str:
    """The cache file of the confidence of the map cached at ``path``."""
    text = str(path)
    return (text[: -len(".exr")] if text.endswith(".exr") else text) + CONFIDENCE_SUFFIX


def with_flip_confidence(direct: DepthPrediction, mirrored: DepthPrediction) -> DepthPrediction:
    """``direct`` with the confidence from the prediction of the mirrored image (ZeroStereo's rule
    on inverse depth, :func:`mfsgen.depth.confidence.flip_confidence`); an unusable mirrored
    prediction makes the image's prediction unusable too."""
    if direct.error is not None:
        return direct
    if mirrored.error is not None:
        return replace(direct, error=f"mirrored image (flip consistency): {mirrored.error}")
    inverse = as_inverse_depth(direct.depth, direct.kind)
    unflipped = as_inverse_depth(np.ascontiguousarray(mirrored.depth[:, ::-1]), mirrored.kind)
    return replace(direct, confidence=flip_confidence(inverse, unflipped))


def _focal_values(output: np.ndarray, batch: int) -> list[float]:
    """A focal-length output (N,), (N, 1) or a scalar for a batch of 1 -> one float per image."""
    values = np.asarray(output, dtype=np.float64).reshape(-1)
    if values.size != batch:
        raise ModelSpecError(f"focal output of shape {np.shape(output)} is not one value per image for a batch of {batch}")
    return [float(v) for v in values]


def _config(section: str | Mapping[str, Any] | DepthSettings) -> DepthSettings:
    """A ``depth:`` section (or a model name) as settings, checked by the manifest's schema."""
    if isinstance(section, DepthSettings):
        return section
    values = {"model": section} if isinstance(section, str) else section
    if isinstance(values, Mapping) and values.get("model") == PRECOMPUTED:
        raise ModelSpecError(
            "depth.model 'precomputed' has no network: read the maps with load_precomputed() and match_image_size()"
        )
    try:
        return build(DepthSettings, values, "depth")
    except SettingsError as error:
        raise ModelSpecError(str(error)) from error


def _resolve_model(model: str, override: Mapping[str, Any] | None) -> tuple[Path, str, ModelSpec]:
    """(model file, recorded/actual SHA-256, spec) for a model name or path."""
    if model == builtin.BUILTIN:
        base: Mapping[str, Any] | None = builtin.SPEC
        path = builtin.MODEL_PATH
        if not path.is_file():
            raise ModelSpecError(f"the built-in model {path} is missing; run scripts/build_builtin_model.py")
        digest = sha256_file(path)
        warnings.warn(builtin.WARNING, builtin.BuiltinModelWarning, stacklevel=3)
    else:
        path, digest, base = zoo.resolve(model, "depth", override, "depth")
        if base is None and override is None:
            raise ModelSpecError(
                f"depth.spec is required for the model file {model!r} (normalisation, output_kind, ...): "
                f"`mfsgen models inspect {model}` prints one to paste"
            )
    merged = {**(base or {}), **(override or {})}
    return path, digest, ModelSpec.from_dict(merged, "depth.spec")


def load_depth_model(
    section: str | Mapping[str, Any] | DepthSettings,
    *,
    providers: str | Sequence[str] | None = None,
    threads: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    store: Storage = DEFAULT,
) -> DepthModel:
    """Build a DepthModel from a manifest's ``depth:`` section (or just a model name).

    The section's ``model`` is ``builtin``, a zoo name (which must have been pulled; its recorded
    SHA-256 is checked now) or a path to an ``.onnx`` file, in which case ``spec`` is required.
    ``spec`` keys override the zoo/builtin spec. ``providers`` (argument over section) is ``auto``
    or a list; ``threads`` sets ONNX Runtime's intra-op threads; with ``cache: true`` maps are
    kept under the section's ``cache_dir`` or else the ``cache_dir`` argument, read and written
    with ``store`` (the run's storage options).

    The spec is checked against the graph here, so a mismatch fails before any image is seen.
    """
    config = _config(section)
    path, digest, spec = _resolve_model(config.model, config.spec)
    directory = config.cache_dir or cache_dir
    if config.cache and directory is None:
        raise ModelSpecError("depth.cache is true but no cache_dir was given")
    fixed_size = spec.size is None or spec.size.policy != "multiple"
    order = provider_order(providers if providers is not None else config.providers, fixed_size)
    session = create_session(path, order, threads)
    bound = bind_spec(spec, signature(session.get_inputs()), signature(session.get_outputs()))
    return DepthModel(
        name=config.model,
        path=path,
        sha256=digest,
        bound=bound,
        provider_order=order,
        threads=threads,
        batch_size=config.batch_size,
        cache_dir=str(directory) if config.cache else None,
        flip_consistency=config.flip_consistency,
        storage=store,
        _session=session,
    )
