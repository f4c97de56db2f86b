"""Monocular depth stage: any ONNX depth network (or precomputed maps) -> relative inverse depth.

A :class:`ModelSpec` says how to feed a network (input name, layout, size policy, normalisation)
and what its output means (inverse depth, depth or pixel disparity). :func:`load_depth_model`
binds a spec to the graph at start-up, so that a model whose signature does not match fails before
any image is processed; :meth:`DepthModel.predict` then batches images of equal inference size and
returns, per image, a map aligned with the image. A per-image problem (a NaN or constant output)
becomes ``DepthPrediction.error``, never an exception.

Everything here is pure array work except the ONNX Runtime session, the small cache functions
(:func:`load_cached`, :func:`store_cached`) and the precomputed-map readers.
"""

from __future__ import annotations

import functools
import importlib.metadata
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

try:
    import onnxruntime as ort
except ImportError as error:  # neither extra was chosen at install time
    raise ImportError(
        "ONNX Runtime is not installed: pip install onnxruntime (or, on a CUDA machine, onnxruntime-gpu)"
    ) from error

from mfsgen.common.arrays import as_rgb
from mfsgen.common.settings import SettingsError, build
from mfsgen.common.storage import DEFAULT, Storage
from mfsgen.depth import builtin, zoo
from mfsgen.depth.cache import (
    cache_key,
    cache_path,
    load_cached,
    load_cached_with_focal,
    store_cached,
)
from mfsgen.depth.confidence import as_inverse_depth, flip_confidence
from mfsgen.depth.kinds import DepthKind
from mfsgen.depth.points import PointMapError, points_to_inverse_depth
from mfsgen.depth.preprocess import (
    DepthError,
    Placement,
    focal_to_image,
    make_batch,
    output_to_image,
    place,
    split_maps,
)
from mfsgen.depth.settings import DEFAULT_BATCH_SIZE, PRECOMPUTED, DepthSettings
from mfsgen.depth.spec import (
    BoundSpec,
    ModelSpec,
    ModelSpecError,
    TensorSignature,
    bind_spec,
)

# Preference order for `providers: auto`. TensorRT builds an engine per input shape, which is
# minutes of start-up for every new size, so it is only chosen for fixed-size inputs.
AUTO_PROVIDERS = (
    "TensorrtExecutionProvider",
    "CUDAExecutionProvider",
    "ROCMExecutionProvider",
    "CoreMLExecutionProvider",
    "DmlExecutionProvider",
    "CPUExecutionProvider",
)
# Providers that run the network on a device other than the CPU: with one of them first,
# `executor.depth: auto` runs depth in one pass per device (docs/depth.md, "Depth at scale").
ACCELERATOR_PROVIDERS = frozenset(AUTO_PROVIDERS) - {"CPUExecutionProvider"}
# The cached confidence of a map sits beside it: ``<key>.exr`` and ``<key>.conf.exr``.
CONFIDENCE_SUFFIX = ".conf.exr"
# Distributions that all install the `onnxruntime` module: two of them overwrite each other's files,
# and the one installed last decides which providers exist (CUDA disappears when the CPU package
# lands over the GPU one).
RUNTIME_DISTRIBUTIONS = ("onnxruntime", "onnxruntime-gpu", "onnxruntime-directml", "onnxruntime-openvino")


# ---------------------------------------------------------------------------------------------
# Model spec
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Pre- and post-processing (pure)
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Depth cache (raw model output per image, float32 EXR)
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Runner
# ---------------------------------------------------------------------------------------------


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


def installed_runtimes(version: Callable[[str], str] = importlib.metadata.version) -> list[str]:
    """The ONNX Runtime distributions of :data:`RUNTIME_DISTRIBUTIONS` that are installed.

    version: the metadata lookup (``importlib.metadata.version``; raises PackageNotFoundError).
    """
    found = []
    for name in RUNTIME_DISTRIBUTIONS:
        try:
            version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
        found.append(name)
    return found


