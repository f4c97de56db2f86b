"""The export format interface: what one layout writes for a sample and for the whole folder.

A format is an `ExportFormat` subclass: a `name`, a table of `slots` (where each member it has a
place for goes, by member field), the members its loaders need (`required`: refused without them),
and hooks for what it adds or encodes its own way (a disparity codec, derived
files such as MiddEval3's ``mask0nocc.png``, hard links, folder-level lists). `mfsgen.loaders.export`
streams the samples through `ExportFormat.sample_files` and writes what it returns; formats
never touch DEST themselves. The registry is `mfsgen.loaders.exports.registry.FORMATS`; a format
of one's own is named ``module:Class`` (docs/ARCHITECTURE.md, "What a change touches").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import cv2
import numpy as np

from mfsgen.common.codecs import encode_pfm
from mfsgen.loaders.augment import scale_disparity, scaled_size
from mfsgen.shards.layout import SHARD_DIGITS, check_key
from mfsgen.shards.members import EncodeOptions, Member, ViewFields, all_members, member
from mfsgen.synthesis.warp import DEFAULT_DISCONTINUITY, warp_with_zbuffer

OCCLUSION_FIELD, RIGHT_DISPARITY_FIELD, CONFIDENCE_FIELD, DISPARITY_FIELD = "occ.png", "disp_right.exr", "conf.png", "disp.exr"
# The role of a right-view disparity computed for an output without the member (`right_disparity`).
COMPUTED_RIGHT = f"computed:{RIGHT_DISPARITY_FIELD}"
# The views of a layout whose loaders glob *.jpg (`ExportFormat.jpeg_views`) are JPEG: quality 100
# without chroma subsampling, the closest a JPEG gets to the shards' PNGs (docs/loader.md states
# the measured difference).
JPEG_QUALITY = 100
_JPEG = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
_VIEWS = ("left.png", "right.png")


class ExportError(ValueError):
    """An export that cannot start or go on (a DEST holding other data, an unknown format, a
    member the format needs that the output lacks)."""


def png(image: np.ndarray) -> bytes:
    """(H, W) uint8/uint16 gray or (H, W, 3) uint8 RGB -> PNG bytes (OpenCV, fast level 1)."""
    pixels = image[..., ::-1] if image.ndim == 3 else image
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(pixels), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"OpenCV could not encode a PNG of shape {image.shape} {image.dtype}")
    return buffer.tobytes()


def jpeg(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (OpenCV, `JPEG_QUALITY`, 4:4:4)."""
    ok, buffer = cv2.imencode(".jpg", np.ascontiguousarray(image[..., ::-1]), _JPEG)
    if not ok:
        raise ValueError(f"OpenCV could not encode a JPEG of shape {image.shape} {image.dtype}")
    return buffer.tobytes()


def disparity_png(disparity: np.ndarray, scale: float) -> tuple[bytes, int]:
    """A 16-bit disparity PNG holding round(scale d), 0 = no ground truth, and the number of
    pixels it cannot store (KITTI: scale 256, CREStereo: scale 32).

    disparity: (H, W) float, pixels; NaN/inf = no ground truth. Valid disparities below
    1/(2 scale) px are stored as 1/scale px (0 would mark them invalid); those above 65535/scale
    px, and negative ones (which no synthesised map has), cannot be stored and are marked invalid
    (0), not clipped, so that no training target is silently wrong. Returns (PNG bytes, pixels
    marked invalid that had a finite disparity).
    """
    values = np.asarray(disparity, dtype=np.float64)
    finite = np.isfinite(values)
    scaled = np.rint(np.where(finite, values, 0.0) * scale)
    unstorable = finite & ((scaled > 65535) | (values < 0))
    stored = np.where(finite & ~unstorable, np.maximum(scaled, 1), 0).astype(np.uint16)
    return png(stored), int(np.count_nonzero(unstorable))


def pfm(disparity: np.ndarray, none: float) -> bytes:
    """A disparity map (NaN = none) as PFM, with `none` (inf for Middlebury, Scene Flow's `NO_DISPARITY`) there."""
    return encode_pfm(np.where(np.isfinite(disparity), disparity, none))


