"""What an output folder holds, in numbers and one figure: `mfsgen stats OUT`.

Counts per dataset and status and failures by reason come from the index; so do the per-sample
quantiles and histograms of the scale, the largest and mean disparity and the hole and flying
fractions. The share of pixels whose disparity exceeds a stereo network's range (192 px for most
cost-volume networks) is exact: it reads every disparity member (``pixels=False`` skips that and
reports only the share of samples whose largest disparity exceeds it, from the index).
"""

from __future__ import annotations

import io
import re
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mfsgen.common import storage
from mfsgen.common.confined import check_inside
from mfsgen.common.failures import UsageError
from mfsgen.common.progress import progress_bar
from mfsgen.common.settings import did_you_mean
from mfsgen.common.storage import Storage
from mfsgen.loaders.reader import StereoDataset, open_dataset
from mfsgen.shards.index import ok_count, read_parquet
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import VIEW_MEMBERS, VIEW_STAT_COLUMNS, view_stat_column
from mfsgen.shards.records import first_gap

QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)
# index column -> label (unit)
COLUMNS = {
    "scale": "scale s (px)",
    "disp_max": "largest disparity (px)",
    "disp_mean": "mean disparity (px)",
    "hole_fraction": "hole fraction",
    "flying_fraction": "flying-pixel fraction",
    # with depth.flip_consistency, and after `mfsgen curate` (null columns are left out)
    "conf_mean": "mean confidence",
    "conf_p10": "confidence, 10th percentile",
    "curate_bad2": "curation bad-2 (%)",
    "curate_epe": "curation EPE (px)",
}
# `--keep` rules: COLUMN OP VALUE, e.g. curate_bad2<=60 (what open_dataset's `where` would keep)
# (VALUE a decimal number as float() reads it: `.`, `e` or `1e5e5` are no rule, not a ValueError)
KEEP_RULE = re.compile(r"\s*([a-z_0-9]+)\s*(<=|>=|<|>|==)\s*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?)\s*")
KEEP_OPERATORS: dict[str, Callable[[np.ndarray, float], np.ndarray]] = {
    "<=": np.less_equal,
    "<": np.less,
    ">=": np.greater_equal,
    ">": np.greater,
    "==": np.equal,
}
# a many-view sample's hole fraction of each extra view (synthesis.views), keyed by its baseline:
# merged runs may hold one baseline in other slots (view{k}_hole_fraction)
VIEW_HOLES = "hole_fraction_view"
HISTOGRAM_BINS = 40
PIXEL_BIN_PX = 4.0
# Where the per-pixel histogram ends at most (4096 bins): a display range, not a disparity bound
# (more lands in the top bin, as anything above the range does). Its top comes from the index's
# disp_max, which is data: an edited 3e8 made 75 million bins (9 GB) and as many bars to draw.
PIXEL_HISTOGRAM_MAX_PX = 16384.0


def column_label(name: str) -> str:
    """The label (unit) of a summarised column: `COLUMNS`', or an extra view's hole fraction."""
    return f"hole fraction, view {name[len(VIEW_HOLES) :]}" if name.startswith(VIEW_HOLES) else COLUMNS[name]


def _view_holes(row: Mapping[str, Any]) -> dict[str, float]:
    """An index row's extra views' hole fractions under `VIEW_HOLES` + baseline (none for one view)."""
    holes = {}
    for slot in VIEW_MEMBERS:
        baseline = row.get(view_stat_column(slot, "baseline"))
        if baseline is not None and np.isfinite(baseline):
            holes[f"{VIEW_HOLES}{baseline:g}"] = row[view_stat_column(slot, "hole_fraction")]
    return holes


