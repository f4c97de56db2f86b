"""Choosing the views a training item shows, among a sample's views (``synthesis.views``; numpy only).

A sample's views are the source (baseline 0), the right view (1) and its extra views, each with its
disparity at the unit baseline (`mfsgen.synthesis.views`). A loader shows either one pair, (I, J)
with ``I < J`` (the left view first), whose target is the left view's disparity in pixels,
``(b_J - b_I)·d_I``, or all views in ascending baseline order, each with its unit-baseline
disparity.

The flip rule. A stereo flip mirrors every view horizontally and reverses their order: mirrored,
the view that was rightmost is leftmost. The pair (I, J) flipped is (mirror(view_J), mirror(view_I)),
with target ``(b_J - b_I)·mirror(d_J)`` (the right view's own disparity, so the flipped pair needs
it) and baselines ``(-b_J, -b_I)``; all views flipped are the mirrored views in reverse order,
each with its own mirrored disparity, at baselines ``-b`` reversed. A flipped item is an exact
stereo sample of the mirrored scene: ``right[y, x - d(x)] = left[y, x]`` still holds.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from mfsgen.common.codecs import EXACT, decode_exr, encode_disparity, encode_mask
from mfsgen.common.failures import UsageError
from mfsgen.shards.members import SOURCE_BASELINE, ViewFields
from mfsgen.synthesis.views import RIGHT_BASELINE, stored_baseline

# `MfsDataset(views=...)`: one pair (I, J), pairs to draw one from, any pair ("pair") or all views.
ViewChoice = tuple[float, float] | Sequence[tuple[float, float]] | Literal["pair", "all"]


@dataclass(frozen=True)
class ViewSelection:
    """A parsed `ViewChoice`. pairs: the (left, right) baseline pairs to draw from (None: every
    pair of the sample's views); all: every view instead of a pair."""

    pairs: tuple[tuple[float, float], ...] | None
    all: bool = False

    @classmethod
    def parse(cls, views: ViewChoice) -> ViewSelection:
        """ValueError for a choice that is none of ViewChoice's or a pair whose left view is not
        to the left (a smaller baseline)."""
        if views == "all" or views == "pair":
            return cls(None, views == "all")
        if isinstance(views, str):
            raise ValueError(f"views must be (I, J), a list of such pairs, 'pair' or 'all', got {views!r}")
        items: list[Any] = list(views)
        pairs: list[tuple[Any, ...]] = (
            [tuple(items)] if items and not isinstance(items[0], Sequence) else [tuple(p) for p in items]
        )
        if not pairs:
            raise ValueError("views: an empty list of pairs")
        for pair in pairs:
            if len(pair) != 2 or not all(isinstance(b, int | float) and not isinstance(b, bool) for b in pair):
                raise ValueError(f"views: {pair!r} is not a pair of baselines (I, J)")
            if not pair[0] < pair[1]:
                raise ValueError(f"views: in the pair {pair!r} the left view I must have the smaller baseline (I < J)")
        return cls(tuple((stored_baseline(a), stored_baseline(b)) for a, b in pairs))

    def choose(self, baselines: Sequence[float], rng: np.random.Generator | None) -> tuple[float, ...]:
        """The baselines an item shows, left to right, among a sample's ``baselines``; a pair is
        drawn with ``rng`` when there is more than one to draw from. ValueError naming what is missing."""
        if self.all:
            return tuple(sorted(baselines))
        pairs = self.pairs if self.pairs is not None else tuple(itertools.combinations(sorted(baselines), 2))
        missing = sorted({b for pair in pairs for b in pair} - set(baselines))
        if missing:
            raise ValueError(f"views: the sample has no view at baseline(s) {missing}; it has {sorted(baselines)}")
        if len(pairs) == 1 or rng is None:
            return pairs[0]
        return pairs[int(rng.integers(len(pairs)))]

    def check(self, views: Sequence[ViewFields], flip: bool) -> None:
        """ValueError unless a sample of ``views`` gives every item this selection may draw: the
        views, and the disparity of each that can be an item's reference (a pair's left view,
        with ``flip`` its right one too; every view for all views)."""
        baselines = sorted(view.baseline for view in views)
        self.choose(baselines, None)
        pairs = self.pairs if self.pairs is not None else tuple(itertools.combinations(baselines, 2))
        needed = baselines if self.all else {b for pair in pairs for b in (pair if flip else pair[:1])}
        stored = {view.baseline for view in views if view.disparity is not None}
        lacking = sorted(set(needed) - stored)
        if lacking:
            raise ValueError(
                f"views: the output stores no disparity of the view at baseline {lacking[0]} (the right view's is "
                "disp_right.exr: write it with encode.optional_members, as every many-view run does)"
            )


@dataclass(frozen=True)
class StereoViews:
    """What an item shows before augmentation: images (H, W, 3) uint8, left to right; disparities
    (H, W) float32 px: a pair's one target (the left view's, pixels) or each view's at the unit
    baseline; baselines: of the images, after a flip."""

    images: list[np.ndarray]
    disparities: list[np.ndarray]
    baselines: tuple[float, ...]


def _mirrored(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array[:, ::-1])


def arrange_views(
    chosen: Sequence[float],
    images: Mapping[float, np.ndarray],
    disparities: Mapping[float, np.ndarray],
    *,
    pair: bool,
    flip: bool,
) -> StereoViews:
    """The chosen views as an item shows them (the module's rule, flipped if asked).

    chosen: baselines, ascending. images, disparities: each view's image (H, W, 3) uint8 and unit
    baseline disparity (H, W) float32 px, by baseline (for a pair: its left view's, and with a
    flip its right view's). pair: one pair's target, else every view's own disparity.
    """
    order = list(chosen)
    if flip:
        order.reverse()
    views = [_mirrored(images[b]) if flip else images[b] for b in order]
    baselines = tuple(0.0 - b for b in order) if flip else tuple(order)  # the source stays 0.0, not -0.0
    if pair:
        reference = disparities[order[0]]
        target = (_mirrored(reference) if flip else reference) * np.float32(abs(order[1] - order[0]))
        return StereoViews(views, [target.astype(np.float32, copy=False)], baselines)
    own = [_mirrored(disparities[b]) if flip else disparities[b] for b in order]
    return StereoViews(views, own, baselines)


# `mfsgen export --pair`'s default: the source and the right view, the members as they are.
DEFAULT_PAIR = (SOURCE_BASELINE, RIGHT_BASELINE)
# The standard pair's members (the source's and the right view's): those `pair_members` gives for another pair.
PAIR_FIELDS = ("left.png", "right.png", "disp.exr", "mask.png", "disp_right.exr", "json")


def parse_pair(text: str) -> tuple[float, float]:
    """``"I,J"`` (baselines, I < J) as a pair; UsageError saying what is wrong."""
    parts = text.split(",")
    try:
        pair = tuple(float(part) for part in parts)
    except ValueError:
        pair = ()
    if len(pair) != 2 or not pair[0] < pair[1]:
        raise UsageError(f"--pair must be two baselines I,J with I < J (the left view's is the smaller, e.g. -1,1), got {text!r}")
    return pair[0], pair[1]


def pair_fields(views: Sequence[ViewFields], pair: tuple[float, float]) -> tuple[str, ...]:
    """The stored members `pair_members` reads for ``pair`` among a sample's ``views``."""
    if pair == DEFAULT_PAIR:
        return ()
    found = {view.baseline: view for view in views}
    missing = [b for b in pair if b not in found]
    if missing:
        raise ValueError(f"pair {list(pair)}: the output has no view at baseline {missing[0]}; it has {sorted(found)}")
    left, right = found[pair[0]], found[pair[1]]
    if left.disparity is None:
        raise ValueError(f"pair {list(pair)}: the output stores no disparity of the view at {pair[0]} (disp_right.exr)")
    fields = [left.image, right.image, left.disparity, *(f for f in (right.covered, right.disparity) if f is not None), "json"]
    return tuple(fields)


def pair_members(members: Mapping[str, bytes], views: Sequence[ViewFields], pair: tuple[float, float]) -> dict[str, bytes]:
    """A sample's members as the standard pair's fields for ``pair`` (I, J) of its ``views``:
    ``left.png`` and ``right.png`` the two views' own bytes, ``mask.png`` view J's coverage (all
    255 for the source), ``disp.exr`` the target (b_J - b_I)·d_I and, where view J's disparity is
    stored, ``disp_right.exr`` (b_J - b_I)·d_J; disparities exact, NaN where the view has none
    (uncovered). The default pair gives the members as they are; other pairs leave out the members
    of the source and right views' own relation (occ.png, conf.png)."""
    if pair == DEFAULT_PAIR:
        return dict(members)
    found = {view.baseline: view for view in views}
    left, right = found[pair[0]], found[pair[1]]
    span = pair[1] - pair[0]
    assert left.disparity is not None  # pair_fields checked it
    target = _scaled(members[left.disparity], span, left.covered is not None)
    out = {"left.png": members[left.image], "right.png": members[right.image], "disp.exr": target}
    full = np.ones(decode_exr(target).shape, bool)
    out["mask.png"] = members[right.covered] if right.covered is not None else encode_mask(full)
    if right.disparity is not None:
        out["disp_right.exr"] = _scaled(members[right.disparity], span, right.covered is not None)
    return out | {"json": members["json"]}  # a format may read the sample's settings


def _scaled(data: bytes, span: float, holes: bool) -> bytes:
    """A stored unit-baseline disparity times ``span``, exact; NaN where a synthesised view has none."""
    disparity = decode_exr(data) * np.float32(span)
    if holes:
        disparity[disparity <= 0] = np.nan
    return encode_disparity(disparity, EXACT)
