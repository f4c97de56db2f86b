"""The dataset card (``OUT/README.md``) and the ``wids`` shard index of an output folder.

The card's YAML front matter is Hugging Face's: ``configs`` points the ``webdataset`` builder at
the tars, so ``datasets.load_dataset(OUT)`` (and a Hub repository holding the folder) reads exactly
the successful samples with their images, not the parquet files beside them. Its text states how
the data was made (pipeline, settings, counts, sources, depth model and licences) and how to load
it. ``OUT/shards/wids.json`` lists the tars with their sample counts, the format of webdataset's
``wids.ShardListDataset``.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import yaml

from mfsgen import __version__
from mfsgen.common import storage
from mfsgen.common.storage import DEFAULT, RECORD_LIMIT, Storage
from mfsgen.common.yamlio import load_yaml
from mfsgen.depth.builtin import BUILTIN
from mfsgen.depth.settings import PRECOMPUTED
from mfsgen.depth.zoo import INPAINT_ZOO, ZOO
from mfsgen.shards.index import STATUS_OK, read_parquet
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import FIELDS, SOURCE_BASELINE, VIEW_MEMBERS, VIEW_STATS, view_stat_column
from mfsgen.synthesis.views import RIGHT_BASELINE, extra_baselines

# Terms of the source collections the recipes list (mfsgen/sources/recipes.py), and whether they
# forbid commercial use; a sample derives from its source image, so those terms apply to it.
SOURCE_TERMS: dict[str, tuple[str, bool]] = {
    "coco2017": ("images from Flickr, each under its own licence (listed in COCO's annotation files)", False),
    "mapillary_vistas": ("CC BY-NC-SA 4.0 (research edition)", True),
    "kitti_raw_left": ("CC BY-NC-SA 3.0", True),
}


def _size_category(n: int) -> str:
    for bound, label in ((1_000, "n<1K"), (10_000, "1K<n<10K"), (100_000, "10K<n<100K"), (1_000_000, "100K<n<1M")):
        if n < bound:
            return label
    return "1M<n<10M"


# What the card and the wids index read of index.parquet: these columns alone, read once (its
# every column, read three times, took seconds for 600,000 samples at the end of each run).
_CARD_COLUMNS = ["status", "tar", "dataset", "model", "model_sha256"]


def _index_rows(out: str, store: Storage) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = read_parquet(OutputLayout(out, store).index, columns=_CARD_COLUMNS, store=store).to_pylist()
    return rows


def _tar_counts(out: str, rows: list[dict[str, Any]], store: Storage) -> dict[str, int]:
    """Successful samples per tar of ``rows`` (index rows), for every tar of the folder."""
    layout = OutputLayout(out, store)
    ok = Counter(row["tar"] for row in rows if row["status"] == STATUS_OK)
    tars = [layout.relative(path) for path in store.glob(layout.shards, "*.tar")]
    return {tar: ok.get(tar, 0) for tar in tars}


def shard_counts(out_dir: str | Path, *, store: Storage = DEFAULT) -> dict[str, int]:
    """Successful samples per tar (paths relative to `out_dir`), for every tar of the folder."""
    return _tar_counts(str(out_dir), _index_rows(str(out_dir), store), store)


def write_wids_index(out_dir: str | Path, name: str, *, store: Storage = DEFAULT) -> str:
    """Write ``OUT/shards/wids.json``: the non-empty tars, their sample counts and sizes.

    ``wids.ShardListDataset(str(OUT / "shards/wids.json"))`` resolves the tar names relative to
    the JSON's folder. Empty tars (every input of the shard failed) are left out.
    """
    return _write_wids(str(out_dir), name, shard_counts(out_dir, store=store), store)


def _write_wids(out: str, name: str, counts: Mapping[str, int], store: Storage) -> str:
    """`write_wids_index` for the folder's tar counts (`shard_counts`)."""
    shardlist = [
        {"url": PurePosixPath(tar).name, "nsamples": count, "filesize": store.size(storage.join(out, *tar.split("/")))}
        for tar, count in counts.items()
        if count
    ]
    index = {"__kind__": "wids-shard-index-v1", "wids_version": 1, "name": name, "shardlist": shardlist}
    path = OutputLayout(out).shard_list
    store.put_bytes(path, json.dumps(index, indent=1).encode())
    return path


