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
from mfsgen.common.failures import SampleError
from mfsgen.common.jsonio import load_json
from mfsgen.synthesis.views import MAX_EXTRA_VIEWS, RIGHT_BASELINE, ExtraView, stored_baseline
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
    return encode_disparity(disparity, options.disparity_precision, options.png_encoder)


def _encode_mask(covered: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_mask(np.asarray(covered, dtype=bool), options.png_level, options.png_encoder)


def _encode_confidence(confidence: np.ndarray, options: EncodeOptions) -> bytes:
    return encode_confidence(confidence, options.png_level)


def _encode_json(provenance: Mapping[str, Any], options: EncodeOptions) -> bytes:
    return json.dumps(provenance, sort_keys=True, separators=(",", ":")).encode()


def _decode_json(data: bytes) -> dict[str, Any]:
    """A provenance member's object; ValueError for anything else (a member's bytes are data: a
    bad one is a read error, never a traceback)."""
    provenance = load_json(data)
    if not isinstance(provenance, dict):
        raise ValueError(f"a JSON {type(provenance).__name__}, not an object")
    return provenance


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
    disparity warped once, on first use (so producers that share it pay one warp). fields: the
    sample fields the members' producers declare in ``Member.needs`` (``depth_confidence``, a
    user step's own field), by name.
    """

    def __init__(
        self,
        left: np.ndarray,
        disparity: np.ndarray,
        covered: np.ndarray,
        right_disparity: np.ndarray | None,
        fields: Mapping[str, Any] | None = None,
    ) -> None:
        self.left, self.disparity, self.covered = left, disparity, covered
        self._right_disparity = right_disparity
        self.fields = dict(fields or {})

    @cached_property
    def right_disparity(self) -> np.ndarray:
        if self._right_disparity is not None:
            return self._right_disparity
        return warp_with_zbuffer(self.left, self.disparity, count_collisions=False).right_disparity


# The producers are named functions, not lambdas: a loader item's members travel with the dataset
# to DataLoader workers started by spawn or forkserver, and a lambda does not pickle.
def _occlusion(views: SampleViews) -> np.ndarray:
    """occ.png's value: (H, W) bool, the left pixels the right view does not see."""
    return left_occlusion(views.disparity, views.right_disparity, views.covered)


def _right_view_disparity(views: SampleViews) -> np.ndarray:
    """disp_right.exr's value: (H, W) float32 px, the disparity seen from the right view."""
    return views.right_disparity


def left_confidence(views: SampleViews) -> np.ndarray:
    """conf.png's value: the depth's flip consistency on the left view's grid, 0 where the
    disparity target is not finite (no depth to trust). Right-view pixels the synthesis fills
    have no left pixel, so no place here: mask.png marks them (docs/depth.md, "Flip consistency")."""
    confidence = views.fields.get("depth_confidence")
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


# Bytes beyond a member's pixels that readers allow (its codec's headers; the whole json member),
# and the fewer the encode step allows: a member above its bytes a pixel is refused at any size (a
# test run on small images found nothing that failed every sample of a real one)
_MEMBER_OVERHEAD_BOUND = 1 << 20
_ENCODE_OVERHEAD_BOUND = 1 << 12


@dataclass(frozen=True)
class Member:
    """field: tar member suffix; column: prefix of its index columns (``{column}_offset``,
    ``_size``, ``_sha256``); key: its entry in a sample dict (and in a torch item); encode(value,
    EncodeOptions) -> bytes; decode(bytes) -> value; what: the value, for docs.

    view, resample: how loaders transform it with the sample (None: not an array).
    produce: optional members only (a pipeline asks for them with ``encode.optional_members``):
    the value from the sample's `SampleViews`. needs: the sample fields its value is made of
    (the encode step needs them when the member is written; a producer finds those beyond the
    views in ``SampleViews.fields``). unasked: written, without being asked, for every sample
    that has its ``needs`` (conf.png comes with the depth step's confidence). of_input: the value
    belongs to the input image and its depth, not to one synthesis (conf.png), so a loader that
    synthesises anew (online mode) still carries it, mirrored when it mirrors the image.
    Adding an optional member is one row here, or `register_member` from a module of one's own:
    encode, the index, the reader, verify, the torch items, their augmentation and the export
    loop over this table. slot: the members of an extra view (``synthesis.views``) say which,
    1-based (`view_members`); they live on their own view's grid, so ``view`` is None.
    bytes_per_pixel: the most bytes a pixel of it takes, encoded (`bound`); 16 (RGBA float32,
    uncompressed) is above every built-in member; a larger one of one's own declares its own; 0:
    its size does not grow with the image's (the json member: 1 MiB at most).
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
    needs: tuple[str, ...] = ("result",)
    unasked: bool = False
    of_input: bool = False
    slot: int | None = None
    bytes_per_pixel: int = 16

    def __post_init__(self) -> None:
        if self.produce is not None and (self.view is None or self.resample is None):
            raise ValueError(f"optional member {self.field}: loaders need its view and resample to move it with the sample")
        if self.unasked and self.produce is None:
            raise ValueError(f"member {self.field}: only an optional member is written unasked")

    @property
    def optional(self) -> bool:
        return self.produce is not None

    def bound(self, height: int, width: int, *, encoded: bool = False) -> int:
        """The most bytes this member of an H x W sample is: readers refuse an index row stating
        more before the read (read(size) reserves size bytes up front, and a sparse tar can be as
        long as a row states); encoded: the encode step's bound, below the readers' (`encode_sample`)."""
        overhead = _ENCODE_OVERHEAD_BOUND if encoded and self.bytes_per_pixel else _MEMBER_OVERHEAD_BOUND
        return self.bytes_per_pixel * height * width + overhead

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
    Member(
        "left.png",
        "left",
        "left",
        _encode_rgb,
        decode_rgb,
        "(H, W, 3) uint8 RGB, the input image",
        "left",
        "linear",
        needs=("image", "result"),
    ),  # fmt: skip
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
        produce=_occlusion,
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
        produce=_right_view_disparity,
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
        needs=("result", "depth_confidence"),
        unasked=True,
        of_input=True,
    ),
    *(entry for slot in range(1, MAX_EXTRA_VIEWS + 1) for entry in view_members(slot)),
    Member(
        "json",
        "json",
        "provenance",
        _encode_json,
        _decode_json,
        "provenance: source, seed, model, settings, stats",
        needs=("image", "result"),
        bytes_per_pixel=0,
    ),
)
# Every sample has FIELDS; a pipeline may add the optional ones (encode: {optional_members: [...]}).
FIELDS: tuple[str, ...] = tuple(m.field for m in MEMBERS if not m.optional and m.slot is None)
# The members of the extra views (synthesis.views), slot by slot.
VIEW_FIELDS: tuple[str, ...] = tuple(m.field for m in MEMBERS if m.slot is not None)
# Optional members that modules of the user's own added (`register_member`), after MEMBERS.
_REGISTERED: list[Member] = []


def register_member(new: Member) -> Member:
    """Add an optional member to the sample contract of this process (from the module of the step
    that gives its field, so that importing the step registers it in every worker); returns it.
    Registering the same row again is a no-op; ValueError for a member that is not optional or
    takes a field, column or key another member has."""
    if new in _REGISTERED:
        return new
    if not new.optional:
        raise ValueError(f"member {new.field}: an added member must be optional (a producer of its value)")
    for known in all_members():
        clash = [name for name in ("field", "column", "key") if getattr(known, name) == getattr(new, name)]
        if clash:
            raise ValueError(f"member {new.field}: its {clash[0]} {getattr(new, clash[0])!r} is member {known.field}'s")
    _REGISTERED.append(new)
    return new


def all_members() -> tuple[Member, ...]:
    """Every member of this process's sample contract: `MEMBERS`, then those registered."""
    return MEMBERS + tuple(_REGISTERED)


def registered_members() -> tuple[Member, ...]:
    """The members `register_member` added in this process, in order."""
    return tuple(_REGISTERED)


def all_fields() -> tuple[str, ...]:
    return tuple(m.field for m in all_members())


def optional_members() -> tuple[Member, ...]:
    return tuple(m for m in all_members() if m.optional)


def optional_fields() -> tuple[str, ...]:
    return tuple(m.field for m in optional_members())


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
    view's is ``disp_right.exr``, an optional member of one-view runs). baseline: as the index
    stores it (`mfsgen.synthesis.views.stored_baseline`)."""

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
        views.append(ViewFields(stored_baseline(baseline), image, covered, disparity))
    return tuple(sorted(views, key=lambda view: view.baseline))


def member(field: str) -> Member:
    """The member of ``field``; ValueError naming the known fields otherwise."""
    for known in all_members():
        if known.field == field:
            return known
    raise ValueError(f"unknown member field {field!r}; mfsgen samples have {list(all_fields())}")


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
    values |= {member(field).key: value for field, value in (optional or {}).items()}
    for slot, view in enumerate(views, 1):
        image, mask, own = VIEW_MEMBERS[slot]
        values |= {image.key: view.image, mask.key: view.covered, own.key: view.disparity}
    encoded = {m.field: m.encode(values[m.key], options) for m in all_members() if m.key in values}
    height, width = left.shape[:2]
    for field, data in encoded.items():
        known = member(field)
        if len(data) > (bound := known.bound(height, width, encoded=True)):
            raise SampleError(
                "encode.too_large", f"member {field} encodes to {len(data)} bytes, more than {_bound_text(known, bound)}"
            )
    return encoded


def _bound_text(known: Member, bound: int) -> str:
    if not known.bytes_per_pixel:
        return f"the {bound} that readers take of it: a step's settings or fields too large for the provenance?"
    per_pixel = f"{known.bytes_per_pixel} bytes a pixel ({bound} here)"
    return f"{per_pixel}, which readers take of it: declare a larger one, Member(..., bytes_per_pixel=N)"


def produce_optional(fields: Sequence[str], views: SampleViews) -> dict[str, np.ndarray]:
    """The values of the optional members `fields` of one sample, by field (``Member.produce``)."""
    values = {}
    for field in fields:
        produce = member(field).produce
        if produce is None:
            raise ValueError(f"{field} is not an optional member; optional members are {list(optional_fields())}")
        values[field] = produce(views)
    return values


def decode_member(field: str, data: bytes) -> Any:
    """Decode one member by its field name (``left.png``, ``disp.exr``, ``mask.png``, ``json``)."""
    return member(field).decode(data)