def level_prefix(level: str) -> str:
    """The role prefix of a resolution level's files: none at full resolution."""
    return f"{level}:" if level not in ("", "F") else ""


def right_disparity(left: np.ndarray, disparity: np.ndarray, discontinuity: float) -> np.ndarray:
    """The right view's disparity implied by the left view's: the left pixels forward-warped to
    x - d by the synthesis warp (`warp_with_zbuffer`: one surface across steps up to
    `discontinuity` px, the nearest surface wins), NaN where no left pixel lands.

    left: (H, W, 3) uint8; disparity: (H, W) float32, pixels, NaN = none. For the warping methods
    (mfs, affine, superpixels) this is the warp's own right-view disparity, the ``disp_right.exr``
    member, up to the stored disparity's rounding. Returns (H, W) float32, pixels.
    """
    warped = warp_with_zbuffer(left, disparity, discontinuity=discontinuity, count_collisions=False)
    return np.where(warped.covered, warped.right_disparity, np.nan).astype(np.float32)


def _computed_right(decoded: Decoded, factor: float) -> np.ndarray:
    """A sample's computed right-view disparity (NaN = none), with its recorded warp setting, at a
    level; warped once per sample (kept in `decoded`) for all of its files and levels."""
    if COMPUTED_RIGHT not in decoded:
        settings = decoded["json"].get("settings", {}) if "json" in decoded.members else {}  # the warp's default without it
        discontinuity = float(settings.get("discontinuity", DEFAULT_DISCONTINUITY))
        decoded[COMPUTED_RIGHT] = right_disparity(decoded["left.png"], decoded[DISPARITY_FIELD], discontinuity)
    return resampled(member(RIGHT_DISPARITY_FIELD), decoded[COMPUTED_RIGHT], factor)


def stored_or_computed_right(decoded: Decoded, factor: float = 1.0) -> np.ndarray:
    """The right view's disparity at `factor` of full resolution, (H, W) float32 px, NaN = none:
    the ``disp_right.exr`` member, or without it the one the synthesis warp implies (`right_disparity`)."""
    if RIGHT_DISPARITY_FIELD in decoded.members:
        return resampled(member(RIGHT_DISPARITY_FIELD), decoded[RIGHT_DISPARITY_FIELD], factor)
    return _computed_right(decoded, factor)


class Decoded(dict):
    """A sample's members decoded on first use, once for all of a format's files and levels;
    disparities with NaN where they have none (a right-view disparity stores 0 there)."""

    def __init__(self, members: Mapping[str, bytes]) -> None:
        super().__init__()
        self.members = members

    def __missing__(self, field: str) -> np.ndarray:
        entry = member(field)
        value = entry.decode(self.members[field])
        if entry.resample == "disparity" and entry.view == "right":
            value = np.where(value > 0, value, np.nan).astype(np.float32)
        self[field] = value
        return value