def _entry(zoo_entry: Any) -> dict[str, Any] | None:
    if zoo_entry is None:
        return None
    return asdict(zoo_entry) if is_dataclass(zoo_entry) and not isinstance(zoo_entry, type) else dict(zoo_entry)


def _front_matter(name: str, ok: int, data_files: str | list[str], non_commercial: bool) -> str:
    meta = {
        "pretty_name": f"mfsgen {name}",
        "license": "other",
        "task_categories": ["depth-estimation"],
        "tags": ["stereo", "disparity", "synthetic", "webdataset", "mfsgen"] + (["non-commercial"] if non_commercial else []),
        "size_categories": [_size_category(ok)],
        "configs": [{"config_name": "default", "data_files": [{"split": "train", "path": data_files}]}],
    }
    return "---\n" + yaml.safe_dump(meta, sort_keys=False) + "---\n"


def _model_section(models: list[tuple[str, str]], entry: dict[str, Any] | None, configured: str | None) -> tuple[list[str], bool]:
    """Lines about the depth model(s), and whether a licence forbids commercial use. models: the
    rows' (model, SHA-256); configured: the manifest's depth.model (None: the pipeline has no depth)."""
    lines = ["## Depth model", ""]
    non_commercial = bool(entry and entry.get("non_commercial"))
    if entry is not None and entry["name"] not in {model for model, _ in models}:
        models = [*models, (entry["name"], "")]  # no sample made with it (yet): its licence still applies
    if not models and configured:
        models = [(configured, "")]  # no sample made (yet): the run's depth is still its model
    if not models:
        lines.append("- none: the synthesis method uses no depth (e.g. `affine`).")
    for model, sha256 in models:
        digest = f" (SHA-256 `{sha256}`)" if sha256 else ""
        if entry is not None and entry.get("name") == model:
            lines.append(
                f"- `{model}`{digest}: {entry.get('description', '')}. Licence of the weights: "
                f"**{entry['licence']}**{' (non-commercial use only)' if entry.get('non_commercial') else ''}; "
                f"{entry.get('homepage', '')}"
            )
        elif model == BUILTIN:
            lines.append(
                f"- `builtin`{digest}: mfsgen's weight-free heuristic (MIT, part of mfsgen). It is no "
                "depth network: this data suits demos and tests, not training."
            )
        elif model == PRECOMPUTED:
            lines.append("- `precomputed`: depth maps supplied with the inputs; their licence is that of whoever made them.")
        else:
            lines.append(
                f"- `{model}`{digest}: a user-supplied model; its licence is not known to mfsgen: "
                "check it before sharing this data."
            )
    return lines + [""], non_commercial


def _inpaint_section(summary: Mapping[str, Any]) -> list[str]:
    """Lines about the network of a model fill (the summary's ``inpaint``), for a run that had one."""
    fill = summary.get("inpaint")
    if not fill:
        return []
    digest, entry = f" (SHA-256 `{fill['model_sha256']}`)", INPAINT_ZOO.get(fill["model"])
    if entry is not None:
        line = f"- `{entry.name}`{digest}: {entry.description}. Licence of the weights: **{entry.licence}**; {entry.homepage}"
    else:
        line = f"- `{fill['model']}`{digest}: a user-supplied model; its licence is not known to mfsgen: check it before "
        line += "sharing this data."
    return [
        "## Inpainting model",
        "",
        "The right views' occlusion holes were filled by this network (`synthesis.fill: inpaint_model`); "
        "each sample's `json` records its digest as `inpaint_model_sha256`.",
        "",
        line,
        "",
    ]


