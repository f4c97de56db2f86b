"""``triplet``: rectified triplets (left, centre, right) for code that trains with a triplet loss.

From an output with several views (``synthesis.views``, e.g. ``pipelines/mfs_trinocular.yaml``:
-1, 0 and 1, the source in the centre), each sample becomes ``DEST/triplets/<key>/``:

* ``im0.png``, ``im1.png``, ``im2.png``: the left, centre and right views (the shards' PNG bytes);
* ``disp1.pfm``: the centre view's disparity towards the right view, pixels, ``(b_R - b_C)·d_C``
  (PFM, inf where the centre view has none): ``im2[y, x - disp1] = im1[y, x]``; towards the left
  view it is ``disp1 · (b_C - b_L) / (b_R - b_C)`` (``im0[y, x + that] = im1[y, x]``), the factor
  1 for a symmetric triplet;
* ``mask0.png``, ``mask2.png``: the side views' coverage (255 where the warp reached them, 0 where
  the fill invented the pixel), absent for a side view that is the source (it is all its own);
* ``calib.json``: the three baselines (multiples of the sample's drawn scale) and that factor.

Which member holds which view comes from the sample's own provenance (``settings.views``: the
slots of `mfsgen.shards.members.view_members`), as the index's ``view{k}_baseline`` says it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from mfsgen.common.codecs import decode_exr, encode_pfm
from mfsgen.common.failures import UsageError
from mfsgen.loaders.exports.base import ExportError, ExportFormat, SampleFiles
from mfsgen.loaders.views import PAIR_FIELDS
from mfsgen.shards.layout import check_key
from mfsgen.shards.members import VIEW_FIELDS, VIEW_MEMBERS, ViewFields, decode_member, sample_view_fields
from mfsgen.synthesis.views import DEFAULT_VIEWS, check_views, extra_baselines, stored_baseline

DEFAULT_TRIPLET = (-1.0, 0.0, 1.0)


def parse_triplet(text: str) -> tuple[float, float, float]:
    """``"L,C,R"`` (baselines, L < C < R) as a triplet; UsageError saying what is wrong."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not values[0] < values[1] < values[2]:
        raise UsageError(f"--triplet must be three baselines L,C,R with L < C < R (e.g. -1,0,1), got {text!r}")
    return values[0], values[1], values[2]


class Triplet(ExportFormat):
    name = "triplet"
    description = "(left, centre, right) views of a many-view output and the centre's disparity (--triplet L,C,R)"
    slots: ClassVar[Mapping[str, str]] = {}  # its files come from the views, not from member slots

    def __init__(self, triplet: tuple[float, float, float] = DEFAULT_TRIPLET) -> None:
        self.triplet = (stored_baseline(triplet[0]), stored_baseline(triplet[1]), stored_baseline(triplet[2]))

    def reads(self, fields: Sequence[str]) -> tuple[str, ...]:
        """Every view's members (which three, the sample's provenance says) and the provenance."""
        return tuple(f for f in fields if f in PAIR_FIELDS or f in VIEW_FIELDS)

    def check(self, views: Sequence[ViewFields]) -> None:
        self._chosen(views)

    def choices(self) -> dict[str, Any]:
        return {"triplet": list(self.triplet)}

    def _chosen(self, views: Sequence[ViewFields]) -> tuple[ViewFields, ViewFields, ViewFields]:
        """The triplet's three views among a sample's; ExportError naming a missing one."""
        found = {view.baseline: view for view in views}
        missing = [b for b in self.triplet if b not in found]
        if missing:
            raise ExportError(
                f"triplet {list(self.triplet)}: the output has no view at baseline {missing[0]}; it has {sorted(found)}"
            )
        left, centre, right = (found[b] for b in self.triplet)
        if centre.disparity is None:
            raise ExportError(f"triplet {list(self.triplet)}: the output stores no disparity of its centre view (disp_right.exr)")
        return left, centre, right

    def paths(self, key: str, shard: int, fields: Sequence[str]) -> dict[str, str]:
        """The sample's files by role (its name in the folder): complete when they all exist."""
        check_key(key)
        names = ["im0.png", "im1.png", "im2.png", "disp1.pfm"]
        names += [f"mask{n}.png" for n, baseline in ((0, self.triplet[0]), (2, self.triplet[2])) if baseline != 0.0]
        return {name: f"triplets/{key}/{name}" for name in [*names, "calib.json"]}

    def sample_files(self, key: str, shard: int, members: Mapping[str, bytes]) -> SampleFiles:
        slots = _view_slots(key, members)
        left, centre, right = self._chosen(sample_view_fields(slots, tuple(members)))
        paths = self.paths(key, shard, tuple(members))
        files = {paths[f"im{n}.png"]: members[view.image] for n, view in enumerate((left, centre, right))}
        assert centre.disparity is not None  # _chosen checked it
        disparity = decode_exr(members[centre.disparity]) * np.float32(right.baseline - centre.baseline)
        if centre.covered is not None:  # a synthesised centre has no disparity where it was filled
            disparity[disparity <= 0] = np.inf
        files[paths["disp1.pfm"]] = encode_pfm(disparity)
        for n, view in ((0, left), (2, right)):
            if view.covered is not None:
                files[paths[f"mask{n}.png"]] = members[view.covered]
        factor = (centre.baseline - left.baseline) / (right.baseline - centre.baseline)
        calib = {"baselines": [left.baseline, centre.baseline, right.baseline], "disp1_to_im0": factor}
        files[paths["calib.json"]] = json.dumps(calib, indent=1).encode()
        return SampleFiles(files, {})

    def folder_files(self, samples: Sequence[tuple[str, int]], fields: Sequence[str]) -> dict[str, bytes]:
        return {}


def _view_slots(key: str, members: Mapping[str, bytes]) -> dict[int, float]:
    """The baseline of each extra view slot of sample ``key``, as its provenance records the views
    (``settings.views``); ExportError for a provenance that is no run's (an edited json member,
    which `mfsgen verify` reports as a bad_row) or names a view whose members the sample lacks."""
    try:
        provenance = decode_member("json", members["json"])
        settings = provenance.get("settings", {})
        slots = dict(enumerate(extra_baselines(check_views(settings.get("views", DEFAULT_VIEWS))), 1))
    except (AttributeError, TypeError, ValueError) as error:  # json.JSONDecodeError too
        raise ExportError(f"sample {key}: its provenance records no views mfsgen writes ({error}): `mfsgen verify` it") from None
    lacking = [slot for slot in slots if not all(m.field in members for m in VIEW_MEMBERS.get(slot, ()))]
    if lacking:
        raise ExportError(f"sample {key}: its provenance records view {lacking[0]}, whose members it lacks: `mfsgen verify` it")
    return slots