def runtime_conflict(installed: Sequence[str]) -> str | None:
    """A warning for more than one installed ONNX Runtime distribution, else None."""
    if len(installed) < 2:
        return None
    keep = next(name for name in installed if name != "onnxruntime")
    return (
        f"{' and '.join(installed)} are installed side by side; they share the onnxruntime module, so "
        f"one overwrote the other and its execution providers may be missing (available now: "
        f"{', '.join(ort.get_available_providers())}). Keep one: "
        f"pip uninstall -y {' '.join(installed)} && pip install {keep}"
    )


@functools.cache
def _warn_about_runtimes() -> None:
    """Warn once per process when several ONNX Runtime distributions are installed."""
    message = runtime_conflict(installed_runtimes())
    if message is not None:
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def resolve_providers(requested: str | Sequence[str] | None, available: Sequence[str], fixed_size: bool) -> list[str]:
    """ONNX Runtime execution providers to use, in priority order.

    requested: ``auto``/None keeps those of :data:`AUTO_PROVIDERS` that are available (TensorRT
    only for fixed-size inputs; CPU is always last); a list is used as given, and each must be
    available.
    """
    if requested is None or requested == "auto":
        return [p for p in AUTO_PROVIDERS if p in available and (fixed_size or p != "TensorrtExecutionProvider")]
    if isinstance(requested, str) or not isinstance(requested, Sequence) or not requested:
        raise ModelSpecError(f"providers must be 'auto' or a non-empty list of provider names, got {requested!r}")
    missing = [p for p in requested if p not in available]
    if missing:
        raise ModelSpecError(
            f"execution providers {missing} are not offered by this onnxruntime; available: {list(available)} "
            "(onnxruntime-gpu instead of onnxruntime brings CUDA and TensorRT: see the README, 'Installing')"
        )
    return list(requested)


_sessions_created = 0


def sessions_created() -> int:
    """How many ONNX Runtime sessions this process has opened (each one loads a model copy)."""
    return _sessions_created


def create_session(path: Path, providers: Sequence[str], threads: int | None) -> ort.InferenceSession:
    """An ONNX Runtime session: ``threads`` intra-op threads (None: all cores), one inter-op."""
    global _sessions_created
    _sessions_created += 1
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or 0
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only: provider fallbacks are not the user's problem
    # TensorRT engines take minutes to build: keep them beside the downloaded models.
    trt = {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(zoo.cache_dir() / "tensorrt")}
    chosen = [(p, trt) if p == "TensorrtExecutionProvider" else p for p in providers]
    try:
        return ort.InferenceSession(str(path), options, providers=chosen)
    except Exception as error:  # onnxruntime raises its own Fail/InvalidGraph/RuntimeException types
        raise ModelSpecError(f"onnxruntime cannot load {path}: {error}") from error


def signature(values: Sequence[Any]) -> list[TensorSignature]:
    """ONNX Runtime NodeArgs (``session.get_inputs()``) -> TensorSignatures."""
    return [TensorSignature(v.name, v.type, tuple(v.shape)) for v in values]


def run_session(
    session: ort.InferenceSession, names: Sequence[str], feeds: Mapping[str, np.ndarray], provider_order: Sequence[str]
) -> list[np.ndarray]:
    """The outputs ``names`` of one inference call of a session opened with ``provider_order``.
    On CUDA through I/O binding: ONNX Runtime allocates the outputs on the device and copies them
    back once, after the run (not verified on a GPU here)."""
    cuda = "CUDAExecutionProvider"
    if cuda not in provider_order or session.get_providers()[0] != cuda:
        return session.run(list(names), dict(feeds))
    binding = session.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    for name in names:
        binding.bind_output(name, "cuda")
    session.run_with_iobinding(binding)
    return binding.copy_outputs_to_cpu()


BoundT = TypeVar("BoundT")


