"""The encode step: a sample's members (PNG, EXR, JSON provenance), ready for the shard writer."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mfsgen import __version__
from mfsgen.common.codecs import (
    DEFAULT_DISPARITY_PRECISION,
    DEFAULT_PNG_ENCODER,
    DEFAULT_PNG_LEVEL,
    PNG_ENCODERS,
    disparity_step,
)
from mfsgen.common.settings import setting, to_dict
from mfsgen.common.steps import Sample, SampleResult, SampleStep, StepResources
from mfsgen.shards.members import (
    OPTIONAL_FIELDS,
    OptionalField,
    SampleViews,
    encode_sample,
    produce_optional,
    provenance,
    view_columns,
)
from mfsgen.synthesis.inpaint_model import model_fill, run_inpainter
from mfsgen.synthesis.methods import recorded_settings


@dataclass(frozen=True)
class EncodeSettings:
    """How members are stored (docs/ARCHITECTURE.md, "Output layout")."""

    png_encoder: Literal["isal", "opencv"] = setting(
        DEFAULT_PNG_ENCODER,
        help="PNG encoder: isal (rows up-filtered, ISA-L deflate; ~4x faster than opencv, slightly smaller) or opencv "
        "(libpng + zlib, up filter; byte-identical to earlier datasets)",
    )
    png_level: int = setting(
        DEFAULT_PNG_LEVEL,
        minimum=0,
        maximum=9,
        help="PNG compression level: ISA-L's 0-3 with png_encoder isal, zlib's 0-9 with opencv "
        "(1 with the up filter: fast, ~6 % larger than zlib's level 3)",
    )
    disparity_precision: str = setting(
        DEFAULT_DISPARITY_PRECISION,
        help="disp.exr precision: exact (every float32 bit, ZIP) or 1/N, N a power of two up to 65536: "
        "rounded to the nearest multiple of 1/N px (error <= 1/(2N) px), stored with PXR24",
    )

    optional_members: tuple[OptionalField, ...] = setting(
        (),
        help=f"members beyond the standard five, any of {', '.join(OPTIONAL_FIELDS)} (mfsgen.shards.members.MEMBERS): "
        "occ.png (left pixels the right view does not see) and disp_right.exr (right-view disparity), for "
        "occlusion-aware losses; conf.png (depth confidence) comes with depth.flip_consistency",
    )

    def __post_init__(self) -> None:
        if len(set(self.optional_members)) != len(self.optional_members):
            raise ValueError(f"optional_members: lists a member twice: {list(self.optional_members)}")
        if self.png_encoder not in PNG_ENCODERS:
            raise ValueError(f"png_encoder: must be one of {sorted(PNG_ENCODERS)}, got {self.png_encoder!r}")
        levels = PNG_ENCODERS[self.png_encoder]
        if self.png_level not in levels:
            raise ValueError(
                f"png_level: png_encoder {self.png_encoder!r} takes {levels.start}-{levels.stop - 1}, got {self.png_level}"
            )
        disparity_step(self.disparity_precision)  # ValueError("disparity_precision: ...")


def sample_stats(result: SampleResult) -> dict[str, float | bool | str]:
    """A synthesis result's statistics as JSON values (all_flying bool, texts str, the rest float),
    then its extra views' (`view_columns`: none for a one-view sample)."""
    stats = {k: (bool(v) if k == "all_flying" else v if isinstance(v, str) else float(v)) for k, v in result.stats.items()}
    return stats | view_columns(result.views)


def synthesised(sample: Sample) -> SampleResult:
    """The sample's synthesis result, which a step before encode gave (the pipeline's needs and
    gives are checked when it loads)."""
    assert sample.result is not None, f"sample {sample.key} reached encode without a synthesis result"
    return sample.result


def left_view(sample: Sample) -> np.ndarray:
    """The stored left view: the method's own when it changed it, else the input image."""
    result = synthesised(sample)
    if result.left is not None:
        return result.left
    assert sample.image is not None, f"sample {sample.key} reached encode without its image"
    return sample.image


