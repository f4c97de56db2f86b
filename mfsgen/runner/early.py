"""What a run can tell early of mistakes that would waste all of it: before any image, a shard
size that suits no run of its size (`shard_size_warning`), finished shards that a changed
input list makes again (`changed_inputs_warning`) and images of a folder that its walk leaves out
(`listing_warnings`); then what the first shard it finishes says of the rest.

Some mistakes pass every start-up check and show only in the samples: inputs that nearly all
fail (a folder of thumbnails, a list of the wrong files), or a disparity range that makes every
right view a copy of its background image (``synthesis.max_disparity`` far above the images'
width) or of its left image (far below a pixel), or depth maps that are flat (a model fed the
wrong normalisation: each right view is its left one shifted as a whole). Each such sample is a valid row, so a run of
600,000 would end after hours with a complete, useless dataset; `first_shard_warnings` reads the
first finished shard's rows and names the mistake then, in one line each.
"""

from __future__ import annotations

import math
import re
import shutil
import statistics
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.runner.manifest import OutputSettings
from mfsgen.shards import index as index_stage
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import VIEW_MEMBERS, field_column, view_stat_column
from mfsgen.shards.read import MemberReader
from mfsgen.shards.stats import ShardStats
from mfsgen.sources.listing import (
    LIST_SUFFIXES,
    InputImage,
    glob_misses,
    linked_folders,
    unlisted_files,
)

# Above this share of failed inputs a shard's failures are the run's problem, not a few bad files.
MOST_FAILED = 0.9
# ... and at least this many: the two failed images of a small shard (a resumed run's first may be
# any shard: the photos' notes.png and opencv-logo-white.png share one of 2) are a few bad files.
FEWEST_FAILED = 4
# The paper's settings leave 3-13 % of a right view to fill (88 photos, 640 px wide: median 6 %);
# above half, the view is mostly the background image.
MOSTLY_HOLES = 0.5
# A largest disparity under a pixel: the right view is the left one, shifted by a fraction of a pixel.
NO_PARALLAX_PX = 1.0
# (max - min) / max of a sample's disparity: 0.95-0.97 on photos with the built-in model, 0.52-0.59 for
# the affine baseline's; under this the depth maps are flat (a network fed the wrong normalisation)
# and every right view is its left one shifted as a whole.
FLAT_DEPTH = 0.05
# Targets nearer in their top fifth than in their bottom fifth: none of the 80 photos' (the ground is
# near the bottom of nearly every photograph); this share of a shard's first ones, and at least that
# many (two: the README's `--limit 2` trial), is near and far swapped.
INVERTED_SHARE, FEWEST_INVERTED, INVERTED_PROBES = 0.75, 2, 32
# Largest disparity / width: the paper's rule gives 0.20 (median; 0.35 at most) on the photos at
# their sizes; above this a sample's right view is shifted by much of the image (small images
# under a pixel rule), and a training crop of the default width is mostly padding.
WIDE_DISPARITY = 0.4
# Largest stored disparity / the drawn scale: 1.0 on the photos. Below this the nearest pixels were
# flying ones that sharpening replaced: depth whose nearest values are isolated spikes (an
# affine-invariant depth, 0 nearest, read as depth), so the samples' parallax is a fraction of the scale.
SPIKED_DEPTH = 0.5


# Samples of rule metric (a `baseline` in their row) sharing one largest disparity: the rule moved
# each baseline to reach a bound of synthesis.max_disparity (depth in millimetres read as metres:
# every sample at exactly 1.0 px). This share of a shard's, and at least this many (relative
# difference under CLAMPED_TOLERANCE), is the depth's unit, not the scenes.
CLAMPED_SHARE, FEWEST_CLAMPED, CLAMPED_TOLERANCE = 0.75, 2, 1e-4