def _views_section(manifest: Mapping[str, Any]) -> list[str]:
    """Which member holds which view, for a run with several (``synthesis.views``); else nothing."""
    baselines = (manifest.get("synthesis") or {}).get("views") or [RIGHT_BASELINE]
    if len(baselines) < 2:
        return []
    rows = [(SOURCE_BASELINE, "the source image", "`left.png`, `disp.exr`", "")]
    rows.append(
        (RIGHT_BASELINE, "the right view", "`right.png`, `mask.png`, `disp_right.exr`", "`hole_fraction`, `filled_fraction`")
    )
    for slot, baseline in enumerate(extra_baselines(baselines), 1):
        image, mask, own = (f"`{m.field}`" for m in VIEW_MEMBERS[slot])
        side = (
            "left of the source"
            if baseline < 0
            else "between the source and the right view"
            if baseline < 1
            else "beyond the right view"
        )
        columns = ", ".join(f"`{view_stat_column(slot, stat)}`" for stat in VIEW_STATS)
        rows.append((baseline, side, f"{image}, {mask}, {own}", columns))
    return [
        "## Views",
        "",
        "Every sample holds these views of one scene, all from its one disparity (mfsgen's docs/synthesis.md, "
        "'Many views'). A baseline is a multiple of the sample's drawn scale: the view at b sees the source pixel x "
        "at x - b·d(x). Each view's disparity member is its own at the unit baseline; two views i, j (b_i < b_j) "
        "form a stereo pair whose target is (b_j - b_i) times view i's.",
        "",
        "| baseline | view | members | index columns |",
        "|---|---|---|---|",
        *(f"| {baseline} | {what} | {members} | {columns} |" for baseline, what, members, columns in sorted(rows)),
        "",
    ]


def _loading_section() -> list[str]:
    return [
        "## Loading",
        "",
        "Each sample is a group of tar members sharing a key: "
        + ", ".join(f"`{field}`" for field in FIELDS)
        + ". `left.png`/`right.png` are RGB, `disp.exr` is the left view's disparity in pixels "
        "(float32 EXR, channel `Y`), `mask.png` is 255 where a right-view pixel was reached by "
        "the warp (0 = filled), `json` is the sample's provenance.",
        "",
        "```python",
        "from pathlib import Path",
        "root = Path('.').resolve()                     # this folder",
        "",
        "import mfsgen                                  # numpy samples, random access, filters",
        "ds = mfsgen.open_dataset(root)",
        "",
        "import datasets                                # Hugging Face: this card's configs",
        "from mfsgen.common.codecs import decode_exr",
        "hf = datasets.load_dataset(str(root), split='train')  # left.png, right.png, mask.png: images",
        "disparity = decode_exr(hf[0]['disp.exr'])       # EXR stays bytes",
        "",
        "import webdataset as wds",
        "from mfsgen.loaders.reader import webdataset_decoder, webdataset_fields",
        "urls = sorted(str(p) for p in root.glob('shards/*.tar'))",
        "only = webdataset_fields()                     # mfsgen's members: no other is unpickled",
        "wd = wds.WebDataset(urls, shardshuffle=False).decode(webdataset_decoder, 'rgb8', only=only)",
        "```",
        "",
        "`shards/wids.json` is the shard index of `wids.ShardListDataset`; `index.parquet` has one "
        "row per input (failures included) with byte offsets of every member. See mfsgen's "
        "docs/loader.md.",
        "",
        "On the Hugging Face Hub: upload this folder as a dataset repository (e.g. "
        "`huggingface_hub.upload_folder(repo_id=..., repo_type='dataset', folder_path='.', "
        "allow_patterns=['README.md', 'index.parquet', 'shards/*'])`); "
        "`datasets.load_dataset(repo_id)` reads it through the same `configs`.",
        "",
    ]


