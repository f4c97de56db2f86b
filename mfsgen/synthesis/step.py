"""The synthesis step: the pipeline's synthesis method over each sample (mfs or a baseline)."""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from typing import Any

from mfsgen.common.failures import SampleError
from mfsgen.common.steps import Sample, SampleStep, Service, ServiceSetup, StartUpError, StepResources, guarded
from mfsgen.depth import zoo
from mfsgen.depth.settings import DepthSettings
from mfsgen.depth.step import depth_kind
from mfsgen.images.step import CollectionImages, ImageLoader, ImageSettings
from mfsgen.onnx.tensors import ModelSpecError
from mfsgen.synthesis.inpaint_model import FillLater, Inpainter, check_inpaint_model, model_fill, run_inpainter
from mfsgen.synthesis.inpaint_pass import inpaint_service
from mfsgen.synthesis.methods import METHODS, get_method


def _check_metric_depth(settings: Any, resources: StepResources) -> None:
    """``rule: metric`` (d = f B / Z) needs depth in metres (or pixel disparity, used as is): with
    the run's depth step relative, every sample would fail as ``synthesis.invalid`` after its
    depth was computed, so the run stops before any image. Raises StartUpError. A depth step of
    one's own says its kind only per sample, and is left to that."""
    depth = resources.settings.get("depth")
    if getattr(settings, "rule", None) != "metric" or not isinstance(depth, DepthSettings):
        return
    kind = depth_kind(depth, resources)
    if kind not in ("metric_depth", "disparity"):
        given = (
            f"depth.precomputed.kind {kind}" if depth.precomputed is not None else f"depth.model {depth.model} (relative depth)"
        )
        raise StartUpError(
            f"synthesis.rule: 'metric' (d = f B / Z) needs depth in metres, and {given} gives none: every sample "
            "would fail as synthesis.invalid; use a metric model (spec output_kind: metric_depth) or files of kind "
            "metric_depth, or another rule"
        )


class SynthesisStep(SampleStep):
    """Fills ``sample.result`` from the left view, its depth (for methods that use depth) and
    other images of the collection.

    With ``fill: inpaint_model`` each sample is made with its holes left open, then the run's
    network fills the holes of all the batch's samples in batched calls.
    """

    name = "synthesis"
    Settings = METHODS["mfs"].settings
    needs = ("image", "depth", "depth_kind")
    gives = ("result",)
    code_settings = ("method",)  # module:METHOD, a method of the user's own

    def __init__(self, settings: Any, others: CollectionImages, inpainter: Inpainter | None = None) -> None:
        """inpainter: the network of a model fill (``fill: inpaint_model``), or the inpaint pass's
        client that serves it from the run's process; else None."""
        self.settings = settings
        self.method = get_method(settings.method)
        self.others = others
        self.inpainter = inpainter

    def __call__(self, samples: Sequence[Sample]) -> None:
        super().__call__(samples)
        live = [s for s in samples if s.ok]
        if self.inpainter is not None and live:
            guarded(self.name, live, self._fill_holes, live)

    def _fill_holes(self, samples: Sequence[Sample]) -> None:
        results = [s.result for s in samples if s.result is not None]
        views = [view for result in results for view in result.views]  # every view's holes in the same calls
        assert self.inpainter is not None
        try:
            filled = self.inpainter.fill(
                [r.right for r in results] + [v.image for v in views], [~r.covered for r in results] + [~v.covered for v in views]
            )
        except ModelSpecError as error:  # an output that is not the images the spec promised
            raise SampleError("synthesis.inpaint_output", str(error)) from error
        for result, right in zip(results, filled[: len(results)], strict=True):
            result.right = right
        for view, image in zip(views, filled[len(results) :], strict=True):
            view.image = image

    @classmethod
    def settings_type(cls, values: Mapping[str, Any]) -> type:
        """The settings dataclass of the chosen method (``mfs``, ``affine``, ...)."""
        method = values.get("method", "mfs")
        try:
            entry = get_method(method)
        except SampleError as error:
            raise ValueError(f"method: {error.detail}") from None
        if "views" in values and entry.one_view is not None:
            raise ValueError(f"views: method {method!r} makes one view only: {entry.one_view}")
        missing = [module for module in entry.requires if importlib.util.find_spec(module) is None]
        if missing:  # fails when the manifest is read, naming the extra
            raise ValueError(
                f"method: {method!r} needs {', '.join(missing)}, from the {entry.extra!r} extra: "
                f"pip install -e '.[{entry.extra}]' in the mfsgen checkout"
            )
        return entry.settings

    @classmethod
    def requirements(cls, settings: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
        needs = cls.needs if get_method(settings.method).uses_depth else ("image",)
        return needs, cls.gives

    @classmethod
    def problems(cls, settings: Any) -> list[str]:
        """A model fill's ``synthesis.inpaint_model`` is a pulled zoo inpainting model or an existing file."""
        fill = model_fill(settings)
        if fill is None:
            return []
        return zoo.model_problems(fill.model, "inpaint", "synthesis.inpaint_model")

    @classmethod
    def caches(cls, settings: Any) -> dict[str, str | None]:
        return {"inpaint": None}  # views a model fill made, with inpaint_model.cache

    @classmethod
    def start_up(cls, settings: Any, resources: StepResources) -> None:
        try:
            check_inpaint_model(settings, resources)
        except (ModelSpecError, FileNotFoundError) as error:
            raise StartUpError(f"synthesis.inpaint_model: {error}") from error
        _check_metric_depth(settings, resources)

    @classmethod
    def service(cls, settings: Any, resources: StepResources, setup: ServiceSetup) -> Service | None:
        """The inpaint pass (``executor.inpaint``; docs/inpaint.md), inline, or None without a model fill."""
        return inpaint_service(model_fill(settings), resources, setup)

    @classmethod
    def build(cls, settings: Any, resources: StepResources) -> SynthesisStep:
        images = resources.settings.get("images", ImageSettings())
        model = model_fill(settings)
        inpainter = None if model is None else run_inpainter(model, resources)
        return cls(settings, CollectionImages(resources.inputs, ImageLoader(images, resources.storage)), inpainter)

    def process(self, sample: Sample) -> None:
        try:
            focal = (
                {"focal_px": sample.depth_info.focal_px, "exif_focal_px": sample.exif_focal_px} if self.method.takes_focal else {}
            )
            sample.result = self.method.run(
                sample.image,
                sample.depth,
                sample.depth_kind,
                self.others.for_sample(sample.index),
                sample.seed,
                self.settings,
                **focal,
                **({"inpainter": FillLater()} if self.inpainter is not None else {}),
            )
        except ValueError as error:  # a map the method cannot use (documented per method)
            if isinstance(error, SampleError):
                raise
            raise SampleError("synthesis.invalid", str(error)) from error
