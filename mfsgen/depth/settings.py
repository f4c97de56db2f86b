"""The depth step's settings: where depth comes from (docs/depth.md). Apart from the step so that
:func:`mfsgen.depth.onnx_model.load_depth_model` validates a ``depth:`` section with them too."""

from __future__ import annotations

from dataclasses import dataclass

from mfsgen.common.settings import setting
from mfsgen.depth.builtin import BUILTIN
from mfsgen.depth.kinds import DepthKind
from mfsgen.depth.spec import ModelSpec

# Images per inference call: small enough for CPU memory at 518 px, large enough to batch.
DEFAULT_BATCH_SIZE = 4

PRECOMPUTED = "precomputed"


@dataclass(frozen=True)
class PrecomputedSettings:
    """Depth maps from files, one per image (docs/depth.md, "Precomputed depth")."""

    pattern: str = setting(minLength=1, help="the map of each image: {stem}, {name}, {relpath}; relative to its input root")
    kind: DepthKind = setting(
        help="what the files hold: inverse_depth, depth, metric_depth (metres), or disparity in pixels (used as is)"
    )
    scale: float = setting(1.0, exclusiveMinimum=0, help="multiplies every value (e.g. 1/256 for KITTI's 16-bit PNGs)")
    max_holes: float = setting(
        0.5,
        minimum=0,
        maximum=1,
        help="the largest share of a map's pixels without a value (a disparity PNG's 0, NaN...); a sparser map "
        "(LiDAR ground truth) fails as depth.invalid",
    )


@dataclass(frozen=True)
class DepthSettings:
    """Where depth comes from (docs/depth.md)."""

    model: str = setting(BUILTIN, minLength=1, help="builtin | a zoo name | path/to/model.onnx (+ spec) | precomputed")
    spec: dict | None = setting(
        None, overrides=ModelSpec, help="how to feed the model and read its output (docs/depth.md); overrides a zoo entry's spec"
    )
    providers: str | list[str] = setting("auto", help="ONNX Runtime execution providers: auto, or a list in priority order")
    batch_size: int = setting(DEFAULT_BATCH_SIZE, minimum=1, help="images per inference call (images of equal inference size)")
    cache: bool = setting(False, help="keep each raw depth map (EXR) for reruns and online training")
    cache_dir: str | None = setting(None, help="where the depth cache lives (default OUT/depth_cache)")
    precomputed: PrecomputedSettings | None = setting(None, help="the files, when model is 'precomputed'")
    flip_consistency: bool = setting(
        False,
        help="also predict each mirrored image (one more network input per image) and store the per-pixel "
        "confidence 1 - |D - unflip(D(flipped))| on normalised inverse depth as conf.png (docs/depth.md)",
    )

    def __post_init__(self) -> None:
        if self.flip_consistency and self.model == PRECOMPUTED:
            raise ValueError("flip_consistency: needs a depth network; precomputed maps have no mirrored prediction")
        if self.model == PRECOMPUTED and self.precomputed is None:
            raise ValueError("precomputed: required when depth.model is 'precomputed'")
        if self.precomputed is not None and self.model != PRECOMPUTED:
            raise ValueError("precomputed: only allowed when depth.model is 'precomputed'")
