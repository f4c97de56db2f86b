"""Contact sheets of samples, for looking at what a run produced before training on it.

Drawn with OpenCV alone (titles with `cv2.putText`, the colour bar from the same colour map as the
disparity column), so previews need no plotting library.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mfsgen.common import storage
from mfsgen.common.atomic import atomic_write_bytes
from mfsgen.common.codecs import encode_png
from mfsgen.common.confined import check_inside
from mfsgen.common.failures import UsageError
from mfsgen.loaders.reader import StereoDataset, open_dataset
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import SOURCE_BASELINE, member
from mfsgen.synthesis.views import RIGHT_BASELINE

COLUMNS = ("left", "right", "disparity", "coverage (black = filled)")
HEADER_HEIGHT = 28
FOOTER_HEIGHT = 46
LABEL_HEIGHT = 20  # the strip above each row that names its sample
_BAR_HEIGHT = 14
_BACKGROUND = (32, 32, 32)
_TEXT = (235, 235, 235)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def colourise_disparity(disparity: np.ndarray, max_disparity: float | None = None) -> np.ndarray:
    """Disparity as a colour image (magma: dark = far, bright = near).

    disparity: (H, W) float32, pixels. max_disparity: the value mapped to the brightest colour
    (default: the map's maximum). Returns (H, W, 3) uint8 RGB.
    """
    top = float(max_disparity if max_disparity is not None else max(float(disparity.max()), 1e-6))
    levels = np.clip(disparity / top * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return cv2.cvtColor(cv2.applyColorMap(levels, cv2.COLORMAP_MAGMA), cv2.COLOR_BGR2RGB)


def _text(image: np.ndarray, text: str, centre_x: int, baseline: int, scale: float = 0.5) -> None:
    """Draw `text` centred on `centre_x` (clamped inside the image) in place."""
    (width, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
    x = int(np.clip(centre_x - width // 2, 2, max(image.shape[1] - width - 2, 2)))
    cv2.putText(image, text, (x, baseline), _FONT, scale, _TEXT, 1, cv2.LINE_AA)


def colour_bar(width: int, max_disparity: float) -> np.ndarray:
    """(FOOTER_HEIGHT, width, 3) uint8: the disparity colour map from 0 to `max_disparity` px with
    tick labels at 0, half and the maximum."""
    footer = np.full((FOOTER_HEIGHT, width, 3), _BACKGROUND, np.uint8)
    ramp = np.linspace(0, max_disparity, width, dtype=np.float32)[None, :]
    footer[6 : 6 + _BAR_HEIGHT] = colourise_disparity(np.repeat(ramp, _BAR_HEIGHT, 0), max_disparity)
    for fraction in (0.0, 0.5, 1.0):
        x = round(fraction * (width - 1))
        footer[6 + _BAR_HEIGHT : 10 + _BAR_HEIGHT, max(x - 1, 0) : x + 1] = _TEXT
        label = f"{fraction * max_disparity:.0f}" + (" px" if fraction == 1.0 else "")
        _text(footer, label, x, FOOTER_HEIGHT - 8, 0.45)
    return footer


def row_label(row: Mapping[str, Any]) -> str:
    """What names a sample on a contact sheet, from its index row: key, source, drawn scale, fill."""
    scale = "" if row.get("scale") is None else f"  scale {row['scale']:.1f} px"
    return f"{row['key']}  {row['source']}{scale}  fill {row.get('fill') or '-'}"


def _labelled(row: np.ndarray, label: str) -> np.ndarray:
    strip = np.full((LABEL_HEIGHT, row.shape[1], 3), _BACKGROUND, np.uint8)
    cv2.putText(strip, label, (4, LABEL_HEIGHT - 6), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)
    return np.vstack([strip, row])


def _title(baseline: float) -> str:
    """A view column's title: the left and right views by name, the others by baseline."""
    return {SOURCE_BASELINE: "left", RIGHT_BASELINE: "right"}.get(baseline, f"view {baseline:g}")


def contact_sheet(
    samples: Sequence[Mapping[str, np.ndarray]],
    width: int = 1200,
    max_disparity: float | None = None,
    labels: Sequence[str] | None = None,
    views: Sequence[Mapping[float, np.ndarray]] | None = None,
) -> np.ndarray:
    """One row per sample: left | right | disparity | coverage (white = warped, black = filled),
    under a title row and over a colour bar for the disparity column.

    samples: dicts with ``left``, ``right`` (H, W, 3) uint8, ``disparity`` (H, W) float32 pixels and
    ``covered`` (H, W) bool, as `mfsgen.open_dataset` returns them. width: of the sheet, pixels.
    max_disparity: the brightest colour, px (default: the largest disparity of all samples), the
    same for every row so that rows compare. labels: one per sample (`row_label`), written in a
    strip of LABEL_HEIGHT px above its row. views: one per sample, its extra views' images
    ((H, W, 3) uint8) by baseline (``synthesis.views``): every baseline of the sheet is a column
    beside left and right, in ascending order (a sample without that view leaves its cell empty).
    Returns (28 + N·(h [+ 20]) + 46, width, 3) uint8 RGB.
    """
    if labels is not None and len(labels) != len(samples):
        raise ValueError(f"{len(labels)} labels for {len(samples)} samples")
    if views is not None and len(views) != len(samples):
        raise ValueError(f"{len(views)} sets of extra views for {len(samples)} samples")
    if not samples:
        raise ValueError("a contact sheet needs at least one sample")
    extras = views or [{}] * len(samples)
    images = [{SOURCE_BASELINE: s["left"], RIGHT_BASELINE: s["right"], **extra} for s, extra in zip(samples, extras, strict=True)]
    baselines = sorted({b for sample_images in images for b in sample_images})
    top = max_disparity or max(max(float(np.nanmax(s["disparity"])) for s in samples), 1e-6)
    rows = []
    for sample, sample_images in zip(samples, images, strict=True):
        empty = np.full_like(sample["left"], _BACKGROUND)
        covered = np.repeat(sample["covered"].astype(np.uint8)[..., None] * 255, 3, axis=2)
        disparity = colourise_disparity(sample["disparity"], top)
        row = np.hstack([*(sample_images.get(b, empty) for b in baselines), disparity, covered])
        height = max(1, round(row.shape[0] * width / row.shape[1]))
        rows.append(cv2.resize(row, (width, height), interpolation=cv2.INTER_AREA))
        if labels is not None:
            rows[-1] = _labelled(rows[-1], labels[len(rows) - 1])
    titles = [*map(_title, baselines), *COLUMNS[2:]]
    column = width / len(titles)
    header = np.full((HEADER_HEIGHT, width, 3), _BACKGROUND, np.uint8)
    for n, title in enumerate(titles):
        _text(header, title, int((n + 0.5) * column), HEADER_HEIGHT - 9)
    footer = np.full((FOOTER_HEIGHT, width, 3), _BACKGROUND, np.uint8)
    start, end = round(len(baselines) * column), round((len(baselines) + 1) * column)
    footer[:, start:end] = colour_bar(end - start, top)
    return np.vstack([header, *rows, footer])


def extra_views(dataset: StereoDataset, i: int, sample: Mapping[str, Any]) -> dict[float, np.ndarray]:
    """Sample i's extra views (``synthesis.views``) in ``sample`` (``dataset[i]``), by baseline."""
    standard = {"left.png", "right.png"}
    return {view.baseline: sample[member(view.image).key] for view in dataset.views(i) if view.image not in standard}


def preview_path(out_dir: str | Path, output: Path | None) -> Path:
    """Where ``mfsgen preview`` draws its sheet: ``output``, or by default the folder's own
    ``OUT/preview.png`` (what `mfsgen verify` takes for mfsgen's); a UsageError for a folder at a
    URL without ``output`` (the sheet is written on this machine)."""
    if output is not None:
        return output
    layout = OutputLayout(str(out_dir))
    if not layout.is_local:
        raise UsageError(f"{out_dir} is not on this machine: name the sheet's file with --output FILE.png")
    return storage.local_path(layout.preview_figure)


def write_preview(
    out_dir: str | Path, output: Path, count: int, seed: int = 0, storage_options: Mapping[str, Any] | None = None
) -> int:
    """Draw ``count`` random successful samples (``seed`` picks them; every sample when the run has
    fewer) of the finished run ``out_dir`` (a folder or a URL, read with ``storage_options``) into
    the PNG ``output`` (`preview_path`); returns how many it drew. Raises ValueError / OSError naming the problem
    (no successful sample, one that does not read; ``output`` not named .png or inside ``out_dir``
    (`OutputLayout.figure_problem`), a link or a FIFO (`confined.check_inside`), refused before any work)."""
    layout = OutputLayout(str(out_dir))
    problem = layout.figure_problem(output, layout.preview_figure, "the sheet")
    if problem is not None:
        raise UsageError(f"mfsgen preview --output {output}: {problem}")
    check_inside(output.parent, [output.name], "mfsgen preview --output")
    dataset = open_dataset(out_dir, storage_options=storage_options)
    if len(dataset) == 0:
        raise ValueError(f"{out_dir} has no successful samples to show")
    count = min(count, len(dataset))
    chosen = np.random.default_rng(seed).choice(len(dataset), size=count, replace=False)
    try:
        # each with the members it stores: a sample's extra views may be its own (folders of
        # several pipelines read as one), not among the fields every sample has
        samples = [dataset.read(int(i), dataset.own_fields(int(i))) for i in sorted(chosen)]
        views = [extra_views(dataset, int(i), sample) for i, sample in zip(sorted(chosen), samples, strict=True)]
    except (OSError, ValueError) as error:  # SampleReadError names the sample, member and tar
        raise ValueError(f"{error} (`mfsgen verify {out_dir}` checks every sample)") from error
    labels = [row_label(dataset.row(int(i))) for i in sorted(chosen)]
    atomic_write_bytes(output, encode_png(contact_sheet(samples, labels=labels, views=views), 6, "opencv"))
    return count