class EncodeStep(SampleStep):
    """Fills ``sample.members``; the provenance records everything that made the sample."""

    name = "encode"
    Settings = EncodeSettings
    needs = ("image", "result")
    gives = ("members",)

    def __init__(
        self,
        settings: EncodeSettings,
        run_name: str,
        manifest_seed: int,
        synthesis: Any,
        flip_consistency: bool = False,
        inpaint_model_sha256: str | None = None,
    ) -> None:
        """synthesis: the synthesis step's settings, recorded in every sample's provenance;
        inpaint_model_sha256: the digest of the model fill's network (None: no model fill).
        flip_consistency: the depth step's setting; on, every sample gets conf.png too."""
        self.settings = settings
        self.run_name = run_name
        self.manifest_seed = manifest_seed
        self.synthesis = recorded_settings(synthesis)
        self.flip_consistency = flip_consistency
        self.inpaint_model_sha256 = inpaint_model_sha256
        confidence = ("conf.png",) if flip_consistency and "conf.png" not in settings.optional_members else ()
        # many views: the right view's own disparity too, so that it pairs with every other view
        views = getattr(synthesis, "views", (1.0,))
        right = ("disp_right.exr",) if len(views) > 1 and "disp_right.exr" not in settings.optional_members else ()
        self.optional_fields: tuple[str, ...] = (*settings.optional_members, *right, *confidence)

    @classmethod
    def requirements(cls, settings: EncodeSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
        confidence = ("depth_confidence",) if "conf.png" in settings.optional_members else ()
        return cls.needs + confidence, cls.gives

    @classmethod
    def build(cls, settings: EncodeSettings, resources: StepResources) -> EncodeStep:
        depth = resources.settings.get("depth")
        flip = bool(getattr(depth, "flip_consistency", False))
        synthesis = resources.settings["synthesis"]
        fill = model_fill(synthesis)  # the step before has the same network: no second session
        digest = None if fill is None else run_inpainter(fill, resources).sha256
        return cls(settings, resources.run_name, resources.seed, synthesis, flip, digest)

    def provenance(self, sample: Sample) -> dict[str, Any]:
        height, width = left_view(sample).shape[:2]
        info, result = sample.depth_info, synthesised(sample)
        assert sample.orig_size is not None, f"sample {sample.key} reached encode without its decoded size"
        return provenance(
            name=self.run_name,
            key=sample.key,
            source=sample.source,
            root=sample.root,
            dataset=sample.dataset,
            seed=sample.seed,
            manifest_seed=self.manifest_seed,
            background=result.background,
            model=info.model,
            model_sha256=info.model_sha256,
            inference_size=info.inference_size,
            size=(width, height),
            orig_size=sample.orig_size,
            settings={**self.synthesis, "depth_kind": sample.depth_kind},
            stats=sample_stats(result),
            encode={**to_dict(self.settings), "optional_members": list(self.optional_fields)},
            version=__version__,
            flip_consistency=self.flip_consistency,
            inpaint_model_sha256=self.inpaint_model_sha256,
        )

    def optional(self, sample: Sample) -> dict[str, np.ndarray]:
        """The optional members the pipeline asks for, each made by its producer in `MEMBERS`."""
        if not self.optional_fields:
            return {}
        result = synthesised(sample)
        views = SampleViews(left_view(sample), result.disparity, result.covered, result.right_disparity, sample.depth_confidence)
        return produce_optional(self.optional_fields, views)

    def process(self, sample: Sample) -> None:
        result = synthesised(sample)
        sample.members = encode_sample(
            left_view(sample),
            result.right,
            result.disparity,
            result.covered,
            self.provenance(sample),
            png_level=self.settings.png_level,
            png_encoder=self.settings.png_encoder,
            disparity_precision=self.settings.disparity_precision,
            optional=self.optional(sample),
            views=result.views,
        )