@dataclass(frozen=True)
class _Folder:
    """What the card says of a finished folder, read from its index."""

    name: str
    inputs: int
    ok: int
    counts: dict[str, int]
    per_dataset: Counter[str]
    terms: dict[str, tuple[str, bool]]
    models: list[tuple[str, str]]


def _read_folder(out: str, manifest: Mapping[str, Any], store: Storage) -> _Folder:
    return _folder(out, _index_rows(out, store), manifest, store)


def _recipes(manifest: Mapping[str, Any]) -> dict[str, str]:
    """The recipe of each recipe input's dataset: named after the recipe unless the manifest renames it."""
    inputs = manifest.get("inputs")
    sources = [src for src in inputs if isinstance(src, Mapping) and "recipe" in src] if isinstance(inputs, list) else []
    return {str(src.get("name") or src["recipe"]): str(src["recipe"]) for src in sources}


def _folder(out: str, rows: list[dict[str, Any]], manifest: Mapping[str, Any], store: Storage) -> _Folder:
    """What the card says of the folder whose index rows (``_CARD_COLUMNS``) are ``rows``."""
    ok_rows = [r for r in rows if r["status"] == STATUS_OK]
    per_dataset = Counter(r["dataset"] for r in ok_rows)
    recipes = _recipes(manifest)
    terms = {d: SOURCE_TERMS[recipes.get(d, d)] for d in sorted(per_dataset) if recipes.get(d, d) in SOURCE_TERMS}
    return _Folder(
        name=str(manifest.get("name", PurePosixPath(out.rstrip("/")).name)),
        inputs=len(rows),
        ok=len(ok_rows),
        counts=_tar_counts(out, rows, store),
        per_dataset=per_dataset,
        terms=terms,
        models=sorted({(r["model"], r["model_sha256"] or "") for r in ok_rows if r["model"]}),  # none: a method without depth
    )


def _counts_section(folder: _Folder, summary: Mapping[str, Any]) -> list[str]:
    lines = [
        "## Counts",
        "",
        "| inputs | samples | failed | tars |",
        "|---|---|---|---|",
        f"| {folder.inputs} | {folder.ok} | {folder.inputs - folder.ok} | {len(folder.counts)} |",
        "",
    ]
    failures = summary.get("failures_by_stage") or {}
    if failures:
        lines += ["Failures by stage: " + ", ".join(f"{stage} {n}" for stage, n in failures.items()) + ".", ""]
    paper = {k: v.get("paper_count") for k, v in (summary.get("datasets") or {}).items()}
    lines += ["## Source images", "", "| dataset | samples | images in the paper's collection |", "|---|---|---|"]
    for dataset in sorted(set(folder.per_dataset) | set(paper)):
        lines.append(f"| {dataset} | {folder.per_dataset.get(dataset, 0)} | {paper.get(dataset) or ''} |")
    lines += [""]
    lines += [f"- {d}: {text}{' (non-commercial)' if nc else ''}" for d, (text, nc) in folder.terms.items()]
    return [
        *lines,
        "- Each sample derives from its source image, whose licence applies to it; for sources "
        "without terms here, see their own.",
        "",
    ]


def _settings_section(manifest: Mapping[str, Any]) -> list[str]:
    return [
        "## Pipeline and settings",
        "",
        "The resolved manifest of the run (every default filled in); each sample's `json` also "
        "records its own seed, scale and settings.",
        "",
        "```yaml",
        yaml.safe_dump(dict(manifest), sort_keys=False).rstrip(),
        "```",
        "",
    ]


def _data_files(counts: Mapping[str, int]) -> str | list[str]:
    """The card's tars: HF infers the schema from the first tar's samples, so an empty first tar
    would break it; the glob is used only when every tar has samples."""
    return "shards/*.tar" if all(counts.values()) else [tar for tar, n in counts.items() if n]