# Width of a sample / its input's: images.min_size grows an input smaller than the crop (up to
# images.max_upscale; the demo's photos by 1.0-1.35); a shard's median input grown more than this
# is a whole run of blown-up images. At least this many samples so grown: a shard of 2-4 inputs
# holding one small logo is a few small files, as FEWEST_FAILED's failures are.
UPSCALED, FEWEST_UPSCALED = 1.4, 4


# More shards than this are more files than a folder should hold (three per shard in OUT/shards), and a
# resume reads every shard's parquet before starting.
MANY_SHARDS = 100_000
# output.samples_per_shard's default: larger shards are a choice, and fewer of them than workers idles some.
DEFAULT_SHARD: int = OutputSettings.samples_per_shard


def shard_size_warning(inputs: int, samples_per_shard: int, workers: int) -> str | None:
    """A line when ``output.samples_per_shard`` cuts ``inputs`` images into so many shards that
    their files swamp the output folder, or, above the default size, into fewer shards than the
    run has ``workers`` where the default would not (a shard is one worker's task, and what a
    killed run redoes); else None."""
    shards, default = math.ceil(inputs / samples_per_shard), math.ceil(inputs / DEFAULT_SHARD)
    if shards > MANY_SHARDS:
        problem = f"{3 * shards} files in OUT/shards, each of which a resume reads or checks"
    elif samples_per_shard > DEFAULT_SHARD and shards < min(workers, default):
        problem = (
            f"only {shards} of the {workers} workers {'has' if shards == 1 else 'have'} work (a shard is one worker's task), "
            f"and a run killed at its end redoes whole shards of {samples_per_shard}"
        )
    else:
        return None
    return (
        f"output.samples_per_shard {samples_per_shard} cuts the {inputs} inputs into {shards} shard{'s' * (shards > 1)}: "
        f"{problem}; the default {DEFAULT_SHARD} makes {default}"
    )


def changed_inputs_warning(
    layout: OutputLayout, inputs: Sequence[InputImage], samples_per_shard: int, after_trial: bool = False
) -> str | None:
    """A line when ``layout`` holds finished shards of an input list other than ``inputs`` (its
    ``inputs.parquet``, written by the run that made them): each is made again, since its
    backgrounds were drawn from the whole list, so an image added to a folder of 600,000 half
    converted redoes the half; None when the list is the same, when no shard of it is finished,
    when the shards are a --limit trial's (``after_trial``) of the start of ``inputs``, or when
    ``inputs.parquet`` cannot be read (each shard's stats still tell which list made it)."""
    if not layout.storage.exists(layout.inputs):
        return None
    try:
        rows = index_stage.read_parquet(layout.inputs, columns=["root", "source", "error"], store=layout.storage).to_pylist()
    except (OSError, ValueError):  # damaged or edited: the run writes it again, as it did before it was read here
        return None
    earlier = [(row["root"], row["source"], row["error"]) for row in rows]
    now = [(item.root, item.source, item.error) for item in inputs]
    if earlier == now or (after_trial and now[: len(earlier)] == earlier):
        return None
    finished = sum(
        layout.storage.exists(layout.shard_stats(shard)) for shard in range(math.ceil(len(earlier) / samples_per_shard))
    )
    if not finished:
        return None
    added, gone = len(set(now) - set(earlier)), len(set(earlier) - set(now))
    if [source for _, source, _ in now] == [source for _, source, _ in earlier]:
        change = f"the same files under another root, {earlier[0][0]} before: moved?"  # roots are in the digest
    else:
        change = f"{added} added, {gone} gone{', the order changed' * (not added and not gone)}"
    return (
        f"{layout.root} holds {finished} finished shard{'s' * (finished > 1)} of another input list ({len(earlier)} images; "
        f"now {len(now)}: {change}): "
        f"each is made again, as its backgrounds were drawn from the whole list; to keep them stop now (Ctrl-C) "
        "and restore the list, and convert new images into another --out (`mfsgen merge` joins the two)"
    )


