"""The sample contract: every member of a sample, with its encoder, decoder and index columns.

The writer, the index schema, the reader, the webdataset decoder, the tests and the benchmarks all
read this one table. A sample is consecutive tar members sharing a key, in this order
(``000000042.left.png`` → key ``000000042``, field ``left.png``).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Literal

import numpy as np

from mfsgen.common.codecs import (
    DEFAULT_DISPARITY_PRECISION,
    DEFAULT_PNG_ENCODER,
    DEFAULT_PNG_LEVEL,
    decode_confidence,
    decode_exr,
    decode_mask,
    decode_rgb,
    encode_confidence,
    encode_disparity,
    encode_mask,
    encode_png,
)
from mfsgen.synthesis.views import MAX_EXTRA_VIEWS, RIGHT_BASELINE, ExtraView
from mfsgen.synthesis.warp import left_occlusion, warp_with_zbuffer


@dataclass(frozen=True)
class EncodeOptions:
    """How members are encoded: png_level and png_encoder (``mfsgen.common.codecs.encode_png``),
    disparity_precision (``exact`` or ``1/N``, ``mfsgen.common.codecs.encode_disparity``)."""

    png_level: int = DEFAULT_PNG_LEVEL
    png_encoder: str = DEFAULT_PNG_ENCODER
    disparity_precision: str = DEFAULT_DISPARITY_PRECISION


def _encode_rgb(image: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_png(image, options.png_level, options.png_encoder)


def _encode_disparity(disparity: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_disparity(disparity, options.disparity_precision)


def _encode_mask(covered: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_mask(np.asarray(covered, dtype=bool), options.png_level, options.png_encoder)


def _encode_confidence(confidence: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_confidence(confidence, options.png_level)


def _encode_json(provenance: Mapping[str, Any], options: EncodeOptions) -> bytes:
    return json.dumps(provenance, sort_keys=True, separators=(",", ":")).encode()


# The view whose pixel grid a member lives on: a loader's crop window (and the right view's
# y-jitter) moves it with that view.
View = Literal["left", "right"]
# How a loader resamples a member when it scales the sample: ``linear`` (images), ``nearest``
# (masks), ``disparity`` (bilinear where every mixed pixel is valid, multiplied by the x scale).
Resample = Literal["linear", "nearest", "disparity"]


class SampleViews:
    """What an optional member's producer reads from one synthesised sample.

    left: (H, W, 3) uint8, the stored left view. disparity: (H, W) float32, pixels, left view.
    covered: (H, W) bool, right-view pixels the warp reached. right_disparity: (H, W) float32 px,
    the disparity seen from the right view: the method's own when it kept it, else the target
    disparity warped once, on first use (so producers that share it pay one warp).
    depth_confidence: (H, W) float32 in [0, 1], the depth's flip consistency on the left view
    (``depth.flip_consistency``), else None.
    """

    def __init__(
        self,
        left: np.ndarray,
        disparity: np.ndarray,
        covered: np.ndarray,
        right_disparity: np.ndarray | None,
        depth_confidence: np.ndarray | None = None,
    ) -> None:
        self.left, self.disparity, self.covered = left, disparity, covered
        self._right_disparity = right_disparity
        self.depth_confidence = depth_confidence

    @cached_property
    def right_disparity(self) -> np.ndarray:
        if self._right_disparity is not None:
            return self._right_disparity
        return warp_with_zbuffer(self.left, self.disparity).right_disparity


def left_confidence(views: SampleViews) -> np.ndarray:
    """conf.png's value: the depth's flip consistency on the left view's grid, 0 where the
    disparity target is not finite (no depth to trust). Right-view pixels the synthesis fills
    have no left pixel, so no place here: mask.png marks them (docs/depth.md, "Flip consistency")."""
    confidence = views.depth_confidence
    if confidence is None:
        raise ValueError("conf.png needs depth.flip_consistency: true (the depth step's confidence map)")
    if confidence.shape != views.disparity.shape:
        raise ValueError(
            f"depth confidence {confidence.shape} is not on the stored left view's grid {views.disparity.shape}: "
            "the synthesis method changed the left view"
        )
    return np.where(np.isfinite(views.disparity), confidence, np.float32(0.0)).astype(np.float32)


# The per-view index columns of each extra view, after its image member's column prefix
# (``view1_baseline``): the baseline (a multiple of the drawn scale), and the view's hole and
# filled fractions (as the sample's ``hole_fraction`` and ``filled_fraction`` for the right view).
VIEW_STATS = ("baseline", "hole_fraction", "filled_fraction")


@dataclass(frozen=True)
class Member:
    """field: tar member suffix; column: prefix of its index columns (``{column}_offset``,
    ``_size``, ``_sha256``); key: its entry in a sample dict (and in a torch item); encode(value,
    EncodeOptions) -> bytes; decode(bytes) -> value; what: the value, for docs.

    view, resample: how loaders transform it with the sample (None: not an array).
    produce: optional members only (a pipeline asks for them with ``encode.optional_members``):
    the value from the sample's `SampleViews`. of_input: the value belongs to the input image
    and its depth, not to one synthesis (conf.png), so a loader that synthesises anew (online
    mode) still carries it, mirrored when it mirrors the image. Adding an optional member is one row here: encode,
    the index, the reader, the torch items, their augmentation and the export loop over this table.
    slot: the members of an extra view (``synthesis.views``) say which, 1-based (`view_members`);
    they live on their own view's grid, so ``view`` is None.
    """

    field: str
    column: str
    key: str
    encode: Callable[[Any, EncodeOptions], bytes]
    decode: Callable[[bytes], Any]
    what: str
    view: View | None = None
    resample: Resample | None = None
    produce: Callable[[SampleViews], np.ndarray] | None = None
    of_input: bool = False
    slot: int | None = None

    def __post_init__(self) -> None:
        if self.produce is not None and (self.view is None or self.resample is None):
            raise ValueError(f"optional member {self.field}: loaders need its view and resample to move it with the sample")

    @property
    def optional(self) -> bool:
        return self.produce is not None

    @property
    def transform(self) -> tuple[View, Resample]:
        """(view, resample) of an array member (every optional one); ValueError for the others."""
        if self.view is None or self.resample is None:
            raise ValueError(f"{self.field} is not an array that loaders move with the sample")
        return self.view, self.resample


def view_members(slot: int) -> tuple[Member, Member, Member]:
    """The members of extra view ``slot`` (1-based; slot k holds the k-th smallest baseline other
    than 1.0, the index's ``view{k}_baseline``): its image, coverage and own disparity."""
    name = f"view{slot}"
    return (
        Member(f"{name}.png", name, name, _encode_rgb, decode_rgb, f"(H, W, 3) uint8, view {slot}", None, "linear", slot=slot),
        Member(
            f"{name}_mask.png",
            f"{name}_mask",
            f"{name}_covered",
            _encode_mask,
            decode_mask,
            f"(H, W) bool, 255 where the warp reached extra view {slot}",
            resample="nearest",
            slot=slot,
        ),
        Member(
            f"{name}_disp.exr",
            f"{name}_disp",
            f"{name}_disparity",
            _encode_disparity,
            decode_exr,
            f"(H, W) float32, pixels at the unit baseline, the disparity seen from extra view {slot} (0 where no "
            "source pixel lands): with view i on the left of view j, their pair's disparity is (b_j - b_i) times view i's",
            resample="disparity",
            slot=slot,
        ),
    )


MEMBERS: tuple[Member, ...] = (
    Member("left.png", "left", "left", _encode_rgb, decode_rgb, "(H, W, 3) uint8 RGB, the input image", "left", "linear"),
    Member(
        "right.png", "right", "right", _encode_rgb, decode_rgb, "(H, W, 3) uint8 RGB, the synthetic right view", "right", "linear"
    ),
    Member(
        "disp.exr",
        "disp",
        "disparity",
        _encode_disparity,
        decode_exr,
        "(H, W) float32, pixels, left-view disparity (the training target); EXR channel Y, "
        "ZIP (exact) or PXR24 (rounded to the disparity precision)",
        "left",
        "disparity",
    ),
    Member(
        "mask.png",
        "mask",
        "covered",
        _encode_mask,
        decode_mask,
        "(H, W) bool, 255 where the warp reached the right view",
        "right",
        "nearest",
    ),
    Member(
        "occ.png",
        "occ",
        "occluded",
        _encode_mask,
        decode_mask,
        "(H, W) bool, 255 where the left pixel is not seen in the right view (hidden or out of frame)",
        "left",
        "nearest",
        produce=lambda views: left_occlusion(views.disparity, views.right_disparity, views.covered),
    ),
    Member(
        "disp_right.exr",
        "disp_right",
        "disparity_right",
        _encode_disparity,
        decode_exr,
        "(H, W) float32, pixels, the disparity seen from the right view (0 where no left pixel lands)",
        "right",
        "disparity",
        produce=lambda views: views.right_disparity,
    ),
    Member(
        "conf.png",
        "conf",
        "confidence",
        _encode_confidence,
        decode_confidence,
        "(H, W) float32 in [0, 1], left view: the depth's flip consistency (depth.flip_consistency); a 16-bit grey "
        "PNG holding round(confidence * 65535)",
        "left",
        "linear",
        produce=left_confidence,
        of_input=True,
    ),
    *(entry for slot in range(1, MAX_EXTRA_VIEWS + 1) for entry in view_members(slot)),
    Member("json", "json", "provenance", _encode_json, json.loads, "provenance: source, seed, model, settings, stats"),
)
BY_FIELD: dict[str, Member] = {m.field: m for m in MEMBERS}
# Every sample has FIELDS; a pipeline may add OPTIONAL_FIELDS (encode: {optional_members: [...]}).
FIELDS: tuple[str, ...] = tuple(m.field for m in MEMBERS if not m.optional and m.slot is None)
# The members of the extra views (synthesis.views), slot by slot.
VIEW_FIELDS: tuple[str, ...] = tuple(m.field for m in MEMBERS if m.slot is not None)
OPTIONAL_FIELDS: tuple[str, ...] = tuple(m.field for m in MEMBERS if m.optional)
ALL_FIELDS: tuple[str, ...] = tuple(BY_FIELD)
OPTIONAL_MEMBERS: tuple[Member, ...] = tuple(m for m in MEMBERS if m.optional)
# The encode step's setting type, from the table (a runtime Literal: mypy cannot check its values).
OptionalField = Literal[OPTIONAL_FIELDS]  # type: ignore[valid-type]


VIEW_MEMBERS: dict[int, tuple[Member, ...]] = {
    slot: tuple(m for m in MEMBERS if m.slot == slot) for slot in range(1, MAX_EXTRA_VIEWS + 1)
}
SOURCE_BASELINE = 0.0


def view_stat_column(slot: int, stat: str) -> str:
    """The index column of extra view ``slot``'s statistic ``stat`` (one of `VIEW_STATS`)."""
    return f"{VIEW_MEMBERS[slot][0].column}_{stat}"


VIEW_STAT_COLUMNS: tuple[str, ...] = tuple(view_stat_column(slot, stat) for slot in VIEW_MEMBERS for stat in VIEW_STATS)


def view_columns(views: Sequence[ExtraView]) -> dict[str, float]:
    """The per-view index columns of a sample's extra views (`VIEW_STATS`), slot by slot."""
    columns: dict[str, float] = {}
    for slot, view in enumerate(views, 1):
        values = {"baseline": view.baseline, "hole_fraction": view.hole_fraction, "filled_fraction": view.filled_fraction}
        columns |= {view_stat_column(slot, stat): float(values[stat]) for stat in VIEW_STATS}
    return columns


@dataclass(frozen=True)
class ViewFields:
    """Where one view of a sample is stored: baseline (multiple of the drawn scale: 0 the source,
    1 the right view); the fields of its image, its coverage (None for the source: every pixel is
    its own) and its disparity at the unit baseline (None where the output lacks it: the right
    view's is ``disp_right.exr``, an optional member of one-view runs)."""

    baseline: float
    image: str
    covered: str | None
    disparity: str | None


def sample_view_fields(extra: Mapping[int, float], fields: Sequence[str]) -> tuple[ViewFields, ...]:
    """Every view of a sample in ascending baseline order: the source, the right view and the
    extra views ``extra`` (baseline by slot, the index's ``view{k}_baseline``). fields: the members
    the output holds."""
    right_disparity = "disp_right.exr" if "disp_right.exr" in fields else None
    views = [
        ViewFields(SOURCE_BASELINE, "left.png", None, "disp.exr"),
        ViewFields(RIGHT_BASELINE, "right.png", "mask.png", right_disparity),
    ]
    for slot, baseline in extra.items():
        image, covered, disparity = (m.field for m in VIEW_MEMBERS[slot])
        views.append(ViewFields(baseline, image, covered, disparity))
    return tuple(sorted(views, key=lambda view: view.baseline))


def member(field: str) -> Member:
    """The member of ``field``; ValueError naming the known fields otherwise."""
    try:
        return BY_FIELD[field]
    except KeyError:
        raise ValueError(f"unknown member field {field!r}; mfsgen samples have {list(ALL_FIELDS)}") from None


def field_column(field: str) -> str:
    """Index column prefix of a member field: ``left.png`` → ``left``, ``disp.exr`` → ``disp``."""
    return member(field).column


def encode_sample(
    left: np.ndarray,
    right: np.ndarray,
    disparity: np.ndarray,
    covered: np.ndarray,
    provenance: Mapping[str, Any],
    png_level: int = DEFAULT_PNG_LEVEL,
    png_encoder: str = DEFAULT_PNG_ENCODER,
    disparity_precision: str = DEFAULT_DISPARITY_PRECISION,
    optional: Mapping[str, np.ndarray] | None = None,
    views: Sequence[ExtraView] = (),
) -> dict[str, bytes]:
    """Encode one sample's members, keyed by field, in `MEMBERS` order.

    left, right: (H, W, 3) uint8 RGB. disparity: (H, W) float32, pixels (left view).
    covered: (H, W) bool, right-view pixels reached by the warp. provenance: JSON-able dict (the
    caller records the encode settings in it). png_level, png_encoder: see
    ``mfsgen.common.codecs.encode_png``. disparity_precision: ``exact`` or ``1/N``, see
    ``mfsgen.common.codecs.encode_disparity``. optional: values of optional members by field
    (``occ.png``: (H, W) bool, ``disp_right.exr``: (H, W) float32 px); those not given are left out.
    views: the extra views (``synthesis.views``), slot k the k-th (`view_members`).
    """
    options = EncodeOptions(png_level, png_encoder, disparity_precision)
    values = {"left": left, "right": right, "disparity": disparity, "covered": covered, "provenance": provenance}
    values |= {BY_FIELD[field].key: value for field, value in (optional or {}).items()}
    for slot, view in enumerate(views, 1):
        image, mask, own = VIEW_MEMBERS[slot]
        values |= {image.key: view.image, mask.key: view.covered, own.key: view.disparity}
    return {m.field: m.encode(values[m.key], options) for m in MEMBERS if m.key in values}


def produce_optional(fields: Sequence[str], views: SampleViews) -> dict[str, np.ndarray]:
    """The values of the optional members `fields` of one sample, by field (``Member.produce``)."""
    values = {}
    for field in fields:
        produce = member(field).produce
        if produce is None:
            raise ValueError(f"{field} is not an optional member; optional members are {list(OPTIONAL_FIELDS)}")
        values[field] = produce(views)
    return values


def decode_member(field: str, data: bytes) -> Any:
    """Decode one member by its field name (``left.png``, ``disp.exr``, ``mask.png``, ``json``)."""
    return member(field).decode(data)


def _text(value: str | None) -> str:
    return "" if value is None else str(value)


def _concrete(settings: Mapping[str, Any]) -> dict[str, Any]:
    """The settings as they are, checked to hold no null value (ValueError naming the key), so
    that every run's ``settings`` has one type (the synthesis side resolves its defaults:
    ``mfsgen.synthesis.methods.recorded_settings``)."""
    for name, value in settings.items():
        if value is None:
            raise ValueError(
                f"settings.{name} is null: provenance needs a concrete value for every setting, so "
                "that the samples of runs with other settings load together (resolve the default)"
            )
    return dict(settings)


def _encode_record(encode: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "png_encoder": str(encode["png_encoder"]),
        "png_level": int(encode["png_level"]),
        "disparity_precision": str(encode["disparity_precision"]),
        "optional_members": [str(field) for field in encode.get("optional_members", ())],
    }


def provenance(
    *,
    name: str,
    key: str,
    source: str,
    root: str,
    dataset: str,
    seed: int,
    manifest_seed: int,
    background: str | None,
    model: str | None,
    model_sha256: str | None,
    inference_size: str | None,
    size: tuple[int, int],
    orig_size: tuple[int, int],
    settings: Mapping[str, Any],
    stats: Mapping[str, float | bool | str],
    encode: Mapping[str, Any],
    version: str,
    flip_consistency: bool = False,
    curate_round: int = 0,
    inpaint_model_sha256: str | None = None,
) -> dict[str, Any]:
    """A sample's ``json`` member with one schema for every run: no key is ever null.

    Readers that infer a schema from the first samples (Hugging Face ``datasets`` reads five)
    cannot cast a later ``[50.0, 192.0]`` into a column they typed from ``null``. So an absent text
    (``background`` under ``fill: black``, ``model_sha256`` and ``inference_size`` of precomputed
    depth) is ``""``, a setting is never null (ValueError naming it), and values keep one type
    (statistics float, ``all_flying`` bool, ``focal_source`` text, seeds and sizes int).

    size, orig_size: (W, H) of the sample and of the decoded source image. settings: the synthesis
    method's settings with their defaults resolved (``recorded_settings``: ``max_disparity`` the
    rule's ``[low, high]`` when the manifest leaves it out). stats: the per-sample statistics. encode: the encode
    step's settings (a reader learns the precision of ``disp.exr``). version: mfsgen's. flip_consistency: the depth
    step's setting (conf.png). curate_round: N for a sample ``mfsgen curate`` regenerated in its
    round N, else 0. inpaint_model_sha256: the inpainting network's (``fill: inpaint_model``),
    recorded only then: a run without a model fill writes the keys it always did."""
    return {
        "name": str(name),
        "key": str(key),
        "source": str(source),
        "root": str(root),
        "dataset": str(dataset),
        "seed": int(seed),
        "manifest_seed": int(manifest_seed),
        "background": _text(background),
        "model": _text(model),
        "model_sha256": _text(model_sha256),
        "inference_size": _text(inference_size),
        "size": [int(v) for v in size],
        "orig_size": [int(v) for v in orig_size],
        "settings": _concrete(settings),
        "stats": {k: (bool(v) if k == "all_flying" else v if isinstance(v, str) else float(v)) for k, v in stats.items()},
        "encode": _encode_record(encode),
        "mfsgen_version": str(version),
        "flip_consistency": bool(flip_consistency),
        "curate_round": int(curate_round),
        **({} if inpaint_model_sha256 is None else {"inpaint_model_sha256": str(inpaint_model_sha256)}),
    }