# A card's YAML front matter: between a first line "---" and the next such line (CRLF too: a
# card checked out on Windows; blank lines before it)
_FRONT_MATTER = re.compile(r"\A\s*---\r?\n(.*?)^---\r?$", re.DOTALL | re.MULTILINE)
_TAGGED = "a part's card says its data may only be used non-commercially"


def _model_reason(name: str, licence: str) -> str:
    return f"the depth model `{name}` is licensed **{licence}**"


def _source_reasons(terms: Mapping[str, tuple[str, bool]]) -> list[str]:
    return [f"the source images of `{dataset}` are licensed **{text}**" for dataset, (text, nc) in terms.items() if nc]


def _banner(reasons: Sequence[str]) -> list[str]:
    """The card's opening warning that ``reasons`` restrict the data to non-commercial use."""
    if not reasons:
        return []
    because = "; ".join(dict.fromkeys(reasons))  # each reason once: a part's records and the rows may both give it
    return [f"> **Non-commercial.** {because[0].upper()}{because[1:]}: this data may only be used non-commercially.", ""]


def _is_tagged(out_dir: str, store: Storage) -> bool:
    """Whether the card of output folder ``out_dir`` (if it has one) is tagged non-commercial; an
    edited card (a byte-order mark, another encoding, no front matter, broken YAML) is read as far
    as it goes."""
    path = OutputLayout(out_dir).card
    if not store.exists(path):
        return False
    try:
        found = _FRONT_MATTER.match(store.read_bytes(path, RECORD_LIMIT).decode("utf-8-sig", errors="replace"))
        meta = load_yaml(found.group(1), path) if found else None
    except ValueError:  # YamlError, FileTooLargeError: no tag to read
        return False
    tags = meta.get("tags") if isinstance(meta, Mapping) else None
    return isinstance(tags, list) and "non-commercial" in tags


def part_restrictions(out_dir: str, *, store: Storage = DEFAULT) -> list[str]:
    """Why the samples of output folder ``out_dir``, a part of a merge, may only be used
    non-commercially, as its own records say: its card's tag, and its resolved manifest's inputs
    from a source collection whose terms say so (by the name its rows give them: a renamed recipe's
    rows do not name the recipe)."""
    reasons = [_TAGGED] if _is_tagged(out_dir, store) else []
    path = OutputLayout(out_dir).resolved_manifest
    try:
        manifest = load_yaml(store.read_text(path), path) if store.exists(path) else None
    except ValueError:  # a part merged before has no manifest; an edited one: the card and rows still speak
        manifest = None
    recipes = _recipes(manifest) if isinstance(manifest, Mapping) else {}
    return reasons + _source_reasons({name: SOURCE_TERMS[r] for name, r in recipes.items() if r in SOURCE_TERMS})


def _restrictions(folder: _Folder) -> list[str]:
    """Why the samples of ``folder`` may only be used non-commercially, as its rows say: a zoo
    depth model whose licence says so, a source collection whose terms do."""
    models = sorted({model for model, _ in folder.models if model in ZOO and ZOO[model].non_commercial})
    return [_model_reason(model, ZOO[model].licence) for model in models] + _source_reasons(folder.terms)


def write_merged_card(
    out_dir: str, rows: list[dict[str, Any]], parts: Sequence[str], restrictions: Sequence[str], *, store: Storage = DEFAULT
) -> str:
    """Write ``OUT/README.md`` and ``OUT/shards/wids.json`` for a folder ``mfsgen merge`` made of
    ``parts`` (their folders, in order); returns the card. rows: the merged index's rows
    (``_CARD_COLUMNS`` at least). The card has the configs that make ``load_dataset(OUT)`` read the
    tars, the counts, and the parts, whose own cards state their models, sources, settings and
    licences (they may differ part by part). It is non-commercial where the parts' records say so
    (``restrictions``: `part_restrictions`) or the rows' models or source collections do."""
    folder = _folder(out_dir, rows, {}, store)
    reasons = _restrictions(folder) + list(restrictions)
    lines = [f"# {folder.name}: stereo training pairs synthesized from single images, merged", ""]
    lines += _banner(reasons)
    lines += [
        f"Made by `mfsgen merge` ({__version__}) of these output folders, in this order; each one's "
        "`README.md` states its depth model, sources, settings and their licences:",
        "",
        *[f"- `{part}`" for part in parts],
        "",
        *_counts_section(folder, {}),
        *_loading_section(),
    ]
    return _write_card(out_dir, folder, lines, bool(reasons), store)


