"""``synthesize``: image + monocular depth -> synthetic right view and disparity target.

Composes the stages of paper §3.1–3.3: disparity (random scale) -> sharpening -> forward warp
with z-buffer -> occlusion fill (background, black, inpaint or a network), and reports the
per-sample statistics the index stores.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mfsgen.common.arrays import as_rgb
from mfsgen.common.settings import build, setting, to_dict
from mfsgen.depth.kinds import DepthKind, as_depth_kind, to_inverse_depth
from mfsgen.synthesis.disparity import (
    DEFAULT_BASELINE,
    DEFAULT_FOV_DEGREES,
    WIDTH_RULES,
    FocalRule,
    Normalise,
    ScaleRule,
    choose_focal,
    disparity_from_inverse_depth,
    disparity_from_metric_depth,
    sample_scale,
)
from mfsgen.synthesis.fill import BackgroundFill
from mfsgen.synthesis.inpaint import inpaint_holes
from mfsgen.synthesis.inpaint_model import Inpainter, InpaintModelSettings
from mfsgen.synthesis.result import Stat, SynthesisResult
from mfsgen.synthesis.shared import sample_stats
from mfsgen.synthesis.sharpen import sharpen as sharpen_disparity
from mfsgen.synthesis.views import DEFAULT_VIEWS, ExtraView, ViewFill, check_views, extra_baselines, make_views
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, WarpResult, warp_with_zbuffer


@dataclass(frozen=True)
class SynthesisSettings:
    """How the paper's method makes a sample (paper §3.1–3.3; docs/synthesis.md).

    Types, choices, bounds and defaults here are the manifest schema's (mfsgen.common.settings);
    ``__post_init__`` adds the checks across fields that a schema cannot say.
    """

    method: Literal["mfs"] = setting("mfs", help="the synthesis method: the paper's")
    rule: ScaleRule = setting(
        "paper",
        help="scale rule for s: paper U[50, 225]; released U[50, 192] with a 1 % tail; width; "
        "zerostereo (ZeroStereo's width-relative rule); metric: d = f B / Z from metric depth (no s)",
    )
    max_disparity: tuple[float, float] | None = setting(
        None,
        exclusiveMinimum=0,
        help="[low, high] range of s replacing the rule's (fractions of the width for rules width, zerostereo); "
        "for rule metric the bounds on the largest disparity (px, default [1, 225])",
    )
    normalise: Normalise = setting("max", help="inverse depth normalisation before scaling: max or minmax")
    sharpen: bool = setting(True, help="depth sharpening: flying pixels take the nearest non-flying disparity")
    sharpen_threshold: float = setting(3.0, minimum=0, help="Sobel response (px) above which a pixel is flying")
    dilate: bool = setting(False, help="dilate the disparity (3x3 ellipse) before sharpening, as ZeroStereo does")
    fill: Literal["background", "black", "inpaint", "inpaint_model"] = setting(
        "background",
        help="hole fill: a colour-matched other image, black (the ablation), inpaint (from the farther "
        "surface beside each hole, depth-aware, no other image) or inpaint_model (an ONNX inpainting network)",
    )
    inpaint_model: str | InpaintModelSettings = setting(
        InpaintModelSettings(),
        help="fill inpaint_model: the network, a zoo name or path, or {model, spec, providers, batch_size, cache} "
        "(docs/inpaint.md)",
    )
    discontinuity: float = setting(
        DEFAULT_DISCONTINUITY, minimum=0, help="disparity step (px) between neighbours above which the warp splits surfaces"
    )
    baseline: tuple[float, float] = setting(
        DEFAULT_BASELINE, exclusiveMinimum=0, help="rule metric: [low, high] stereo baseline B ~ U[low, high], metres"
    )
    fov: float = setting(
        DEFAULT_FOV_DEGREES,
        exclusiveMinimum=0,
        exclusiveMaximum=180,
        help="rule metric: horizontal field of view (degrees) giving the focal length when there is no other",
    )
    focal: FocalRule = setting(
        "auto",
        help="rule metric: the focal length: auto = the depth model's, else the image's EXIF, else fov; "
        "exif = EXIF, else fov (ignores the model's); fov = always fov",
    )
    views: tuple[float, ...] = setting(
        DEFAULT_VIEWS,
        minItems=1,
        help="baselines of the views to make, multiples of the drawn scale: 1.0 is the right view (always made), "
        "negative values views left of the source, fractions views in between, e.g. [-1.0, 0.5, 1.0, 2.0] "
        "(docs/synthesis.md, 'Many views')",
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "views", check_views(self.views))
        model = self.inpaint_model
        if isinstance(model, str):  # the short form names just the model
            model = InpaintModelSettings(model=model)
            object.__setattr__(self, "inpaint_model", model)
        if self.fill == "inpaint_model" and not model.model:
            raise ValueError("inpaint_model: fill 'inpaint_model' needs its model (a zoo name or a model file)")
        if self.dilate and not self.sharpen:
            raise ValueError("dilate: true needs sharpen: true (dilation is part of sharpening)")
        bounds = self.max_disparity
        if bounds is not None:
            if not bounds[0] <= bounds[1]:
                raise ValueError(f"max_disparity: {list(bounds)} has its lower bound above its upper bound")
            if self.rule in WIDTH_RULES and bounds[1] > 1:
                raise ValueError(
                    f"max_disparity: for rule {self.rule!r} it is in fractions of the width (<= 1), got {list(bounds)}"
                )
            if self.rule not in WIDTH_RULES and bounds[1] < 1:
                # a range meant for a width rule (zerostereo's [0.05, 0.3]) kept after changing the
                # rule: every sample's right view would be its left one, shifted by under a pixel
                raise ValueError(
                    f"max_disparity: for rule {self.rule!r} it is in pixels, and {list(bounds)} gives no disparity "
                    f"of even 1 px (no parallax); fractions of the width are for rules {', '.join(WIDTH_RULES)}"
                )
        if not self.baseline[0] <= self.baseline[1]:
            raise ValueError(f"baseline: {list(self.baseline)} has its lower bound above its upper bound")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> SynthesisSettings:
        """Settings from a mapping (a manifest's ``synthesis`` section); errors name the key."""
        return build(cls, values, "synthesis")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON values (max_disparity as a list) that ``from_dict`` maps back."""
        return to_dict(self)


def _generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    if rng is None or isinstance(rng, np.random.Generator):
        return np.random.default_rng(rng)
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise ValueError(f"rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}")


class _StageClock:
    """Adds the seconds since the previous lap to ``timings[stage]``; a no-op without timings."""

    def __init__(self, timings: dict[str, float] | None) -> None:
        self.timings = timings
        self.last = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self.last
            self.last = now


def synthesize(
    image: np.ndarray,
    depth: np.ndarray,
    background: np.ndarray | None = None,
    *,
    rng: np.random.Generator | int | None = None,
    depth_kind: str = "inverse_depth",
    timings: dict[str, float] | None = None,
    focal_px: float | None = None,
    exif_focal_px: float | None = None,
    config: SynthesisSettings | None = None,
    inpainter: Inpainter | None = None,
    **settings: Any,
) -> SynthesisResult:
    """Make a stereo training sample from one image and its monocular depth.

    image: (H, W, 3) uint8 RGB, the left view. depth: (H, W) real, the model output, interpreted by
    ``depth_kind``: ``inverse_depth`` (relative, the default), ``depth``, ``metric_depth`` (metres:
    rule ``metric`` makes d = f B / Z), or ``disparity`` (pixels, used as is with no random scale);
    invalid values are handled as documented in ``mfsgen.depth.kinds.to_inverse_depth``.
    background: (h, w, 3) uint8 RGB of any size, a different image of the collection, for the
    holes; required for ``fill="background"`` (ValueError otherwise), ignored by ``black``,
    ``inpaint`` (the holes from the farther surface beside them, ``mfsgen.synthesis.inpaint``) and
    ``inpaint_model`` (the network ``inpainter``). rng: Generator or int seed; the result is a
    deterministic function of it (None: fresh entropy). timings: if given, seconds spent per stage
    (``disparity``, ``sharpen``, ``warp``, ``fill``, and ``views``, the extra views' warps and fills)
    are added to it, for benchmarks and the run summary.
    focal_px: the focal length in pixels at the image's resolution, when the depth source gives one
    (Depth Pro, Metric3D). exif_focal_px: the image's EXIF's, same pixels. Rule ``metric`` picks one
    of them or the ``fov`` setting as ``focal`` says (``choose_focal``) and reports which in the
    ``focal_source`` statistic.
    config: settings already built (the synthesis step's, checked once per run); or settings: fields
    of ``SynthesisSettings``, checked here (not both). inpainter: for ``fill="inpaint_model"``, the
    loaded network (``inpaint_model.load_inpaint_model``), which changes only hole pixels; the
    synthesis step passes ``FillLater()`` and fills a whole batch's holes in batched calls.
    """
    config = _settings(config, settings)
    image, kind = _checked_inputs(image, depth, depth_kind, config, background, inpainter)
    clock = _StageClock(timings)
    disparity, scale, metric_stats = _disparity(depth, kind, config, _generator(rng), focal_px, exif_focal_px)
    clock.lap("disparity")
    disparity, flying_fraction, all_flying = _sharpen(disparity, config)
    clock.lap("sharpen")
    warp = warp_with_zbuffer(image, disparity, discontinuity=config.discontinuity)
    clock.lap("warp")
    filler = _background_fill(image, background, config)
    right = _fill(warp, filler, config, inpainter)
    clock.lap("fill")
    views = _views(image, disparity, config, lambda view: _fill(view, filler, config, inpainter))
    if views:
        clock.lap("views")
    collisions = warp.collisions / disparity.size
    stats = sample_stats(disparity, warp.covered, scale=scale, fill=config.fill, collision_fraction=collisions,
                         flying_fraction=flying_fraction, all_flying=all_flying)  # fmt: skip
    stats |= metric_stats  # after the index's columns, in its order
    return SynthesisResult(
        right=right, disparity=disparity, covered=warp.covered, stats=stats, right_disparity=warp.right_disparity, views=views
    )


def _settings(config: SynthesisSettings | None, settings: Mapping[str, Any]) -> SynthesisSettings:
    """``config``, or the settings built from ``settings`` (ValueError when both are given)."""
    if config is None:
        return SynthesisSettings.from_dict(settings)
    if settings:
        raise ValueError(f"give either config or settings, not both (got config and {sorted(settings)})")
    return config


def _checked_inputs(
    image: np.ndarray,
    depth: np.ndarray,
    depth_kind: str,
    config: SynthesisSettings,
    background: np.ndarray | None,
    inpainter: Inpainter | None,
) -> tuple[np.ndarray, DepthKind]:
    """The image as (H, W, 3) uint8 RGB and the depth kind; ValueError when either is not one, the
    depth is not the image's size or the fill lacks what it fills from."""
    kind = as_depth_kind(depth_kind)
    image = as_rgb(image)
    height, width = image.shape[:2]
    if np.shape(depth) != (height, width):
        raise ValueError(f"depth must be (H, W) = {(height, width)} like the image, got shape {np.shape(depth)}")
    if config.fill == "background" and background is None:
        raise ValueError('fill="background" needs a background image; pass one or set fill="black" or "inpaint"')
    if config.fill == "inpaint_model" and inpainter is None:
        raise ValueError('fill="inpaint_model" needs the loaded network: inpainter=load_inpaint_model(settings.inpaint_model)')
    return image, kind


def _sharpen(disparity: np.ndarray, config: SynthesisSettings) -> tuple[np.ndarray, float, bool]:
    """The disparity sharpened as ``config`` says ((H, W) float32, pixels), the fraction of its
    pixels that were flying and whether all were (0.0 and False without sharpening)."""
    if not config.sharpen:
        return disparity, 0.0, False
    sharpened, flying = sharpen_disparity(disparity, config.sharpen_threshold, config.dilate)
    return sharpened, float(np.count_nonzero(flying) / flying.size), bool(flying.all())


def _disparity(
    depth: np.ndarray,
    kind: DepthKind,
    config: SynthesisSettings,
    generator: np.random.Generator,
    focal_px: float | None,
    exif_focal_px: float | None,
) -> tuple[np.ndarray, float, dict[str, Stat]]:
    """The disparity of the left view ((H, W) float32, pixels), its scale s (pixels; the largest
    input disparity when the depth is a disparity, which draws no scale) and rule metric's
    statistics (``METRIC_STAT_KEYS``, ``METRIC_TEXT_KEYS``; empty for the other rules)."""
    width = np.shape(depth)[1]
    if kind == "disparity":
        disparity = to_inverse_depth(depth, "disparity")
        return disparity, float(disparity.max()), {}
    if config.rule == "metric":
        if kind != "metric_depth":
            # The depth kind comes from the depth source, so this is only known per sample.
            raise ValueError(f"rule 'metric' needs metric depth (a model with output_kind metric_depth), got {kind!r}")
        focal, source = choose_focal(config.focal, width, config.fov, focal_px, exif_focal_px)
        drawn = float(generator.uniform(*config.baseline))
        disparity, baseline = disparity_from_metric_depth(depth, focal, drawn, config.max_disparity)
        return disparity, float(disparity.max()), {"baseline": baseline, "focal_px": focal, "focal_source": source}
    scale = sample_scale(generator, width, config.rule, config.max_disparity)
    return disparity_from_inverse_depth(to_inverse_depth(depth, kind), scale, config.normalise), scale, {}


def _background_fill(image: np.ndarray, background: np.ndarray | None, config: SynthesisSettings) -> BackgroundFill | None:
    """The background fill of every view of the sample (one canvas, one set of colour statistics),
    or None for the other fills."""
    if background is None or config.fill != "background":
        return None
    return BackgroundFill(background, image.shape[0], image.shape[1], image)


def _views(image: np.ndarray, disparity: np.ndarray, config: SynthesisSettings, fill: ViewFill) -> tuple[ExtraView, ...]:
    """The sample's views beyond the right one (``config.views``), each filled by ``fill``."""
    return make_views(image, disparity, extra_baselines(config.views), config.discontinuity, fill, config.fill)


def _fill(warp: WarpResult, filler: BackgroundFill | None, config: SynthesisSettings, inpainter: Inpainter | None) -> np.ndarray:
    """The right view (or another view: its warp's disparities are at the unit baseline too) with
    its holes filled as ``config.fill`` says: (H, W, 3) uint8 RGB."""
    if config.fill == "background":
        assert filler is not None  # synthesize checked the background
        return filler(warp.right, warp.covered)
    if config.fill == "inpaint":
        return inpaint_holes(warp.right, warp.covered, warp.right_disparity, discontinuity=config.discontinuity)
    if config.fill == "inpaint_model":
        assert inpainter is not None  # synthesize checked it
        (right,) = inpainter.fill([warp.right], [~warp.covered])
        return right
    return warp.right
