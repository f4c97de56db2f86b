"""The synthesis step: the pipeline's synthesis method over each sample (mfs or a baseline)."""

from __future__ import annotations

from typing import Any

from mfsgen.common.failures import SampleError
from mfsgen.common.steps import Sample, SampleStep
from mfsgen.synthesis.methods import METHODS, OtherImages, get_method


def settings_class(method: str) -> type:
    """The settings dataclass of synthesis method ``method`` (``mfs``, ``affine``, ...)."""
    if method not in METHODS:
        raise ValueError(f"method: {method!r} is not one of {sorted(METHODS)}")
    return METHODS[method].settings


class SynthesisStep(SampleStep):
    """Fills ``sample.result`` from the left view, its depth and other images of the collection."""

    name = "synthesis"

    def __init__(self, settings: Any, others: OtherImages) -> None:
        self.settings = settings
        self.method = get_method(settings.method)
        self.others = others

    def process(self, sample: Sample) -> None:
        try:
            focal = (
                {"focal_px": sample.depth_info.get("focal_px"), "exif_focal_px": sample.exif_focal_px}
                if self.method.takes_focal
                else {}
            )
            sample.result = self.method.run(
                sample.image,
                sample.depth,
                sample.depth_kind,
                self.others.for_sample(sample.index),
                sample.seed,
                self.settings,
                **focal,
            )
        except ValueError as error:  # a map the method cannot use (documented per method)
            if isinstance(error, SampleError):
                raise
            raise SampleError("synthesis.invalid", str(error)) from error
