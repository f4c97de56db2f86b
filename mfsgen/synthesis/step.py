"""The synthesis step: the pipeline's synthesis method over each sample (mfs or a baseline)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from mfsgen.common.failures import SampleError
from mfsgen.common.steps import Sample, SampleStep, StepResources, guarded
from mfsgen.images.step import CollectionImages, ImageLoader, ImageSettings
from mfsgen.onnx.tensors import ModelSpecError
from mfsgen.synthesis.inpaint_model import FillLater, Inpainter, model_fill, run_inpainter
from mfsgen.synthesis.methods import METHODS, get_method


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
        assert self.inpainter is not None
        try:
            filled = self.inpainter.fill([r.right for r in results], [~r.covered for r in results])
        except ModelSpecError as error:  # an output that is not the images the spec promised
            raise SampleError("synthesis.inpaint_output", str(error)) from error
        for result, right in zip(results, filled, strict=True):
            result.right = right

    @classmethod
    def settings_type(cls, values: Mapping[str, Any]) -> type:
        """The settings dataclass of the chosen method (``mfs``, ``affine``, ...)."""
        try:
            return get_method(values.get("method", "mfs")).settings
        except SampleError as error:
            raise ValueError(f"method: {error.detail}") from None

    @classmethod
    def requirements(cls, settings: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
        needs = cls.needs if get_method(settings.method).uses_depth else ("image",)
        return needs, cls.gives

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
