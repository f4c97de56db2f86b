"""What `mfsgen curate`'s records belong to: the content it scored (docs/curation.md).

A sample's score is the stereo network's figures for the sample's *content*, so every score is
filed with the content's digest (`sample_digest`: the SHA-256 of its members' SHA-256s) in
``curate/round<R>/NNNNNN.scores.parquet`` (R: the round that made that content, as its provenance
records it). A sample that ``mfsgen run`` made again, or that ``--retry-failed`` made for the first
time, has another digest: no earlier score applies to it. A shard's content is its parquet's rows
without the ``curate_*`` columns (`content_digest`), which the curation rewrites.

The curation (`mfsgen.runner.curate`), `mfsgen merge` (which files a part's scores anew under the
merged folder's indexes and digests) and `mfsgen verify` read and write them here.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from mfsgen.common import storage
from mfsgen.common.jsonio import load_json
from mfsgen.shards.index import (
    CURATE_METRICS,
    CURATE_PREFIX,
    SCHEMA,
    STATUS_OK,
    digest_problem,
    read_parquet,
    rows_digest,
    write_table,
)
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.members import all_fields, field_column

# The figures a score holds: CURATE_METRICS and `invalid`, the % of the sample's valid pixels
# where the network gave no finite disparity.
SCORE_FIGURES = (*CURATE_METRICS, "invalid")
CURATE_COLUMNS = tuple(name for name in SCHEMA.names if name.startswith(CURATE_PREFIX))
SCORES_SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("sample_sha256", pa.string()),
        ("round", pa.int32()),
        *[(f"{CURATE_PREFIX}{figure}", pa.float64()) for figure in SCORE_FIGURES],
    ]
)
_SCORES_FILE = re.compile(r"round(?P<round>[0-9]+)/(?P<shard>[0-9]{6,})\.scores\.parquet")


@dataclass(frozen=True)
class Score:
    """The network's figures (`SCORE_FIGURES`, by name) for one sample's content, made in ``round``."""

    round: int
    figures: Mapping[str, float]

    def passes(self, metric: str, limit: float) -> bool:
        """Whether the score keeps the sample under ``metric <= limit``: only a valid score can (a
        finite figure over every valid pixel; a network that gives NaN or ±inf anywhere fails)."""
        value, invalid = self.figures[metric], self.figures["invalid"]
        return math.isfinite(value) and invalid == 0 and value <= limit

    def values(self) -> dict[str, Any]:
        """The index columns of this score but ``curate_keep``."""
        return {f"{CURATE_PREFIX}{figure}": self.figures[figure] for figure in SCORE_FIGURES} | {"curate_round": self.round}

    def columns(self, metric: str, limit: float) -> dict[str, Any]:
        """The index columns of this score, ``curate_keep`` under ``metric <= limit``."""
        return self.values() | {"curate_keep": self.passes(metric, limit)}


def sample_digest(row: Mapping[str, Any]) -> str:
    """SHA-256 of an ok index row's members: each field's name and recorded SHA-256."""
    digest = hashlib.sha256()
    for name in all_fields():
        value = row.get(f"{field_column(name)}_sha256")
        if value is not None:
            digest.update(f"{name}:{value}\n".encode())
    return digest.hexdigest()


def is_curated(row: Mapping[str, Any]) -> bool:
    """Whether an index row holds curate columns (a failed row never should: `mfsgen verify`)."""
    return any(row.get(name) is not None for name in CURATE_COLUMNS)


def curated_ok_rows(rows: Iterable[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """The ok rows with curate columns: those a score of `curate/` belongs to."""
    return [row for row in rows if row["status"] == STATUS_OK and is_curated(row)]


def score_row(index: int, digest: str, score: Score) -> dict[str, Any]:
    """One row of SCORES_SCHEMA: ``score`` of the content ``digest`` (`sample_digest`) of input ``index``."""
    return {"index": index, "sample_sha256": digest, "round": score.round} | {
        f"{CURATE_PREFIX}{figure}": value for figure, value in score.figures.items()
    }


def write_scores(layout: OutputLayout, round_: int, shard: int, rows: Sequence[Mapping[str, Any]]) -> None:
    """Write ``curate/round<R>/NNNNNN.scores.parquet`` (atomically) with ``rows`` (`score_row`),
    sorted by (index, sample_sha256)."""
    ordered = sorted(rows, key=lambda entry: (entry["index"], entry["sample_sha256"]))
    path = layout.curate_file(round_, shard, ".scores.parquet")
    write_table(pa.Table.from_pylist(ordered, schema=SCORES_SCHEMA), path, store=layout.storage)


def write_settings(layout: OutputLayout, identity: Mapping[str, Any]) -> None:
    """Write ``curate/settings.json``: what the scores depend on (`CurateSettings.identity`)."""
    text = json.dumps(dict(identity), indent=1, sort_keys=True)
    layout.storage.put_bytes(storage.join(layout.curation, "settings.json"), text.encode())


def read_done(layout: OutputLayout) -> dict[str, Any]:
    """``curate/done.json`` (a finished curation's summary, `done_summary`). OSError when it is
    missing, ValueError when it is no JSON."""
    return load_json(layout.storage.read_text(storage.join(layout.curation, "done.json")))  # type: ignore[no-any-return]


def done_bound(done: Any) -> tuple[str, float]:
    """(metric, max) of a done.json (`read_done`): the bound its rows' ``curate_keep`` is made
    under. ValueError naming what is wrong with one that states none (an edited done.json)."""
    settings = done.get("settings") if isinstance(done, Mapping) else None
    metric, limit = (settings.get("metric"), settings.get("max")) if isinstance(settings, Mapping) else (None, None)
    if metric not in CURATE_METRICS:
        raise ValueError(f"curate/done.json's settings.metric {metric!r} is none of {', '.join(CURATE_METRICS)}")
    if isinstance(limit, bool) or not isinstance(limit, (int, float)):
        raise ValueError(f"curate/done.json's settings.max {limit!r} is no number")
    return metric, float(limit)


def write_done(layout: OutputLayout, summary: Mapping[str, Any]) -> None:
    layout.storage.put_bytes(storage.join(layout.curation, "done.json"), json.dumps(summary, indent=1).encode())


def done_summary(settings: Mapping[str, Any], rounds: Iterable[int], rows: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """done.json of index ``rows`` curated under ``settings`` (the identity and its bound, metric
    and max): per round (``rounds`` and those a row names) the samples it made and how many of
    them the bound does not keep, and the totals (``invalid``: samples without a valid score)."""
    scored = [row for row in rows if row["curate_round"] is not None]
    metric = f"{CURATE_PREFIX}{settings['metric']}"
    entries = [
        {
            "round": round_,
            "samples": sum(row["curate_round"] == round_ for row in scored),
            "above": sum(row["curate_round"] == round_ and not row["curate_keep"] for row in scored),
        }
        # the settings' rounds and those a sample names: a provenance's round is a row, not a loop bound
        for round_ in sorted({*rounds, *(row["curate_round"] for row in scored)})
    ]
    return {
        "settings": dict(settings),
        "rounds": entries,
        "scored": len(scored),
        "kept": sum(bool(row["curate_keep"]) for row in scored),
        "invalid": sum(not (math.isfinite(row[metric]) and row["curate_invalid"] == 0) for row in scored),
    }


def content_digest(table: pa.Table) -> str:
    """SHA-256 of a shard parquet's rows in input order, without the curate columns."""
    return rows_digest(table.drop_columns(list(CURATE_COLUMNS)).sort_by("index").replace_schema_metadata(None))


def read_scores(layout: OutputLayout) -> dict[tuple[int, str], Score]:
    """Every score the curation folder holds, by (input index, `sample_digest`)."""
    found: dict[tuple[int, str], Score] = {}
    for path in scores_files(layout):
        for row in read_parquet(path, schema=SCORES_SCHEMA, store=layout.storage).to_pylist():
            figures = {figure: row[f"{CURATE_PREFIX}{figure}"] for figure in SCORE_FIGURES}
            found[(row["index"], row["sample_sha256"])] = Score(row["round"], figures)
    return found


def score_file_problems(layout: OutputLayout) -> list[str]:
    """Why score files cannot be trusted: not readable as scores, or rows that do not match the
    digest they record (one text each, naming the file)."""
    found = []
    for path in scores_files(layout):
        try:
            table = read_parquet(path, schema=SCORES_SCHEMA, store=layout.storage)
            problem = digest_problem(table) or _round_problem(table, layout.relative(path))
        except (OSError, pa.ArrowException) as error:
            problem = f"it does not read as scores ({error})"
        if problem is not None:
            found.append(f"{layout.relative(path)}: {problem}")
    return found


def scores_files(layout: OutputLayout) -> list[str]:
    """The score files under ``curate/``, by round then shard."""
    paths = layout.storage.glob(layout.curation, "round*/*.scores.parquet") if layout.storage.is_dir(layout.curation) else []
    named = [(layout.relative(path).removeprefix("curate/"), path) for path in paths]
    return [path for name, path in sorted(named, key=lambda item: _order(item[0])) if _SCORES_FILE.fullmatch(name)]


def _round_problem(table: pa.Table, name: str) -> str | None:
    """Why the rows of scores file ``name`` (``curate/round<R>/...``) are not all round R's: each
    score is filed under the round that made its content, and a round read from a row bounds
    loops over the rounds."""
    round_ = _order(name.removeprefix("curate/"))[0]
    others = set(table.column("round").to_pylist()) - {round_}
    return f"it holds scores of round {others.pop()}, but it is round {round_}'s file" if others else None


def _order(name: str) -> tuple[int, int]:
    match = _SCORES_FILE.fullmatch(name)
    return (int(match["round"]), int(match["shard"])) if match else (-1, -1)
