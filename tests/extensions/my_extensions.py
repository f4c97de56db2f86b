"""A user's own step, optional member and synthesis method, in a module outside mfsgen/.

docs/ARCHITECTURE.md ("What a change touches") points here: nothing of mfsgen/ changes to add
them. `EdgeStep` gives an extension field (``edge_map``, kept in ``Sample.extra``); the member
``edges.png`` declares that it needs it and is registered on import, so every process that
imports the step (the run's workers unpickle it) knows the member; ``SHIFT`` is a synthesis method
named by its import path, so pipelines and online loaders use it like a built-in one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mfsgen.common.codecs import decode_mask, encode_mask
from mfsgen.common.settings import setting
from mfsgen.common.steps import Sample, SampleStep
from mfsgen.shards.members import EncodeOptions, Member, SampleViews, register_member
from mfsgen.synthesis.methods import Method
from mfsgen.synthesis.result import SynthesisResult
from mfsgen.synthesis.shared import OtherImages, sample_stats
from mfsgen.synthesis.warp import warp_with_zbuffer


@dataclass(frozen=True)
class EdgeSettings:
    threshold: float = setting(8.0, minimum=0, help="grey-level gradient above which a pixel is an edge")


class EdgeStep(SampleStep):
    """Marks the input image's edges: (H, W) bool, True where the grey gradient exceeds the threshold."""

    name = "edges"
    Settings = EdgeSettings
    needs = ("image",)
    gives = ("edge_map",)

    def __init__(self, settings: EdgeSettings) -> None:
        self.settings = settings

    def process(self, sample: Sample) -> None:
        assert sample.image is not None
        rows, columns = np.gradient(sample.image.mean(axis=2))
        sample.extra["edge_map"] = np.hypot(rows, columns) > self.settings.threshold


def _encode_edges(edges: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_mask(edges, options.png_level, options.png_encoder)


def _edges(views: SampleViews) -> np.ndarray:
    return np.asarray(views.fields["edge_map"], bool)


EDGES = register_member(
    Member(
        "edges.png", "edges", "edges", _encode_edges, decode_mask, "(H, W) bool, 255 on the left view's edges",
        "left", "nearest", produce=_edges, needs=("edge_map",),
    )
)  # fmt: skip


@dataclass(frozen=True)
class ShiftSettings:
    method: str = setting("tests.extensions.my_extensions:SHIFT", help="this method's import path")
    shift: tuple[float, float] = setting((2.0, 6.0), minimum=0, help="[low, high] px: the constant disparity drawn")


def run_shift(
    image: np.ndarray, depth: np.ndarray | None, depth_kind: str, others: OtherImages, seed: int, settings: ShiftSettings
) -> SynthesisResult:
    """A fronto-parallel plane: one disparity drawn from ``settings.shift`` (px) for every pixel;
    the depth is not used, holes stay black."""
    disparity = np.full(image.shape[:2], np.random.default_rng(seed).uniform(*settings.shift), np.float32)
    warp = warp_with_zbuffer(image, disparity)
    stats = sample_stats(disparity, warp.covered, scale=float(disparity[0, 0]), fill="black")
    return SynthesisResult(warp.right, disparity, warp.covered, stats, right_disparity=warp.right_disparity)


SHIFT = Method("tests.extensions.my_extensions:SHIFT", ShiftSettings, run_shift, uses_depth=False)