def first_shard_warnings(layout: OutputLayout, stats: ShardStats, remaining: int) -> list[str]:
    """One line per problem that the first shard finished (``stats``, its rows in
    ``layout.shard_index``) shows for the run, with ``remaining`` inputs in no finished shard:
    most inputs failed (`MOST_FAILED`, `FEWEST_FAILED`; while some remain: the end of a run
    where all failed says so itself), a disk too small for the rest at this shard's bytes per
    input, or its samples' median hole fraction, median largest disparity (px) or median
    disparity range is out of all use."""
    where = f"shard {stats.shard} (the first finished, {stats.size} inputs)"
    warnings = [] if remaining <= 0 else _disk_warnings(layout, stats, remaining)
    if remaining > 0 and stats.failed >= max(MOST_FAILED * stats.size, FEWEST_FAILED):
        codes = ", ".join(f"{code} {n}" for code, n in sorted(stats.failure_codes.items(), key=lambda item: -item[1])[:3])
        warnings.append(
            f"{where}: {stats.failed} of its inputs failed ({codes}); if the rest fail alike the run makes "
            f"almost no sample: stop it (Ctrl-C; a rerun resumes) and read the rows' error in {layout.shard_index(stats.shard)}"
        )
    if stats.ok:
        warnings += _sample_warnings(layout, stats.shard, where)
    return warnings


def _disk_warnings(layout: OutputLayout, stats: ShardStats, remaining: int) -> list[str]:
    """A line when the local output's free space is below what ``remaining`` inputs need at the
    shard's tar bytes per input (a full disk stops the run hours in, on a file being written)."""
    if not layout.is_local or not stats.tar_bytes:
        return []
    per_input = stats.tar_bytes / stats.size
    need, free = per_input * remaining, shutil.disk_usage(layout.root).free
    if need <= free:
        return []
    return [
        f"{layout.root}: at shard {stats.shard}'s {per_input / 1e6:.2f} MB per input, the {remaining} inputs to do need "
        f"about {need / 1e9:.1f} GB and its disk has {free / 1e9:.1f} GB free: the run stops once it is full (a rerun resumes); "
        "free space now, or stop (Ctrl-C) and choose another --out"
    ]


# What sets the samples' disparities: the synthesis's scale, or a disparity given as it is (the
# ground_truth pipeline), which no synthesis setting scales.
_CHECK_SCALE = (
    "synthesis.max_disparity and synthesis.rule (for a disparity given as it is, depth.precomputed.scale: "
    "a 16-bit KITTI-style PNG holds 256 d, scale 0.00390625)"
)


def _sample_warnings(layout: OutputLayout, shard: int, where: str) -> list[str]:
    """A line when the shard's samples are mostly holes, have no parallax or flat disparity."""
    columns = ("hole_fraction", "disp_min", "disp_max", "width")
    # only these columns: the whole table would need every member a step of one's own registers
    read = ["status", *columns, "scale", "orig_width", "baseline"]
    rows = index_stage.read_parquet(layout.shard_index(shard), columns=read, store=layout.storage)
    # a step of one's own may leave a statistic out (null): only samples with all of them count
    ok = rows.filter(pc.equal(rows["status"], "ok")).select(columns).drop_null()
    if not ok.num_rows:
        return []
    holes, largest, width = (statistics.median(ok[column].to_pylist()) for column in ("hole_fraction", "disp_max", "width"))
    pairs = zip(ok["disp_min"].to_pylist(), ok["disp_max"].to_pylist(), strict=True)
    spread = statistics.median((high - low) / high if high > 0 else 0.0 for low, high in pairs)
    if holes > MOSTLY_HOLES:
        return [
            f"{where}: its right views are mostly holes (median hole fraction {holes:.2f}; the paper's settings "
            f"leave about 0.06), each mostly its background image: the median largest disparity is {largest:.0f} px "
            f"in images of median width {width:.0f} px; check {_CHECK_SCALE}"
        ]
    if largest < NO_PARALLAX_PX:
        return [
            f"{where}: its samples have no parallax (median largest disparity {largest:.2f} px, in images of "
            f"median width {width:.0f} px): each right view is its left one; check {_CHECK_SCALE}"
        ]
    if spread < FLAT_DEPTH:
        return [
            f"{where}: its depth maps are flat (median disparity range {100 * spread:.1f} % of the largest): each right view "
            "is its left one shifted as a whole; check depth.spec (normalisation, output_kind) or depth.precomputed"
        ]
    return (
        _scale_warnings(rows, where)
        or _view_warnings(layout, shard, where)
        or _clamped_warnings(layout, shard, rows, where)
        or _upscale_warnings(layout, shard, rows, where)
        or _inverted_warnings(layout, shard, where)
    )