def _column_summaries(ok: Sequence[Mapping[str, Any]], root: str) -> dict[str, Any]:
    """Per column of `COLUMNS`, then per extra view's hole fraction by baseline, with a finite
    value in some ok row: its `QUANTILES` and histogram."""
    columns: dict[str, Any] = {}
    views = sorted({name for r in ok for name in r if name.startswith(VIEW_HOLES)}, key=lambda n: float(n[len(VIEW_HOLES) :]))
    for name in [*COLUMNS, *views]:
        values = np.array([r[name] for r in ok if r.get(name) is not None], dtype=np.float64)
        values = values[np.isfinite(values)]
        if values.size == 0:
            continue
        try:
            counts, edges = np.histogram(values, bins=HISTOGRAM_BINS)
        except ValueError:  # a value so large that bins around it have no width (an edited 1e30 alone)
            raise ValueError(
                f"index column {name} holds {values.max():g}, which no sample of mfsgen's has: "
                f"`mfsgen verify {root}` names the rows"
            ) from None
        columns[name] = {
            "quantiles": [float(q) for q in np.quantile(values, QUANTILES)],
            "histogram": {"counts": counts.tolist(), "edges": edges.tolist()},
        }
    return columns


# The index columns counted besides the statistics (`first_gap` checks each row has what a run writes).
_ROW_COLUMNS = ("key", "status", "dataset", "shard", "error_code", "error", "disp_max")