def resampled(entry: Member, value: np.ndarray, factor: float) -> np.ndarray:
    """A member's value at `factor` of its resolution (MiddEval3's H and Q), as loaders resample it."""
    if factor == 1.0:
        return value
    size = scaled_size(value.shape[:2], factor, factor)
    if entry.resample == "disparity":
        scaled = scale_disparity(value, size)  # 0 where a pixel mixed one without disparity
        return np.where(scaled > 0, scaled, np.nan).astype(np.float32)
    if entry.resample == "nearest":
        return cv2.resize(value.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    return cv2.resize(value, size, interpolation=cv2.INTER_AREA)  # area averaging: no aliasing


@dataclass(frozen=True)
class SampleFiles:
    """What a format writes for one sample, paths relative to DEST: `files` (bytes, each written
    atomically), `links` (path -> the path in `files` it is a hard link of), and `invalid` (finite
    disparities the format cannot store, marked invalid)."""

    files: dict[str, bytes]
    links: dict[str, str]
    invalid: int = 0


class ExportFormat:
    """One export layout (docs/loader.md, "Export").

    name: the ``--format`` value. description: one line for ``mfsgen export --help``.
    slots: where each member goes, by member field: a path template relative to DEST with
    ``{key}`` (the sample key), ``{shard}`` (its shard, six digits) and ``{level}`` (a resolution
    level's name, `levels`). Members without a slot are not exported. A ``disp_right.exr`` slot
    is filled also from an output without that member: computed (`right_disparity`), with a note.
    levels: resolution levels and their scale factors (only MiddEval3 has several; roles of a
    level other than full resolution are prefixed ``H:``). required: members whose absence
    refuses the export. unplaced: member -> a note when the output has it but the layout has no
    place. linked: role -> (path template, the role of the file it is a hard link of: one
    rendering serves a layout's several passes or exposures). openstereo: split-list file -> the
    roles (left, right, disparity) of each of its lines (OpenStereo's data configs read these:
    paths relative to DEST, space-separated). jpeg_views: the left and right views as JPEG (`jpeg`),
    for layouts whose loaders glob ``*.jpg``; masks and confidence keep the shards' PNG bytes.
    synthesised_left_note: a note when ``--pair`` puts a synthesised view on the left (whose
    filled pixels have no ground truth), for a layout some of whose loaders train on its "none".
    """

    name: ClassVar[str]
    description: ClassVar[str]
    slots: ClassVar[Mapping[str, str]]
    levels: ClassVar[Mapping[str, float]] = {"": 1.0}
    required: ClassVar[tuple[str, ...]] = ()
    unplaced: ClassVar[Mapping[str, str]] = {}
    linked: ClassVar[Mapping[str, tuple[str, str]]] = {}
    openstereo: ClassVar[Mapping[str, tuple[str, str, str]]] = {}
    jpeg_views: ClassVar[bool] = False
    synthesised_left_note: ClassVar[str | None] = None

    def reads(self, fields: Sequence[str]) -> tuple[str, ...]:
        """The members (of an output holding `fields`) a sample's files are made of when they are
        not the left and right views' (`mfsgen.loaders.views.pair_members`): none here; the
        triplet format reads its three views."""
        return ()

    def check(self, views: Sequence[ViewFields]) -> None:
        """ExportError when an output whose samples have `views` (``StereoDataset.views``) lacks
        what the format writes; the export checks every sample's views before it writes."""

    def choices(self) -> dict[str, Any]:
        """The format's own choices besides its name, recorded in DEST (a resume with others is
        refused): none here; the triplet's baselines."""
        return {}

    def members(self, fields: Sequence[str]) -> tuple[str, ...]:
        """The members this format writes of those an output holds (`fields`): the ones it has a
        slot for. The one place that chooses them."""
        return tuple(field for field in fields if field in self.slots)

    def notes(self, fields: Sequence[str], root: str) -> list[str]:
        """What the export says at its end about output `root` holding members `fields`: a
        right-view disparity it computed, the members of `unplaced` not exported."""
        computed = (
            [
                f"the right-view disparity is computed from the left one by the synthesis warp, as {root} has no "
                f"{RIGHT_DISPARITY_FIELD}: to export the stored one, run its manifest with --set "
                f"'encode.optional_members=[{RIGHT_DISPARITY_FIELD}]' into another --out (or with --overwrite: "
                "another manifest's run, made anew)"
            ]
            if self._computes_right(fields)
            else []
        )
        return computed + [note for field, note in self.unplaced.items() if field in fields]

    def _computes_right(self, fields: Sequence[str]) -> bool:
        return RIGHT_DISPARITY_FIELD in self.slots and RIGHT_DISPARITY_FIELD not in fields

    def paths(self, key: str, shard: int, fields: Sequence[str]) -> dict[str, str]:
        """Every file of a sample, by role: the member field of each slot, the `derived_roles`, and
        the `linked` files whose source the sample has; roles of a lower level prefixed (``H:``).
        The sample is complete when all of them exist."""
        check_key(key)  # a key from the index becomes a path in DEST: never one outside it
        paths: dict[str, str] = {}
        for level in self.levels:
            prefix = level_prefix(level)
            values = {"key": key, "shard": f"{shard:0{SHARD_DIGITS}d}", "level": level}
            roles = {field: self.slots[field] for field in self.members(fields)} | self.derived_roles(fields)
            if self._computes_right(fields):
                roles[COMPUTED_RIGHT] = self.slots[RIGHT_DISPARITY_FIELD]
            roles |= {role: template for role, (template, source) in self.linked.items() if source in roles}
            paths |= {prefix + role: template.format(**values) for role, template in roles.items()}
        return paths

    def links(self, paths: Mapping[str, str]) -> dict[str, str]:
        """The hard links among a sample's `paths`: path -> the path of the file it links."""
        return {
            paths[prefix + role]: paths[prefix + source]
            for role, (_, source) in self.linked.items()
            for prefix in map(level_prefix, self.levels)
            if prefix + role in paths
        }

    def derived_roles(self, fields: Sequence[str]) -> dict[str, str]:
        """Files a format derives from the members (role -> path template), per level."""
        return {}

    def encode_view(self, entry: Member, data: bytes, decoded: Decoded) -> bytes:
        """An image or mask member at full resolution: the shard's own PNG bytes (the views as
        JPEG with `jpeg_views`)."""
        return jpeg(decoded[entry.field]) if self.jpeg_views and entry.field in _VIEWS else data

    def encode_disparity(self, disparity: np.ndarray) -> tuple[bytes, int]:
        """A disparity (NaN = none) in the format's file, and the pixels it marked invalid."""
        raise NotImplementedError(f"export format {self.name} has a disparity slot but no encode_disparity")

    def derived_files(self, prefix: str, paths: Mapping[str, str], decoded: Decoded, disparity: np.ndarray) -> dict[str, bytes]:
        """The files of `derived_roles` at one level, from that level's left-view `disparity`."""
        return {}

    def sample_files(self, key: str, shard: int, members: Mapping[str, bytes]) -> SampleFiles:
        """What this format writes for one sample; members: its raw members by field."""
        paths = self.paths(key, shard, tuple(members))
        links = self.links(paths)
        decoded = Decoded(members)
        files: dict[str, bytes] = {}
        invalid = 0
        for level, factor in self.levels.items():
            prefix, disparity = level_prefix(level), None
            for entry in all_members():
                path = paths.get(prefix + entry.field)
                if path is None:
                    continue
                if entry.resample == "disparity":
                    value = resampled(entry, decoded[entry.field], factor)
                    disparity = value if entry.field == DISPARITY_FIELD else disparity
                    files[path], count = self.encode_disparity(value)
                    invalid += count
                elif factor != 1.0:
                    files[path] = _resampled_bytes(entry, resampled(entry, decoded[entry.field], factor))
                else:
                    files[path] = self.encode_view(entry, decoded.members[entry.field], decoded)
            if prefix + COMPUTED_RIGHT in paths:
                files[paths[prefix + COMPUTED_RIGHT]], count = self.encode_disparity(_computed_right(decoded, factor))
                invalid += count
            if disparity is not None:
                files |= self.derived_files(prefix, paths, decoded, disparity)
        return SampleFiles(files, links, invalid)

    def folder_files(self, samples: Sequence[tuple[str, int]], fields: Sequence[str]) -> dict[str, bytes]:
        """The folder-level files, written once every sample is: the `openstereo` split lists.
        samples: (key, shard) of every exported sample, in index order."""
        lists: dict[str, list[str]] = {name: [] for name in self.openstereo}
        for key, shard in samples:
            paths = self.paths(key, shard, fields)
            for name, roles in self.openstereo.items():
                lists[name].append(" ".join(paths[role] for role in roles))
        return {name: "".join(f"{line}\n" for line in lines).encode() for name, lines in lists.items()}


def _resampled_bytes(entry: Member, value: np.ndarray) -> bytes:
    """An image, mask or confidence at a lower level, encoded as the shards store its kind."""
    if value.dtype.kind == "f":  # a confidence: its member's own 16-bit encoding
        return entry.encode(np.clip(value, 0.0, 1.0), EncodeOptions())
    return png(value * np.uint8(255) if value.dtype == bool else value)