def _view_warnings(layout: OutputLayout, shard: int, where: str) -> list[str]:
    """A line when an extra view (``synthesis.views``) is mostly holes in the shard's samples: its
    baseline multiplies the drawn disparity, so ``views: [1.0, 100]`` makes a view of the background
    image alone, in every sample, with no warning of the right views' (theirs are fine)."""
    columns = [view_stat_column(slot, stat) for slot in VIEW_MEMBERS for stat in ("baseline", "hole_fraction")]
    rows = index_stage.read_parquet(layout.shard_index(shard), columns=["status", *columns], store=layout.storage)
    ok = rows.filter(pc.equal(rows["status"], "ok"))
    holed: dict[float, float] = {}
    for slot in VIEW_MEMBERS:
        pairs = ok.select([view_stat_column(slot, "baseline"), view_stat_column(slot, "hole_fraction")]).drop_null()
        for baseline in set(pairs.column(0).to_pylist()):  # a slot holds one baseline in a run's samples
            fractions = pairs.filter(pc.equal(pairs.column(0), baseline)).column(1).to_pylist()
            if statistics.median(fractions) > MOSTLY_HOLES:
                holed[baseline] = statistics.median(fractions)
    if not holed:
        return []
    listed = ", ".join(f"{baseline:g} (median hole fraction {fraction:.2f})" for baseline, fraction in sorted(holed.items()))
    return [
        f"{where}: its extra views at baseline {listed} are mostly holes, each mostly its background image: a view's "
        "baseline multiplies the drawn disparity (1.0: the right view); check synthesis.views (the shipped ones reach 2.0)"
    ]


def _clamped_warnings(layout: OutputLayout, shard: int, rows: pa.Table, where: str) -> list[str]:
    """A line when most of the shard's rule-metric samples (index ``rows`` with a ``baseline``)
    have one largest disparity (`CLAMPED_SHARE`, `FEWEST_CLAMPED`), the lower bound of their
    synthesis.max_disparity: the rule widened their baselines to reach it, as depth in millimetres
    read as metres makes it do (at the upper bound, near scenes narrowed them: no unit is wrong)."""
    ok = rows.filter(pc.equal(rows["status"], "ok")).select(["disp_max", "baseline"]).drop_null()
    largest = ok["disp_max"].to_pylist()
    if len(largest) < FEWEST_CLAMPED:
        return []
    common = statistics.median(largest)
    same = sum(abs(value - common) <= CLAMPED_TOLERANCE * common for value in largest)
    if same < CLAMPED_SHARE * len(largest) or not _is_lower_bound(layout, shard, common):
        return []
    baseline = statistics.median(ok["baseline"].to_pylist())
    return [
        f"{where}: {same} of its {len(largest)} samples have the same largest disparity, {common:.2f} px: rule metric "
        f"widened each baseline (median {baseline:.2f} m) to reach the lower bound of synthesis.max_disparity, so the depth "
        "is not metres? depth in millimetres needs depth.precomputed.scale 0.001 (a depth model's output: its unit), "
        "centimetres 0.01"
    ]


def _is_lower_bound(layout: OutputLayout, shard: int, disparity: float) -> bool:
    """Whether ``disparity`` (px) is the lower bound of the synthesis.max_disparity that the
    shard's first readable sample records in its provenance."""
    bounds = _first_provenance(layout, shard).get("settings", {}).get("max_disparity")
    return isinstance(bounds, list) and bool(bounds) and abs(disparity - bounds[0]) <= CLAMPED_TOLERANCE * disparity


