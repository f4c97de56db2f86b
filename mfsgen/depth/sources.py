"""The depth sources: what fills a sample's depth (an ONNX network, precomputed files, or the
cache a depth pass filled), one class each behind :class:`DepthSource`."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

from mfsgen.common.steps import DepthInfo, InputRecord, Sample, prepared_images
from mfsgen.depth.onnx_model import DepthModel, DepthPrediction
from mfsgen.depth.precomputed import InvalidDepthError, load_precomputed, match_image_size, resolve_pattern
from mfsgen.depth.settings import PRECOMPUTED, PrecomputedSettings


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


def shared_files(pattern: str, inputs: Sequence[InputRecord]) -> dict[int, list[int]]:
    """Input index -> the inputs (it among them) whose images ``pattern`` gives one file, for those
    it gives to more than one (a ``{stem}`` pattern over folders that reuse names: each of
    KITTI's drives has a 0000000000.png)."""
    users: dict[Path, list[int]] = {}
    for item in inputs:
        if item.error is None:  # an entry the listing ruled out reads no file
            try:
                users.setdefault(resolve_pattern(pattern, item.path, item.root), []).append(item.index)
            except ValueError:
                continue  # that input's own failure, reported when it is made
    return {i: group for group in users.values() if len(group) > 1 for i in group}


class FileSource:
    """Precomputed maps, resized to each image (pixel disparity rescaled with the width)."""

    def __init__(self, settings: PrecomputedSettings, inputs: Sequence[InputRecord], sharing: Mapping[int, list[int]]) -> None:
        """sharing: `shared_files` of the pattern over ``inputs`` (made once per process: a shard's
        steps are built for each shard, and the map reads the whole list)."""
        self.settings = settings
        self.inputs = inputs
        self.sharing = sharing

    def predict(self, samples: Sequence[Sample]) -> None:
        files = self.settings
        for sample in samples:
            item = self.inputs[sample.index]
            sharers = self.sharing.get(sample.index, [])
            if sharers:
                other = self.inputs[next(i for i in sharers if i != sample.index)]
                more = f" and {len(sharers) - 2} more" if len(sharers) > 2 else ""
                sample.fail(
                    "depth",
                    "depth.ambiguous",
                    f"depth.precomputed.pattern {files.pattern!r} gives this image the same file as {other.source} "
                    f"(input {other.index}){more}: name the files by {{relpath}}",
                )
                continue
            try:
                raw = load_precomputed(files.pattern, files.kind, item.path, item.root, files.scale)
                sample.depth = match_image_size(raw, prepared_images([sample])[0].shape[:2], files.kind, files.max_holes)
            except FileNotFoundError as error:
                sample.fail("depth", "depth.missing", str(error))
                continue
            except InvalidDepthError as error:
                sample.fail("depth", "depth.invalid", str(error))
                continue
            except (OSError, ValueError) as error:
                sample.fail("depth", "depth.unreadable", str(error))
                continue
            sample.depth_kind = files.kind
            sample.depth_info = DepthInfo(model=PRECOMPUTED)
