"""The encode step: a sample's members (PNG, EXR, JSON provenance), ready for the shard writer."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mfsgen import __version__
from mfsgen.common import isal_deflate
from mfsgen.common.codecs import (
    DEFAULT_DISPARITY_PRECISION,
    DEFAULT_PNG_ENCODER,
    DEFAULT_PNG_LEVEL,
    PNG_ENCODERS,
    disparity_step,
)
from mfsgen.common.settings import setting, to_dict
from mfsgen.common.steps import Sample, SampleResult, SampleStep, StepResources
from mfsgen.shards.index import confidence_columns
from mfsgen.shards.members import (
    MEMBERS,
    Member,
    SampleViews,
    encode_sample,
    member,
    optional_fields,
    optional_members,
    produce_optional,
    view_columns,
)
from mfsgen.shards.record import SampleRecord, check_step_names
from mfsgen.synthesis.inpaint_model import model_fill, run_inpainter
from mfsgen.synthesis.methods import recorded_settings


@dataclass(frozen=True)
class EncodeSettings:
    """How members are stored (docs/ARCHITECTURE.md, "Output layout")."""

    png_encoder: Literal["libdeflate", "isal", "opencv"] = setting(
        DEFAULT_PNG_ENCODER,
        help="PNG encoder: isal (rows up-filtered, ISA-L's deflate, also the EXRs'; its stream at one address, so the same "
        "bytes in every process), libdeflate (the same rows by libdeflate: ~2x slower, bytes that depend on nothing "
        "but the rows) or opencv (libpng + zlib, up filter)",
    )
    png_level: int = setting(
        DEFAULT_PNG_LEVEL,
        minimum=0,
        maximum=12,
        help="PNG compression level: ISA-L's 0-3 with png_encoder isal, libdeflate's 0-12 with libdeflate, zlib's 0-9 "
        "with opencv (1 with the up filter: fast, ~6 % larger than zlib's level 3)",
    )
    disparity_precision: str = setting(
        DEFAULT_DISPARITY_PRECISION,
        help="disp.exr precision: exact (every float32 bit, ZIP) or 1/N, N a power of two up to 65536: "
        "rounded to the nearest multiple of 1/N px (error <= 1/(2N) px), stored with PXR24",
    )

    optional_members: tuple[str, ...] = setting(
        (),
        help=f"members beyond the standard five, any of {', '.join(optional_fields())} (mfsgen.shards.members.MEMBERS) "
        "or one a module of your own registers: occ.png (left pixels the right view does not see) and disp_right.exr "
        "(right-view disparity), for occlusion-aware losses; conf.png (depth confidence) comes with depth.flip_consistency",
    )

    def __post_init__(self) -> None:
        if len(set(self.optional_members)) != len(self.optional_members):
            raise ValueError(f"optional_members: lists a member twice: {list(self.optional_members)}")
        unknown = [field for field in self.optional_members if field not in optional_fields()]
        if unknown:
            raise ValueError(
                f"optional_members: {', '.join(unknown)} is not an optional member ({', '.join(optional_fields())}); "
                "one of your own is known where a step of its module is in the pipeline (docs/ARCHITECTURE.md)"
            )
        if self.png_encoder not in PNG_ENCODERS:
            raise ValueError(f"png_encoder: must be one of {sorted(PNG_ENCODERS)}, got {self.png_encoder!r}")
        levels = PNG_ENCODERS[self.png_encoder]
        if self.png_level not in levels:
            raise ValueError(
                f"png_level: png_encoder {self.png_encoder!r} takes {levels.start}-{levels.stop - 1}, got {self.png_level}"
            )
        disparity_step(self.disparity_precision)  # ValueError("disparity_precision: ...")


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


def _needs(members: Iterable[Member]) -> tuple[str, ...]:
    return tuple(dict.fromkeys(name for m in members for name in m.needs))


class EncodeStep(SampleStep):
    """Fills ``sample.members`` and ``sample.record`` (what made the sample: its index row and
    its json member)."""

    name = "encode"
    Settings = EncodeSettings
    needs = _needs(m for m in MEMBERS if not m.optional)
    gives = ("members", "record")

    @classmethod
    def problems(cls, settings: EncodeSettings) -> list[str]:
        """``png_encoder: isal`` maps ISA-L's stream at one address (mfsgen.common.isal_deflate):
        an address this process has in use, or an ISA-L of another layout, is named before any image."""
        if settings.png_encoder != "isal":
            return []
        try:
            isal_deflate.zlib_compress(b"")
        except RuntimeError as error:
            return [f"encode.png_encoder: {error}"]
        return []

    def __init__(
        self,
        settings: EncodeSettings,
        run_name: str,
        manifest_seed: int,
        steps: Mapping[str, Any],
        inpaint_model_sha256: str | None = None,
    ) -> None:
        """steps: every step's settings by name (synthesis's among them), recorded in every
        sample's provenance; inpaint_model_sha256: the digest of the model fill's network (None:
        no model fill)."""
        self.settings = settings
        self.run_name = run_name
        self.manifest_seed = manifest_seed
        self.synthesis = recorded_settings(steps["synthesis"])
        self.steps = {name: to_dict(values) for name, values in steps.items() if name not in ("synthesis", self.name)}
        check_step_names(self.steps)
        self.inpaint_model_sha256 = inpaint_model_sha256
        self.unasked = tuple(m for m in optional_members() if m.unasked and m.field not in settings.optional_members)
        # many views: the right view's own disparity too, so that it pairs with every other view
        many = len(getattr(steps["synthesis"], "views", ())) > 1
        self.view_members = ("disp_right.exr",) if many and "disp_right.exr" not in settings.optional_members else ()

    @classmethod
    def requirements(cls, settings: EncodeSettings) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return tuple(dict.fromkeys(cls.needs + _needs(member(f) for f in settings.optional_members))), cls.gives

    @classmethod
    def build(cls, settings: EncodeSettings, resources: StepResources) -> EncodeStep:
        synthesis = resources.settings["synthesis"]
        fill = model_fill(synthesis)  # the step before has the same network: no second session
        digest = None if fill is None else run_inpainter(fill, resources).sha256
        return cls(settings, resources.run_name, resources.seed, resources.settings, digest)

    def written(self, sample: Sample) -> tuple[str, ...]:
        """The optional members of this sample: those asked for, and those written unasked whose
        fields the sample has (conf.png with the depth's confidence)."""
        unasked = (m.field for m in self.unasked if all(sample.value(name) is not None for name in m.needs))
        return (*self.settings.optional_members, *self.view_members, *unasked)

    def record(self, sample: Sample, optional: Sequence[str]) -> SampleRecord:
        height, width = left_view(sample).shape[:2]
        info, result = sample.depth_info, synthesised(sample)
        assert sample.orig_size is not None, f"sample {sample.key} reached encode without its decoded size"
        return SampleRecord(
            **{name: getattr(sample, name) for name in ("index", "key", "source", "root", "dataset", "seed", "curate_round")},
            name=self.run_name,
            manifest_seed=self.manifest_seed,
            size=(width, height),
            orig_size=sample.orig_size,
            background=result.background,
            **{name: getattr(info, name) for name in ("model", "model_sha256", "inference_size", "depth_cache")},
            settings={**self.synthesis, "depth_kind": sample.depth_kind},
            stats={**result.stats, **view_columns(result.views)},  # the extra views' columns: none for one view
            encode={**to_dict(self.settings), "optional_members": list(optional)},
            mfsgen_version=__version__,
            steps=self.steps,
            flip_consistency=sample.depth_confidence is not None,
            inpaint_model_sha256=self.inpaint_model_sha256,
            confidence=confidence_columns(sample.depth_confidence),
        )

    def optional(self, sample: Sample, fields: Sequence[str]) -> dict[str, np.ndarray]:
        """The optional members ``fields`` of the sample, each made by its producer in `MEMBERS`."""
        if not fields:
            return {}
        result = synthesised(sample)
        needed = {name: sample.value(name) for field in fields for name in member(field).needs}
        views = SampleViews(left_view(sample), result.disparity, result.covered, result.right_disparity, needed)
        return produce_optional(fields, views)

    def process(self, sample: Sample) -> None:
        result = synthesised(sample)
        fields = self.written(sample)
        sample.record = record = self.record(sample, fields)
        sample.members = encode_sample(
            left_view(sample),
            result.right,
            result.disparity,
            result.covered,
            record.provenance(),
            png_level=self.settings.png_level,
            png_encoder=self.settings.png_encoder,
            disparity_precision=self.settings.disparity_precision,
            optional=self.optional(sample, fields),
            views=result.views,
        )