def _first_provenance(layout: OutputLayout, shard: int) -> dict[str, Any]:
    """The provenance (json member) of the shard's first readable sample, {} when none is."""
    with MemberReader(layout.root, layout.storage) as reader:
        for row in _located_rows(layout, shard, "json", FEWEST_CLAMPED):
            try:
                provenance = reader.read_value(row, "json")
            except (OSError, ValueError):  # a member that cannot be read is verify's to report, not a warning's
                continue
            return provenance if isinstance(provenance, dict) else {}
    return {}


def _located_rows(layout: OutputLayout, shard: int, field: str, count: int) -> list[dict[str, Any]]:
    """The first ``count`` ok rows of the shard's index that locate member ``field``."""
    prefix = field_column(field)
    columns = ["status", "key", "tar", "height", "width", *(f"{prefix}_{part}" for part in ("offset", "size", "sha256"))]
    rows = index_stage.read_parquet(layout.shard_index(shard), columns=columns, store=layout.storage).to_pylist()
    return [row for row in rows if row["status"] == "ok" and row[f"{prefix}_offset"] is not None][:count]


def _upscale_warnings(layout: OutputLayout, shard: int, rows: pa.Table, where: str) -> list[str]:
    """A line when the shard's median sample (of its index ``rows``) is its input upscaled by more
    than `UPSCALED`, in at least `FEWEST_UPSCALED` samples; its advice follows the
    ``images.min_size`` the first sample records (one written height first, [320, 608], blew
    every landscape photo up 1.52x)."""
    ok = rows.filter(pc.equal(rows["status"], "ok")).select(["width", "orig_width"]).drop_null()
    factors = [w / o for w, o in zip(ok["width"].to_pylist(), ok["orig_width"].to_pylist(), strict=True) if o]
    upscaled = sum(factor > UPSCALED for factor in factors)
    if upscaled < FEWEST_UPSCALED or (factor := statistics.median(factors)) <= UPSCALED:
        return []
    return [
        f"{where}: {upscaled} of its {len(factors)} samples are their inputs upscaled, the median {factor:.2f}x (no detail "
        f"the input lacks, {factor**2:.1f}x the pixels to store): {_upscale_advice(_first_provenance(layout, shard))}"
    ]


def _upscale_advice(provenance: Mapping[str, Any]) -> str:
    """What to change for inputs upscaled to the training crop, by the images settings of ``provenance``."""
    images = provenance.get("images") or {}
    size = images.get("min_size")
    if isinstance(size, list) and len(size) == 2 and size[0] < size[1]:
        return (
            f"images.min_size {size} looks written height first: it is [width, height], the training crop's "
            f"([{size[1]}, {size[0]}] for a landscape crop)"
        )
    crop = f"images.min_size {size}" if isinstance(size, list) else "images.min_size"
    return (
        f"the inputs are smaller than the training crop, {crop} ([width, height]), and are grown to it: use a smaller "
        f"images.min_size or larger inputs, or a lower images.max_upscale (now {images.get('max_upscale', '?')}) to "
        "leave out the inputs that need more"
    )