def compute_stats(
    out_dir: str | Path,
    *,
    max_disparity: float = 192.0,
    pixels: bool = True,
    on_progress: Callable[[int], None] | None = None,
    keep: Sequence[str] = (),
    storage_options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Statistics of an output folder, a local path or a URL, as a JSON-able dict (see
    `format_stats` for its parts).

    max_disparity: a network's largest disparity (px). pixels: read every ``disp.exr`` for the
    exact share of pixels above it and a per-pixel disparity histogram. on_progress(n): called as
    n more samples are read. keep: rules ``COLUMN OP VALUE`` (``curate_bad2<=60``): how many ok
    samples each keeps, as ``open_dataset(OUT, where=pc.field(COLUMN) OP VALUE)`` would.
    storage_options: fsspec options for a URL (as `open_dataset`'s).
    """
    root = str(out_dir) if storage.is_local(out_dir) else storage.absolute(out_dir)
    store = Storage.of([(root, storage_options)])
    layout = OutputLayout(root, store)
    path = layout.index
    if not store.exists(path):  # a FIFO or a folder there is refused by read_parquet, by name
        raise FileNotFoundError(layout.missing_index())
    # Read as written (no fixed schema): older outputs lack newer columns such as error_code,
    # whose rows then count by their error text.
    index = read_parquet(path, store=store)
    # only the columns counted: rows of every column took 8 s and 5 GB for 600,000 samples
    asked = {*_ROW_COLUMNS, *COLUMNS, *VIEW_STAT_COLUMNS, *_rule_columns(keep)}
    rows = index.select([name for name in index.column_names if name in asked]).to_pylist()
    gap = first_gap(rows)
    if gap is not None:  # counted by dataset and reason below
        raise ValueError(f"{path}: {gap}: run `mfsgen verify {root}`")
    ok = [{**r, **_view_holes(r)} for r in rows if r["status"] == "ok"]
    datasets: dict[str, Counter[str]] = {}
    for row in rows:
        datasets.setdefault(row["dataset"], Counter())[row["status"]] += 1
    failures = Counter(r.get("error_code") or r["error"] or "(no reason)" for r in rows if r["status"] != "ok")
    above_samples = sum(1 for r in ok if r.get("disp_max") is not None and r["disp_max"] > max_disparity)
    stats: dict[str, Any] = {
        "output": str(root),
        "rows": len(rows),
        "ok": len(ok),
        "failed": len(rows) - len(ok),
        "datasets": {name: dict(sorted(c.items())) for name, c in sorted(datasets.items())},
        "failures_by_code": dict(failures.most_common()),
        "columns": _column_summaries(ok, root),
        "max_disparity": max_disparity,
        "samples_above_max_disparity": above_samples,
        "kept": {rule: kept_by(rule, ok, columns=index.column_names) for rule in keep},
        # the ok samples a rule's column has no value for: all of them before `mfsgen curate` scored any
        "unvalued": {rule: sum(r[_rule_column(rule)] is None for r in ok) for rule in keep},
    }
    if pixels and ok:
        stats["pixels"] = _pixel_stats(open_dataset(root, storage_options=storage_options), ok, max_disparity, on_progress)
    return stats


def _rule_column(rule: str) -> str:
    """The column of a `--keep` rule that parses (`kept_by` checked it)."""
    return KEEP_RULE.fullmatch(rule).group(1)  # type: ignore[union-attr]


def _rule_columns(keep: Sequence[str]) -> set[str]:
    """The columns the `--keep` rules that parse name (`kept_by` reports those that do not)."""
    return {match.group(1) for match in map(KEEP_RULE.fullmatch, keep) if match is not None}


def _near_columns(column: str, columns: Sequence[str]) -> str:
    """The end of the message for a column the index lacks: the closest name, else the columns
    holding its stem (``holes``: hole_fraction, ...), else ""."""
    stem = column.lower().rstrip("s")
    holding = [name for name in columns if stem and stem in name.lower()]
    return did_you_mean(column, columns) or (f"; columns with {stem!r}: {', '.join(holding[:4])}" if holding else "")


def kept_by(rule: str, ok: Sequence[Mapping[str, Any]], *, columns: Sequence[str] = ()) -> int:
    """How many of the ok rows ``rule`` (``COLUMN OP VALUE``) keeps; a null value is not kept
    (as in a pyarrow filter). UsageError for a rule that does not parse or names no column of
    ``columns`` (the index's) or the rows: checked also when no row is ok, so a misspelt rule
    tried on a failed trial run is not "keeps 0 of 0"."""
    match = KEEP_RULE.fullmatch(rule)
    if match is None:
        raise UsageError(
            f"--keep {rule!r} is not COLUMN OP VALUE with OP one of {', '.join(KEEP_OPERATORS)}, e.g. curate_bad2<=60"
        )
    column, operator, value = match.groups()
    known = [*columns, *(ok[0] if ok else ())]
    if column not in known:
        raise UsageError(f"--keep {rule!r}: the index has no column {column!r}{_near_columns(column, known)}")
    text = next((r[column] for r in ok if isinstance(r[column], str)), None)
    if text is not None:  # float() of it is no comparison open_dataset's `where` would make
        raise UsageError(f"--keep {rule!r}: column {column!r} holds text ({text!r}), not numbers: name a numeric column")
    values = np.array([np.nan if r[column] is None else r[column] for r in ok], dtype=np.float64)
    return int(np.count_nonzero(KEEP_OPERATORS[operator](values, float(value))))


def _pixel_stats(
    dataset: StereoDataset, ok: list[dict[str, Any]], max_disparity: float, on_progress: Callable[[int], None] | None
) -> dict[str, Any]:
    top = min(max(max_disparity, max((r["disp_max"] or 0.0) for r in ok)) * 1.05, PIXEL_HISTOGRAM_MAX_PX)
    edges = np.arange(0.0, top + PIXEL_BIN_PX, PIXEL_BIN_PX)
    counts = np.zeros(len(edges) - 1, dtype=np.int64)
    total = above = invalid = 0
    for sample in dataset.iter_samples(range(len(dataset)), ("disp.exr",)):
        disparity = sample["disparity"]
        finite = disparity[np.isfinite(disparity)]
        invalid += disparity.size - finite.size  # ground-truth maps have holes
        total += finite.size
        above += int(np.count_nonzero(finite > max_disparity))
        counts += np.histogram(np.clip(finite, edges[0], edges[-1]), bins=edges)[0]
        if on_progress is not None:
            on_progress(1)
    return {
        "total": total,
        "above_max_disparity": above,
        "fraction_above": above / total if total else 0.0,
        "invalid": invalid,
        "histogram": {"counts": counts.tolist(), "edges": edges.tolist()},
    }


def stats_lines(
    out_dir: str | Path,
    output: Path | None = None,
    *,
    progress: bool = True,
    storage_options: Mapping[str, Any] | None = None,
    **options: Any,
) -> Iterator[str]:
    """``mfsgen stats``: `compute_stats` of ``out_dir`` (``options``: its keywords; a progress bar
    over the pixels read when ``progress``) as `format_stats`' text, then the `plot_stats` figure
    written to ``output`` (default ``OUT_DIR/stats.png``, into a URL too) and a line naming it.
    The figure's name and place (a local one) are checked before any work
    (`OutputLayout.figure_problem`, `confined.check_inside`). Raises
    OSError / ValueError."""
    layout = OutputLayout(str(out_dir), Storage.of([(str(out_dir), storage_options)]))
    figure = str(output) if output is not None else layout.stats_figure
    # the default figure lies in OUT: a link planted at its name is refused as one at --output is
    local = output if output is not None else storage.local_path(figure) if layout.is_local else None
    if local is not None and (problem := layout.figure_problem(local, layout.stats_figure)) is not None:
        raise UsageError(f"mfsgen stats --output {figure}: {problem}")  # a name given wrongly
    try:
        if local is not None:
            check_inside(local.parent, [local.name], "mfsgen stats" + (" --output" if output is not None else ""))
    except (OSError, ValueError) as error:
        raise _unwritable(figure, error) from error
    total = ok_count(str(out_dir), storage_options) or 0
    with progress_bar(total, enabled=progress and options.get("pixels", True), unit="samples") as bar:
        result = compute_stats(out_dir, on_progress=bar.update, storage_options=storage_options, **options)
    yield format_stats(result)
    try:
        layout.storage.put_bytes(figure, plot_stats(result))
    except OSError as error:  # a read-only output folder, say
        raise _unwritable(figure, error) from error
    yield f"figure: {figure}"


def _unwritable(figure: str, error: OSError | ValueError) -> OSError:
    return OSError(f"cannot write the figure {figure}: {getattr(error, 'strerror', None) or error}; choose another with -o")


def format_stats(stats: dict[str, Any]) -> str:
    """The statistics as text for a terminal (lines, without a last newline)."""
    lines = [f"{stats['output']}: {stats['rows']} rows, {stats['ok']} ok, {stats['failed']} failed"]
    lines.append("samples per dataset:")
    width = max([len(name) for name in stats["datasets"]] + [7])
    for name, counts in stats["datasets"].items():
        lines.append(f"  {name:<{width}}  " + "  ".join(f"{status} {n}" for status, n in counts.items()))
    if stats["failures_by_code"]:
        lines.append("failures by reason:")
        lines += [f"  {n:6d} × {reason}" for reason, n in stats["failures_by_code"].items()]
    if stats["columns"]:
        header = "".join(f"{'p' + str(round(q * 100)) if 0 < q < 1 else ('min' if q == 0 else 'max'):>9}" for q in QUANTILES)
        lines.append(f"{'per sample (' + str(stats['ok']) + ' ok):':<32}{header}")
        for name, column in stats["columns"].items():
            values = "".join(f"{_short(v):>9}" for v in column["quantiles"])
            lines.append(f"  {column_label(name):<30}{values}")
    limit = stats["max_disparity"]
    lines.append(f"samples whose largest disparity exceeds {limit:g} px: {stats['samples_above_max_disparity']} of {stats['ok']}")
    for rule, count in stats.get("kept", {}).items():
        unvalued, column = stats.get("unvalued", {}).get(rule, 0), _rule_column(rule)
        scored = "; `mfsgen curate` scores them, docs/curation.md" if column.startswith("curate_") else ""
        missing = f" ({unvalued} have no {column}, never kept{scored})" if unvalued else ""
        lines.append(f"filter {rule} keeps {count} of {stats['ok']} ok samples{missing}")
    if "pixels" in stats:
        pixel = stats["pixels"]
        lines.append(
            f"pixels above {limit:g} px: {pixel['above_max_disparity']:,} of {pixel['total']:,} "
            f"({100 * pixel['fraction_above']:.3f} %)"
            + (f"; {pixel['invalid']:,} pixels without a disparity" if pixel["invalid"] else "")
        )
    return "\n".join(lines)


def _short(value: float) -> str:
    return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"


def _literal(text: str) -> str:
    """``text`` as matplotlib draws it verbatim: a pair of ``$`` in a dataset's or the output
    folder's name (``cost_$5_$``) is mathtext to it, which failed to parse and took the figure."""
    return text.replace("$", r"\$")


def _counts_panel(ax: Any, stats: dict[str, Any]) -> None:
    names = list(stats["datasets"])
    ok = [stats["datasets"][n].get("ok", 0) for n in names]
    failed = [sum(v for k, v in stats["datasets"][n].items() if k != "ok") for n in names]
    labels = [_literal(name) for name in names]
    ax.barh(labels, ok, color="tab:green", label="ok")
    ax.barh(labels, failed, left=ok, color="tab:red", label="failed")
    ax.set_title(f"samples per dataset ({stats['ok']} ok, {stats['failed']} failed)")
    ax.set_xlabel("samples")
    ax.legend(loc="lower right")


def _failures_panel(ax: Any, stats: dict[str, Any]) -> None:
    reasons = list(stats["failures_by_code"])[:12][::-1]
    if reasons:
        ax.barh([_literal(r) for r in reasons], [stats["failures_by_code"][r] for r in reasons], color="tab:red")
        ax.tick_params(axis="y", labelsize=8)
    else:
        ax.text(0.5, 0.5, "no failures", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
    ax.set_title("failures by reason")
    ax.set_xlabel("samples")


def _pixels_panel(ax: Any, stats: dict[str, Any]) -> None:
    pixel = stats["pixels"]
    edges = np.array(pixel["histogram"]["edges"])
    counts = np.array(pixel["histogram"]["counts"], dtype=np.float64)
    ax.bar(edges[:-1], counts / max(counts.sum(), 1), width=np.diff(edges), align="edge", color="tab:blue")
    ax.axvline(stats["max_disparity"], color="tab:red", linestyle="--")
    ax.set_title(f"disparity of all pixels: {100 * pixel['fraction_above']:.2f} % above {stats['max_disparity']:g} px")
    ax.set_xlabel("disparity (px)")
    ax.set_ylabel("share of pixels (log)")
    ax.set_yscale("log")  # the tail above the network's range is what matters


def _column_panel(ax: Any, stats: dict[str, Any], panel: str) -> None:
    histogram = stats["columns"][panel]["histogram"]
    edges = np.array(histogram["edges"])
    ax.bar(edges[:-1], histogram["counts"], width=np.diff(edges), align="edge", color="tab:gray")
    median = stats["columns"][panel]["quantiles"][QUANTILES.index(0.5)]
    ax.axvline(median, color="black", linestyle=":", label=f"median {_short(median)}")
    if panel == "disp_max":
        ax.axvline(stats["max_disparity"], color="tab:red", linestyle="--", label=f"{stats['max_disparity']:g} px")
    ax.set_title(f"per sample: {column_label(panel)}")
    ax.set_xlabel(column_label(panel))
    ax.set_ylabel("samples")
    ax.legend()


def plot_stats(stats: dict[str, Any]) -> bytes:
    """One PNG figure of the statistics: counts, failures, and the histograms."""
    import matplotlib

    matplotlib.use("Agg")  # no display; must precede pyplot
    import matplotlib.pyplot as plt

    panels = ["counts", "failures", *stats["columns"], *(["pixels"] if "pixels" in stats else [])]
    columns = 3
    rows = -(-len(panels) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(5.2 * columns, 3.6 * rows), squeeze=False)
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    drawers = {"counts": _counts_panel, "failures": _failures_panel, "pixels": _pixels_panel}
    for ax, panel in zip(axes.flat, panels, strict=False):
        if panel in drawers:
            drawers[panel](ax, stats)
        else:
            _column_panel(ax, stats, panel)
    figure.suptitle(f"mfsgen stats: {_literal(stats['output'])}")
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90)
    plt.close(figure)
    return buffer.getvalue()