@dataclass
class OnnxNetwork(Generic[BoundT]):
    """A network bound to its spec (``bound``), with the ONNX Runtime session it runs on: the
    depth model and the inpainting model. The session is dropped when pickled and recreated on
    first use, so a network can be sent to worker processes.

    cache_dir: where results are kept by content key (local path or URL, read and written with
    ``storage``, the run's storage options); None: no cache.
    """

    name: str
    path: Path
    sha256: str
    bound: BoundT
    provider_order: list[str]
    threads: int | None = None
    batch_size: int = DEFAULT_BATCH_SIZE
    cache_dir: str | None = None
    storage: Storage = DEFAULT
    _session: ort.InferenceSession | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_session": None}

    @property
    def session(self) -> ort.InferenceSession:
        if self._session is None:
            self._session = create_session(self.path, self.provider_order, self.threads)
        return self._session

    @property
    def providers(self) -> list[str]:
        """The providers the session actually runs on."""
        return list(self.session.get_providers())


@dataclass
class DepthModel(OnnxNetwork[BoundSpec]):
    """A bound depth network. Build it with :func:`load_depth_model`.

    flip_consistency: also predict each mirrored image (predictions carry a confidence).
    """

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
        misses = [i for i, result in enumerate(results) if result is None]
        for i, prediction in zip(misses, self.infer([images[i] for i in misses]), strict=True):
            results[i] = prediction if prediction.error else self.store(prediction, paths[i])
        return results  # type: ignore[return-value]

    def cache_file(self, image: np.ndarray, cache_dir: str | os.PathLike[str]) -> str:
        """Where ``image``'s map is cached under ``cache_dir`` (its key hashes the pixels)."""
        return cache_path(cache_dir, cache_key(self.sha256, self.spec, image))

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
            cached = load_cached_with_focal(path, self.storage)
            if cached is None or cached[0].shape != image.shape[:2]:
                results.append(None)
                continue
            depth, focal = cached
            confidence = load_cached(confidence_path(path), self.storage) if self.flip_consistency else None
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
            outputs = self._run(self._output_names(), make_batch(inputs[window], places[window], self.bound))
            found += self._decode(outputs, places[window], inputs[window])
        if not self.flip_consistency:
            return found
        return [
            with_flip_confidence(direct, mirrored)
            for direct, mirrored in zip(found[: len(images)], found[len(images) :], strict=True)
        ]

    def _output_names(self) -> list[str]:
        """The graph outputs one call reads: the map, then focal length or point-map mask and scale."""
        points = self.spec.points
        extras = (points.mask, points.scale) if points is not None else (self.spec.focal_output,)
        return [name for name in (self.spec.output, *extras) if name is not None]

    def _decode(
        self, outputs: list[np.ndarray], placements: Sequence[Placement], images: Sequence[np.ndarray]
    ) -> list[DepthPrediction]:
        """The predictions of one call's outputs (see :meth:`_output_names`)."""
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

    def _run(self, names: list[str], batch: np.ndarray) -> list[np.ndarray]:
        """One inference call (:func:`run_session`)."""
        assert self.spec.input is not None, "bind_spec names the image input"
        return run_session(self.session, names, {self.spec.input: batch, **self.bound.extra_feeds}, self.provider_order)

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
        digest = zoo.sha256_file(path)
        warnings.warn(builtin.WARNING, builtin.BuiltinModelWarning, stacklevel=3)
    elif model in zoo.ZOO:
        base = zoo.ZOO[model].spec
        path, digest = zoo.verified_model_path(model)
    elif model in zoo.INPAINT_ZOO:
        raise ModelSpecError(f"zoo model {model!r} is an inpainting network (synthesis.inpaint_model), not a depth model")
    else:
        path = Path(model).expanduser()
        if not path.is_file():
            raise ModelSpecError(
                f"unknown depth model {model!r}: not 'builtin', not a zoo model ({', '.join(zoo.ZOO)}) "
                "and not an existing .onnx file"
            )
        if override is None:
            raise ModelSpecError(f"depth.spec is required for the model file {model!r} (normalisation, output_kind, ...)")
        base = None
        digest = zoo.sha256_file(path)
    if override is not None and not isinstance(override, Mapping):
        raise ModelSpecError(f"depth.spec must be a mapping, got {override!r}")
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
    requested = providers if providers is not None else config.providers
    _warn_about_runtimes()
    order = resolve_providers(requested, ort.get_available_providers(), fixed_size)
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


# ---------------------------------------------------------------------------------------------
# Inspection
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# Precomputed depth maps
# ---------------------------------------------------------------------------------------------