def _inverted_warnings(layout: OutputLayout, shard: int, where: str) -> list[str]:
    """A line when most of the shard's targets are nearer at the top than at the bottom
    (`INVERTED_SHARE` of at least `FEWEST_INVERTED`, of the first `INVERTED_PROBES`): a network
    that outputs depth read as inverse depth (or the reverse) swaps near and far in every sample."""
    field = "disp.exr"  # the source view's disparity, the sample contract's (mfsgen.shards.members)
    ok = _located_rows(layout, shard, field, INVERTED_PROBES)
    if len(ok) < FEWEST_INVERTED:
        return []
    inverted = 0
    with MemberReader(layout.root, layout.storage) as reader:
        for row in ok:
            try:
                disparity = reader.read_value(row, field)
            except (OSError, ValueError):  # a member that cannot be read is verify's to report, not a warning's
                continue
            band = max(disparity.shape[0] // 5, 1)
            top, bottom = (np.where(np.isfinite(rows), rows, 0.0).mean() for rows in (disparity[:band], disparity[-band:]))
            inverted += bool(top > bottom)
    if inverted < INVERTED_SHARE * len(ok):
        return []
    return [
        f"{where}: {inverted} of its first {len(ok)} targets are nearer at the top than at the bottom (the photos' are "
        "nearer at the bottom, the ground): near and far swapped? check depth.spec.output_kind (depth against "
        "inverse_depth) or depth.precomputed.kind"
    ]


def _scale_warnings(rows: pa.Table, where: str) -> list[str]:
    """A line when the shard's largest disparities are much of the image's width, or far below the
    scale drawn (`WIDE_DISPARITY`, `SPIKED_DEPTH`); rows: its index's status, width, disp_max, scale."""
    ok = rows.filter(pc.equal(rows["status"], "ok")).select(["width", "disp_max", "scale"]).drop_null()
    ok = ok.filter(pc.greater(ok["scale"], 0))
    if not ok.num_rows:
        return []
    largest, width, scale = (statistics.median(ok[column].to_pylist()) for column in ("disp_max", "width", "scale"))
    if largest > WIDE_DISPARITY * width:
        return [
            f"{where}: its largest disparities are {100 * largest / width:.0f} % of the image width (median {largest:.0f} px in "
            f"images of median width {width:.0f} px; the paper's are 20 %): small images under a pixel rule; use "
            "synthesis.rule width (a fraction of the width), a smaller synthesis.max_disparity, or larger images.min_size"
        ]
    ratios = [high / drawn for high, drawn in zip(ok["disp_max"].to_pylist(), ok["scale"].to_pylist(), strict=True)]
    if statistics.median(ratios) < SPIKED_DEPTH:
        return [
            f"{where}: its targets' largest disparity is {100 * statistics.median(ratios):.0f} % of the scale drawn (median; "
            f"{largest:.1f} of {scale:.0f} px): the nearest pixels were isolated spikes that sharpening replaced, so the "
            "samples have a fraction of the parallax meant; an affine-invariant depth (0 = nearest, as Marigold writes it) "
            "read as depth? check depth.spec.output_kind or depth.precomputed.kind"
        ]
    return []


def glob_hint(glob: str, path: str) -> str:
    """Why a glob may match nothing, as written: brace alternatives (a shell's, not pathlib's), or
    a first folder that repeats the input's own (a glob is relative to ``path``)."""
    if "{" in glob:  # shells expand '{jpg,png}'; pathlib's glob matches the braces themselves
        return "; a glob has no {a,b} alternatives: '*.jp*g' takes .jpg and .jpeg"
    first, _, rest = glob.partition("/")
    if rest and first == Path(path.rstrip("/")).name:
        return f"; a glob is relative to path ({path}): {rest!r} is what it names from there"
    return ""


def left_out_hints(source: Mapping[str, Any]) -> list[str]:
    """What a folder input's walk leaves out that the user may have meant to convert: folders
    behind links it does not follow, files its glob misses for letter case or for their
    extension's other spelling, files of formats no folder is walked for
    (`mfsgen.sources.listing.linked_folders`, `glob_misses`, `unlisted_files`)."""
    hints = []
    if linked := linked_folders(source):
        names = ", ".join(linked[:3]) + (", ..." if len(linked) > 3 else "")
        hints.append(
            f"{len(linked)} linked folders are not walked ({names}): give each as an input of its own, "
            "or list its images in a .txt"
        )
    case_only, spelt = glob_misses(source)
    if case_only:
        hints.append(f"{case_only} more match it but for letter case (a glob is case-sensitive: '*.[jJ][pP][gG]' takes both)")
    if spelt:
        kinds = ", ".join(f"{suffix} {n}" for suffix, n in sorted(spelt.items()))
        hints.append(
            f"{sum(spelt.values())} more are its format with the extension spelt otherwise ({kinds}): "
            "a folder without a glob takes every image extension"
        )
    if unlisted := unlisted_files(source):
        kinds = ", ".join(f"{suffix} {n}" for suffix, n in sorted(unlisted.items()))
        hints.append(
            f"{sum(unlisted.values())} files of formats a folder is not walked for are left out ({kinds}): "
            "convert them, or list them in a .txt to try them"
        )
    return hints


def splits_hints(splits: Counter[str]) -> list[str]:
    """The hint for a folder input whose images lie in folders of several splits (`split_folders`)."""
    if len(splits) <= 1:
        return []
    folders = ", ".join(f"{name}/ {n}" for name, n in sorted(splits.items()))
    return [
        f"it holds the images of several splits ({folders}), walked all together: a held-out split "
        "converted as training data leaks into evaluation; point path at the training split's folder"
    ]


# A folder named for a dataset split (train2017, val, validation, test_images, eval...), by the
# split its word names
_SPLITS = {"train": "train", "training": "train", "val": "val", "valid": "val", "validation": "val", "eval": "val"}
_SPLITS |= {"test": "test", "testing": "test"}
_SPLIT_FOLDER = re.compile(rf"({'|'.join(_SPLITS)})([\d_-].*)?", re.IGNORECASE)


def split_folders(source: Mapping[str, Any], images: Sequence[InputImage]) -> Counter[str]:
    """A folder input's images by the first folder of their path inside it named for a dataset
    split (``train2017``, ``val``, ``test``), for a path given one level too high (COCO's root,
    with train2017/ and val2017/ beside each other); empty when they name one split only (train,
    val or test), and for lists and recipes, which choose their files."""
    if "recipe" in source or str(source["path"]).lower().endswith(LIST_SUFFIXES):
        return Counter()
    found: Counter[str] = Counter()
    kinds: set[str] = set()
    for image in images:
        match = next((m for m in map(_SPLIT_FOLDER.fullmatch, image.source.split("/")[:-1]) if m), None)
        if match is not None:
            found[match[0]] += 1
            kinds.add(_SPLITS[match[1].lower()])
    # folders of one split only are no mix: Places365's categories train_railway/, train_station/...
    return found if len(kinds) > 1 else Counter()


def listing_warnings(sources: Sequence[Mapping[str, Any]], inputs: Sequence[InputImage]) -> list[str]:
    """One line for each folder input whose walk leaves out files the user may have meant
    (`left_out_hints`) or takes several splits together (`splits_hints`): the run converts what
    it lists, and says so before any image, so that half a collection written IMG_0001.JPG is
    not found missing after the run, nor a test split in the training data."""
    warnings = []
    for i, source in enumerate(sources):
        folder = str(storage.local_path(source["path"]).absolute()) if storage.is_local(source["path"]) else None
        images = [image for image in inputs if image.root == folder]  # a folder's images have it as their root
        hints = left_out_hints(source)
        hints += splits_hints(split_folders(source, images))
        if hints:
            warnings.append(f"inputs[{i}] {source['path']}: {'; '.join(hints)}")
    return warnings


def worker_count_warning(workers: int, remote: bool, cores: int) -> str | None:
    """A line when a run starts more ``workers`` on this machine than it has ``cores`` (those this
    process may use: its CPU affinity and cgroup quota); None for workers elsewhere (``remote``)."""
    if remote or workers <= cores:
        return None
    return (
        f"executor.n_jobs {workers} is above the {cores} cores this process may use: the workers share them, so the run "
        f"goes no faster than with {cores} (on 2 cores 16 workers took 3.3x as long as 2), and each holds its own "
        "networks in memory; set executor.n_jobs (--n-jobs) to -1 for one per core"
    )
