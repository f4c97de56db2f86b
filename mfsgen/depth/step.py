"""The depth step: one depth source per run (an ONNX network, the built-in model, files, or the
cache a depth pass filled).

Every source implements :class:`DepthSource`: it fills each sample's ``depth`` and says what the
map is (``depth_kind``): relative inverse depth, or pixel disparity that synthesis uses as is. The
source, not a synthesis setting, decides that, so a model whose spec says ``output_kind:
disparity`` is never rescaled by a random scale.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from typing import Protocol

from mfsgen.common.settings import to_dict
from mfsgen.common.steps import DepthInfo, InputRecord, Sample, Step, StepResources, prepared_images
from mfsgen.depth.builtin import BuiltinModelWarning
from mfsgen.depth.onnx_model import DepthModel, DepthPrediction, load_depth_model
from mfsgen.depth.precomputed import load_precomputed, match_image_size
from mfsgen.depth.settings import PRECOMPUTED, DepthSettings, PrecomputedSettings


class DepthSource(Protocol):
    """Fills ``depth``, ``depth_kind`` and ``depth_info`` of live samples whose ``image`` is set;
    a sample whose depth is unusable is failed (``sample.fail``), the others go on."""

    def predict(self, samples: Sequence[Sample]) -> None: ...


def _fill(sample: Sample, model: DepthModel, prediction: DepthPrediction, depth_cache: str | None) -> None:
    sample.depth, sample.depth_kind = prediction.depth, prediction.kind
    sample.depth_confidence = prediction.confidence
    sample.depth_info = DepthInfo(
        model=model.name,
        model_sha256=model.sha256,
        inference_size="x".join(map(str, prediction.inference_size)),
        depth_cache=depth_cache,
        focal_px=prediction.focal_px,
    )


class NetworkSource:
    """An ONNX depth network (a zoo model, the built-in model or a file), batched."""

    def __init__(self, model: DepthModel) -> None:
        self.model = model

    def predict(self, samples: Sequence[Sample]) -> None:
        for sample, prediction in zip(samples, self.model.predict(prepared_images(samples)), strict=True):
            if prediction.error:
                sample.fail("depth", "depth.invalid", prediction.error)
                continue
            _fill(sample, self.model, prediction, prediction.cache_path)


class CacheSource:
    """Maps a depth pass has put in the cache (docs/depth.md, "Depth at scale"); never runs the
    network. ``model`` is the bound network, without a session: it names the cache files.

    cache_dir: where the pass stored the maps. failures: input index -> (code, detail) of the
    samples the pass failed in its depth step, failed here alike. record_path: whether rows name
    the cached file (the user's depth cache) or not (a run-private transport cache).
    """

    def __init__(self, model: DepthModel, cache_dir: str, failures: Mapping[int, tuple[str, str]], record_path: bool) -> None:
        self.model = model
        self.cache_dir = cache_dir
        self.failures = failures
        self.record_path = record_path

    def predict(self, samples: Sequence[Sample]) -> None:
        found, paths = self.model.lookup(prepared_images(samples), self.cache_dir)
        for sample, prediction, path in zip(samples, found, paths, strict=True):
            if sample.index in self.failures:
                sample.fail("depth", *self.failures[sample.index])
            elif prediction is None:
                sample.fail("depth", "depth.cache_missing", f"the depth pass left no map of {sample.source} at {path}")
            else:
                _fill(sample, self.model, prediction, prediction.cache_path if self.record_path else None)


class FileSource:
    """Precomputed maps, resized to each image (pixel disparity rescaled with the width)."""

    def __init__(self, settings: PrecomputedSettings, inputs: Sequence[InputRecord]) -> None:
        self.settings = settings
        self.inputs = inputs

    def predict(self, samples: Sequence[Sample]) -> None:
        files = self.settings
        for sample in samples:
            item = self.inputs[sample.index]
            try:
                raw = load_precomputed(files.pattern, files.kind, item.path, item.root, files.scale)
                sample.depth = match_image_size(raw, prepared_images([sample])[0].shape[:2], files.kind)
            except FileNotFoundError as error:
                sample.fail("depth", "depth.missing", str(error))
                continue
            except (OSError, ValueError) as error:
                sample.fail("depth", "depth.unreadable", str(error))
                continue
            sample.depth_kind = files.kind
            sample.depth_info = DepthInfo(model=PRECOMPUTED)


def network(settings: DepthSettings, resources: StepResources) -> DepthModel:
    """The depth network of ``settings``, loaded once per process (binding the spec to the graph
    and verifying a zoo model's SHA-256). Raises ModelSpecError / FileNotFoundError."""

    def load() -> DepthModel:
        with warnings.catch_warnings():
            # the runner has warned about the built-in model once for the whole run
            warnings.simplefilter("ignore", BuiltinModelWarning)
            return load_depth_model(
                settings, threads=resources.threads, cache_dir=resources.cache_dirs["depth"], store=resources.storage
            )

    key = ("depth", json.dumps(to_dict(settings), sort_keys=True), resources.threads, resources.cache_dirs["depth"])
    return resources.shared(key, load)


class DepthStep(Step):
    """Depth for a batch of prepared images, from the run's one depth source: the network or files
    of its settings, or the source the runner provides (a depth pass's cache)."""

    name = "depth"
    Settings = DepthSettings
    needs = ("image",)
    gives = ("depth", "depth_kind", "depth_info")

    def __init__(self, source: DepthSource) -> None:
        self.source = source

    @classmethod
    def requirements(cls, settings: DepthSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return cls.needs, cls.gives + (("depth_confidence",) if settings.flip_consistency else ())

    @classmethod
    def batch_size(cls, settings: DepthSettings) -> int:
        return settings.batch_size

    @classmethod
    def build(cls, settings: DepthSettings, resources: StepResources) -> DepthStep:
        if cls.name in resources.provided:
            return cls(resources.provided[cls.name])
        if settings.precomputed is not None:
            return cls(FileSource(settings.precomputed, resources.inputs))
        return cls(NetworkSource(network(settings, resources)))

    def __call__(self, samples: Sequence[Sample]) -> None:
        self.source.predict(samples)