def _write_card(out_dir: str, folder: _Folder, lines: list[str], non_commercial: bool, store: Storage) -> str:
    """Write the card of ``lines`` under its front matter, and the folder's wids index; the card's path."""
    _write_wids(out_dir, folder.name, folder.counts, store)
    path = OutputLayout(out_dir).card
    front = _front_matter(folder.name, folder.ok, _data_files(folder.counts), non_commercial)
    store.put_bytes(path, (front + "\n".join(lines)).encode())
    return path


def write_dataset_card(
    out_dir: str | Path,
    summary: Mapping[str, Any],
    manifest: Mapping[str, Any],
    zoo_entry: Any = None,
    *,
    store: Storage = DEFAULT,
) -> str:
    """Write ``OUT/README.md`` (and ``OUT/shards/wids.json``) for a finished run; returns the card.

    summary: the run summary (``summary.json``: images, ok, failed, failures_by_stage, datasets).
    manifest: the resolved manifest (``manifest.resolved.yaml``), shown as the run's settings.
    A model fill's network is named from ``summary["inpaint"]`` (its name and SHA-256).
    zoo_entry: the depth model's `mfsgen.depth.zoo.ZooEntry` (or its fields as a dict); None: the
    zoo entry of the manifest's ``depth.model`` when it is a zoo model. Its licence is stated,
    prominently when non-commercial.
    Counts, models and datasets are read from ``index.parquet``, so they are those of the folder.
    store: the folder's storage options (`mfsgen.common.storage.Storage`).
    """
    out = str(out_dir)
    folder = _read_folder(out, manifest, store)
    depth = manifest.get("depth")
    entry = _entry(zoo_entry if zoo_entry is not None or not isinstance(depth, Mapping) else ZOO.get(str(depth.get("model"))))
    configured = str(depth["model"]) if isinstance(depth, Mapping) and depth.get("model") else None
    model_lines, model_non_commercial = _model_section(folder.models, entry, configured)
    restricting = entry if model_non_commercial else None  # the zoo model whose licence is non-commercial
    reasons = [] if restricting is None else [_model_reason(restricting["name"], restricting["licence"])]
    reasons += _source_reasons(folder.terms)
    lines = [f"# {folder.name}: stereo training pairs synthesized from single images", ""]
    lines += _banner(reasons)
    lines += [
        f"Made by mfsgen {__version__}, following *Learning Stereo from Single "
        "Images* (Watson et al., ECCV 2020): monocular depth → random-scale disparity → depth "
        "sharpening → forward warp with a z-buffer → hole filling. mfsgen is an independent "
        "implementation from the paper.",
        "",
        *([f"Pipeline: `{manifest['pipeline']}` (its steps and settings below).", ""] if manifest.get("pipeline") else []),
        *_counts_section(folder, summary),
        *model_lines,
        *_inpaint_section(summary),
        *_views_section(manifest),
        *_settings_section(manifest),
        *_loading_section(),
        "## Licence",
        "",
        "`license: other`: the samples combine the source images' terms (above) and, through the "
        "depth maps, the depth model's"
        + ("" if restricting is None else f" (**{restricting['licence']}, non-commercial**)")
        + ". mfsgen itself is MIT.",
        "",
    ]
    return _write_card(out, folder, lines, bool(reasons), store)
