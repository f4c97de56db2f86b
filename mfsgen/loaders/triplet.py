"""Export rectified triplets (left, centre, right) for code that trains with a triplet loss.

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

As `mfsgen.loaders.export`: every file is written atomically, a sample whose files all exist is
skipped when the export is run again, and ``DEST/mfsgen_export.json`` records the source's index
SHA-256 and the triplet, so that a DEST holding another export is refused.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mfsgen.common.atomic import atomic_write_bytes
from mfsgen.common.codecs import decode_exr, encode_pfm
from mfsgen.loaders.export import RECORD, ExportError, _check_record
from mfsgen.loaders.reader import open_dataset
from mfsgen.shards.layout import OutputLayout, check_key
from mfsgen.shards.members import ViewFields

FORMAT = "triplet"
DEFAULT_TRIPLET = (-1.0, 0.0, 1.0)


def parse_triplet(text: str) -> tuple[float, float, float]:
    """``"L,C,R"`` (baselines, L < C < R) as a triplet; ValueError saying what is wrong."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 3 or not values[0] < values[1] < values[2]:
        raise ValueError(f"a triplet is three baselines L,C,R with L < C < R (e.g. -1,0,1), got {text!r}")
    return values[0], values[1], values[2]


def triplet_views(views: Sequence[ViewFields], triplet: tuple[float, float, float]) -> tuple[ViewFields, ...]:
    """The three views of ``triplet`` among a sample's ``views``; ExportError naming a missing one."""
    found = {view.baseline: view for view in views}
    missing = [b for b in triplet if b not in found]
    if missing:
        raise ExportError(f"triplet {list(triplet)}: the output has no view at baseline {missing[0]}; it has {sorted(found)}")
    chosen = tuple(found[b] for b in triplet)
    if chosen[1].disparity is None:
        raise ExportError(f"triplet {list(triplet)}: the output stores no disparity of its centre view (disp_right.exr)")
    return chosen


def triplet_files(key: str, members: Mapping[str, bytes], views: Sequence[ViewFields]) -> dict[str, bytes]:
    """One sample's files by path relative to DEST (the module's layout). members: raw, by field."""
    check_key(key)
    left, centre, right = views
    folder = f"triplets/{key}"
    files = {f"{folder}/im{n}.png": members[view.image] for n, view in enumerate(views)}
    assert centre.disparity is not None  # triplet_views checked it
    disparity = decode_exr(members[centre.disparity]) * np.float32(right.baseline - centre.baseline)
    if centre.covered is not None:  # a synthesised centre has no disparity where it was filled
        disparity[disparity <= 0] = np.inf
    files[f"{folder}/disp1.pfm"] = encode_pfm(disparity)
    for n, view in ((0, left), (2, right)):
        if view.covered is not None:
            files[f"{folder}/mask{n}.png"] = members[view.covered]
    factor = (centre.baseline - left.baseline) / (right.baseline - centre.baseline)
    calib = {"baselines": [v.baseline for v in views], "disp1_to_im0": factor}
    files[f"{folder}/calib.json"] = json.dumps(calib, indent=1).encode()
    return files


def export_triplet(
    out_dir: str | Path, dest: str | Path, triplet: tuple[float, float, float] = DEFAULT_TRIPLET, *, progress: bool = True
) -> dict[str, Any]:
    """Export the successful samples of output folder `out_dir` to `dest` as triplets.

    Returns a summary as `mfsgen.loaders.export.export`'s: samples, written, skipped, notes.
    Raises ExportError for a triplet the output lacks or a DEST holding another export.
    """
    out, dest = Path(out_dir), Path(dest)
    dataset = open_dataset(out)
    if len(dataset):
        triplet_views(dataset.views(0), triplet)
    index_sha256 = hashlib.sha256(Path(OutputLayout(str(out)).index).read_bytes()).hexdigest()
    _check_record(dest, FORMAT, index_sha256, (triplet[0], triplet[2]))
    recorded = json.loads((dest / RECORD).read_text()).get("triplet") if (dest / RECORD).is_file() else list(triplet)
    if recorded != list(triplet):
        raise ExportError(f"{dest} holds the triplet {recorded}, not {list(triplet)}: remove {dest} or choose another DEST")
    record = {"format": FORMAT, "source": str(out.absolute()), "index_sha256": index_sha256, "samples": len(dataset)}
    record |= {"pair": [triplet[0], triplet[2]], "triplet": list(triplet)}
    atomic_write_bytes(dest / RECORD, json.dumps({**record, "complete": False}, indent=1).encode())
    written = skipped = 0
    for i in tqdm(range(len(dataset)), unit="sample", disable=not progress, file=sys.stderr):
        key, views = dataset.key(i), triplet_views(dataset.views(i), triplet)
        if (dest / "triplets" / key / "calib.json").is_file():  # written last: the sample is complete
            skipped += 1
            continue
        fields = [f for view in views for f in (view.image, view.covered, view.disparity) if f is not None]
        files = triplet_files(key, dataset.read_members(i, list(dict.fromkeys(fields))), views)
        for path, data in files.items():
            atomic_write_bytes(dest / path, data)
        written += 1
    summary = {**record, "complete": True, "written": written, "skipped": skipped, "invalid_pixels": 0, "notes": []}
    atomic_write_bytes(dest / RECORD, json.dumps(summary, indent=1).encode())
    return {**summary, "dest": str(dest)}
