"""``mfsgen curate``: score every sample with a stereo network, regenerate those it fails on.

FoundationStereo's data (Wen et al., CVPR 2025) is curated this way: a stereo network trained on
it scores each sample against the sample's own disparity, and samples still above a bad-2 of 60 %
are made again, over two rounds. Here the network is any stereo ONNX graph, run and scored
exactly as ``mfsgen eval --model`` runs and scores a Middlebury scene (its inference size, its
devkit's rules, ``ndisp`` as ``mfsgen export ... middlebury`` writes it): the sample's valid
pixels are those with a finite, positive disparity.

It lives with the runner: it consumes a trained network (``mfsgen.evaluation``) and rewrites
shards with the run's own steps. It starts only from a finished run whose records verify
(`check_finished`). Everything goes through ``OUT/curate/``, every file written atomically, marker
last, and every record tied to the content it is about (`mfsgen.shards.curation`), so that a
killed curation rerun gives the same bytes and a shard made again since is scored again:

* ``settings.json``: what the scores depend on (model SHA-256, spec, benchmark, protocol);
  another model or spec starts a new curation;
* ``round<R>/NNNNNN.scores.parquet``: the scores of shard NNNNNN's samples made in round R (0:
  the run's own), each with its content's digest;
* ``round<R>/bound.json``: the metric and maximum round R made samples again against;
* ``round<R>/NNNNNN.tar`` + ``.parquet`` + ``_stats.json``: a shard with its regenerated samples,
  staged, then ``_staged.json`` (the marker: the content it was staged from and the staged
  content); they are copied over the shard's files and ``_regenerated.json`` (the content
  committed) is written last;
* ``done.json``, last of all, after the scores went into the shard indexes and ``index.parquet``.

A regenerated sample keeps its key and input; its seed is :func:`curation_seed` of its seed and
the round, and its provenance records the round (``curate_round``). The other samples of a
shard are copied byte for byte (their member SHA-256 unchanged). See docs/curation.md.
"""

from __future__ import annotations

import json
import logging
import math
import os
import stat
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.common.jsonio import load_json
from mfsgen.common.steps import SameForEveryShard, ShardTask, StartUpError
from mfsgen.depth.sources import CacheSource
from mfsgen.depth.step import DepthStep
from mfsgen.depth.step import network as depth_network
from mfsgen.evaluation.benchmarks import GroundTruth, get_benchmark
from mfsgen.evaluation.evaluate import score_prediction
from mfsgen.evaluation.protocol import Protocol, rules_for
from mfsgen.evaluation.stereo_model import StereoModel, StereoSpec
from mfsgen.loaders.exports.middlebury import middlebury_ndisp
from mfsgen.loaders.reader import StereoDataset
from mfsgen.onnx.download import model_digest
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner import safety
from mfsgen.runner.errors import RunError
from mfsgen.runner.merge import is_merged
from mfsgen.runner.run import locked_output, models_problem, plan
from mfsgen.runner.shard import RunContext, inputs_digest, process_resources, process_shard
from mfsgen.runner.shard import curation_seed as curation_seed  # the seed rule of a round, documented here
from mfsgen.shards import index as index_stage
from mfsgen.shards.card import write_wids_index
from mfsgen.shards.curation import (
    CURATE_COLUMNS,
    SCORES_SCHEMA,
    Score,
    content_digest,
    done_summary,
    read_scores,
    sample_digest,
    score_file_problems,
    score_row,
    scores_files,
    write_done,
    write_scores,
    write_settings,
)
from mfsgen.shards.index import CURATE_METRICS
from mfsgen.shards.layout import INDEX, INPUTS, OutputLayout, is_written
from mfsgen.shards.records import read_stats, shard_problems
from mfsgen.sources.listing import InputImage

log = logging.getLogger("mfsgen")

# Samples are scored as `mfsgen eval` scores this benchmark's scenes (docs/curation.md).
BENCHMARK = "middlebury"
PROTOCOL: Protocol = "devkit"
SCORED_FIELDS = ("left.png", "right.png", "disp.exr")


class CurateError(RunError):
    """A curation that cannot start or go on."""


class UnfinishedOutputError(CurateError):
    """An output folder curate must not start from (exit code 2): no finished run, records that
    `mfsgen verify` would refuse, a run killed part-way, inputs that are gone."""


@dataclass(frozen=True)
class CurateSettings:
    """model: a stereo ONNX file; spec: its StereoSpec as a mapping (``mfsgen eval --spec``);
    metric: one of CURATE_METRICS (``bad2``: % of valid pixels off by more than 2 px); max: the
    metric's threshold; rounds: regeneration rounds (0: score only). The scores depend only on
    the model and its spec (`identity`); metric and max are the bound samples are kept by."""

    model: str
    metric: str = "bad2"
    max: float = 60.0
    rounds: int = 0
    spec: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.metric not in CURATE_METRICS:
            raise ValueError(f"--metric must be one of {', '.join(CURATE_METRICS)}, got {self.metric!r}")
        if not (math.isfinite(self.max) and self.max >= 0):
            raise ValueError(f"--max must be a finite number >= 0, got {self.max}")
        if self.metric.startswith("bad") and self.max > 100:  # a share: every sample is at or below 100
            raise ValueError(
                f"--max {self.max:g} keeps every sample: {self.metric} is a percentage of valid pixels (0-100), "
                "e.g. --max 60 keeps those with at most 60 % of their pixels off"
            )
        if self.rounds < 0:
            raise ValueError(f"--rounds must be >= 0, got {self.rounds}")

    @property
    def bound(self) -> dict[str, Any]:
        return {"metric": self.metric, "max": self.max}

    def identity(self, model_sha256: str) -> dict[str, Any]:
        """What a curation's scores depend on (``curate/settings.json``)."""
        return {"model_sha256": model_sha256, "spec": dict(self.spec), "benchmark": BENCHMARK, "protocol": PROTOCOL}


def invalid_share(prediction: np.ndarray, valid: np.ndarray) -> float:
    """% of the ``valid`` pixels (H, W) bool where ``prediction`` (H, W) float, px, is not finite
    (NaN, ±inf); NaN without valid pixels."""
    pixels = int(np.count_nonzero(valid))
    return 100.0 * int(np.count_nonzero(valid & ~np.isfinite(prediction))) / pixels if pixels else math.nan


class Scorer:
    """A stereo network scoring samples as ``mfsgen eval --benchmark middlebury`` scores scenes."""

    def __init__(self, model: StereoModel) -> None:
        self.model = model
        self.bench = get_benchmark(BENCHMARK)
        self.rules = rules_for(BENCHMARK, PROTOCOL)

    def score(self, left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> dict[str, float]:
        """The SCORE_FIGURES of one sample (left, right (H, W, 3) uint8; disparity (H, W) px):
        `mfsgen eval`'s figures and the share of valid pixels the network left without a value."""
        valid = np.isfinite(disparity) & (np.nan_to_num(disparity) > 0)
        truth = GroundTruth(np.where(valid, disparity, np.float32(np.nan)), valid, valid, middlebury_ndisp(disparity))
        prediction = self.model.predict(left, right, self.bench.inference_size)
        figures = score_prediction(self.bench, self.rules, truth, prediction)[0]
        return {metric: float(figures[f"{metric}_all"]) for metric in CURATE_METRICS} | {
            "invalid": invalid_share(prediction, valid)
        }


@dataclass
class Curation:
    """One curation of an output folder; :meth:`run` does (or resumes) it.

    Every decision follows from the shards as they are and the scores of their content, so a
    rerun after a kill, after ``mfsgen run`` remade a shard or after ``--retry-failed`` scores
    what is new and makes again what fails, and never applies a record to other content."""

    layout: OutputLayout
    settings: CurateSettings
    scorer: Scorer
    scores: dict[tuple[int, str], Score] = field(default_factory=dict)  # (index, sample digest) -> score
    _regenerator: Regenerator | None = None
    _filed: frozenset[tuple[int, str]] = frozenset()  # the scores curate/ held when it began
    reused: int = 0  # samples whose score curate/ held, not computed by this curation

    def shards(self) -> list[int]:
        table = index_stage.read_parquet(self.layout.index, columns=["shard"], store=self.layout.storage)
        return sorted(set(table.column("shard").to_pylist()) - {None})

    def run(self) -> dict[str, Any]:
        self.scores = read_scores(self.layout)
        self._filed = frozenset(self.scores)
        shards = self.shards()
        for round_ in range(self.settings.rounds + 1):
            if round_:
                bound = self.bound(round_)
                for shard in shards:
                    self.regenerate(round_, shard, bound)
            for shard in shards:
                self.score_shard(shard)
        return self.apply(shards)

    def bound(self, round_: int) -> dict[str, Any]:
        """The bound round ``round_`` makes samples again against: recorded when the round first
        ran (a rerun resumes it as it began), the settings' for a new round."""
        path, store = self.layout.curate_bound(round_), self.layout.storage
        if not store.is_file(path):
            store.put_bytes(path, json.dumps(self.settings.bound, sort_keys=True).encode())
        recorded = _read_json(store, path) or {}
        if recorded.get("metric") not in CURATE_METRICS or not isinstance(recorded.get("max"), int | float):
            raise CurateError(f"{path} is not a bound mfsgen curate wrote ({recorded}): remove it to run round {round_} anew")
        if recorded != self.settings.bound:
            log.warning(
                "curate: round %d made its samples again above %s %g; --metric %s --max %g apply to the rounds after it "
                "and to curate_keep",
                round_, recorded["metric"], recorded["max"], self.settings.metric, self.settings.max,
            )  # fmt: skip
        return recorded

    def score_of(self, row: Mapping[str, Any]) -> Score | None:
        return self.scores.get((row["index"], sample_digest(row)))

    def score_shard(self, shard: int) -> None:
        """Score the ok samples of ``shard`` whose content has no score yet; each score is filed
        under the round that made the content (its provenance's ``curate_round``)."""
        store = self.layout.storage
        table = index_stage.read_table(self.layout.shard_index(shard), store=store)
        new = [r["index"] for r in table.to_pylist() if r["status"] == index_stage.STATUS_OK and self.score_of(r) is None]
        if not new:
            return
        dataset = StereoDataset(self.layout.root, table.filter(pc.field("index").isin(new)), storage=store)
        by_round: dict[int, list[dict[str, Any]]] = {}
        for i in range(len(dataset)):
            sample = dataset.read(i, (*SCORED_FIELDS, "json"))
            figures = self.scorer.score(sample["left"], sample["right"], sample["disparity"])
            row = dataset.index.slice(i, 1).to_pylist()[0]
            score = Score(_made_in(row["key"], sample["provenance"]), figures)
            by_round.setdefault(score.round, []).append(score_row(row["index"], sample_digest(row), score))
            self.scores[(row["index"], sample_digest(row))] = score
        for round_, rows in by_round.items():
            path = self.layout.curate_file(round_, shard, ".scores.parquet")
            if store.is_file(path):  # scores of content since made again stay: that content may come back
                rows = index_stage.read_parquet(path, schema=SCORES_SCHEMA, store=store).to_pylist() + rows
            write_scores(self.layout, round_, shard, rows)

    def regenerate(self, round_: int, shard: int, bound: Mapping[str, Any]) -> None:
        """Round ``round_`` of ``shard``: nothing when the shard holds what this round (or a later
        one) committed; finish a commit of what was staged from the shard as it is; else stage
        and commit the samples that fail ``bound`` and were made before this round."""
        store = self.layout.storage
        table = index_stage.read_table(self.layout.shard_index(shard), store=store)
        current = content_digest(table)
        # what a later round committed, or staged and began to commit (killed before its marker):
        # this round's records of the shard stay, that round finishes its own commit
        if current in self.committed(shard, since=round_) | self.staged(shard, after=round_):
            for suffix in _STAGED:  # copies a curation killed after its commit's marker left
                store.remove(self.layout.curate_file(round_, shard, suffix))
            return
        staged = _read_json(store, self.layout.curate_file(round_, shard, "_staged.json"))
        if (
            staged is not None
            and current in (staged.get("source"), staged.get("result"))
            and _staged_intact(self.layout, round_, shard, staged)
        ):
            self.commit(round_, shard, staged["result"])
            return
        for suffix in (*_STAGED, "_staged.json", "_regenerated.json"):  # records of other content
            store.remove(self.layout.curate_file(round_, shard, suffix))
        targets = []
        for row in table.to_pylist():
            score = self.score_of(row) if row["status"] == index_stage.STATUS_OK else None
            if score is not None and score.round < round_ and not score.passes(bound["metric"], bound["max"]):
                targets.append(row["index"])
        if not targets:
            return
        regenerator = self.regenerator()
        regenerator.check_inputs(targets)
        replaced = regenerator.stage(round_, shard, targets)
        result = content_digest(index_stage.read_table(self.layout.curate_file(round_, shard, ".parquet"), store=store))
        marker = {"source": current, "result": result, "regenerated": sorted(replaced)}
        store.put_bytes(self.layout.curate_file(round_, shard, "_staged.json"), json.dumps(marker).encode())
        self.commit(round_, shard, result)

    def committed(self, shard: int, since: int) -> set[str]:
        """The shard contents that round ``since`` and the later ones committed: only the rounds
        ``curate/`` holds a folder of are read (a folder named ``round99999999999`` is one more
        read, not a loop over every round below it)."""
        return self._recorded(shard, [r for r in _rounds_on_disk(self.layout) if r >= since], "_regenerated.json", "sha256")

    def staged(self, shard: int, after: int) -> set[str]:
        """The shard contents that the rounds after ``after`` staged (their ``_staged.json``)."""
        return self._recorded(shard, [r for r in _rounds_on_disk(self.layout) if r > after], "_staged.json", "result")

    def _recorded(self, shard: int, rounds: Sequence[int], suffix: str, key: str) -> set[str]:
        """The contents ``key`` names in the ``suffix`` markers of ``shard`` in ``rounds``."""
        markers = (_read_json(self.layout.storage, self.layout.curate_file(r, shard, suffix)) for r in rounds)
        return {marker[key] for marker in markers if isinstance(marker, dict) and isinstance(marker.get(key), str)}

    def commit(self, round_: int, shard: int, result: str) -> None:
        """Copy the staged files of ``shard`` over its own, then its marker; the staged copies go."""
        layout, store = self.layout, self.layout.storage
        targets = {
            ".tar": layout.shard_tar(shard),
            ".parquet": layout.shard_index(shard),
            "_stats.json": layout.shard_stats(shard),
        }
        for suffix, target in targets.items():  # copies, not renames: a commit killed half-way is simply done again
            store.put_bytes(target, store.read_bytes(layout.curate_file(round_, shard, suffix)))
        store.put_bytes(layout.curate_file(round_, shard, "_regenerated.json"), json.dumps({"sha256": result}).encode())
        for suffix in _STAGED:
            store.remove(layout.curate_file(round_, shard, suffix))

    def regenerator(self) -> Regenerator:
        if self._regenerator is None:
            self._regenerator = Regenerator.for_output(self.layout)
        return self._regenerator

    def apply(self, shards: Sequence[int]) -> dict[str, Any]:
        """Write the scores of every sample's content into the shard indexes and index.parquet
        (``curate_keep`` under the settings' bound), then done.json."""
        store = self.layout.storage
        for shard in shards:
            table = index_stage.read_table(self.layout.shard_index(shard), store=store)
            rows = [self._scored(row) for row in table.to_pylist()]
            index_stage.write_table(
                index_stage.rows_to_table(rows), self.layout.shard_index(shard), index_stage.SHARD_INDEX_COMPRESSION, store=store
            )
        merged = index_stage.merge([self.layout.shard_index(shard) for shard in shards], self.layout.index, store=store)
        write_wids_index(self.layout.root, _run_name(self.layout), store=store)
        summary = self.summary(merged)
        write_done(self.layout, summary)
        return summary

    def _scored(self, row: dict[str, Any]) -> dict[str, Any]:
        score = self.score_of(row) if row["status"] == index_stage.STATUS_OK else None
        if score is None:
            return row | dict.fromkeys(CURATE_COLUMNS)
        self.reused += (row["index"], sample_digest(row)) in self._filed
        return row | score.columns(self.settings.metric, self.settings.max)

    def summary(self, merged: pa.Table) -> dict[str, Any]:
        """done.json (`done_summary`) of the index ``merged``, under the settings and their bound."""
        settings = self.settings.identity(model_digest(Path(self.settings.model))) | self.settings.bound
        return done_summary(settings, range(self.settings.rounds + 1), merged.to_pylist())


def _made_in(key: str, provenance: Any) -> int:
    """The round that made a sample, as its provenance records it (0: the run's own)."""
    made_in = provenance.get("curate_round", 0) if isinstance(provenance, dict) else None
    if not isinstance(made_in, int) or isinstance(made_in, bool) or made_in < 0:
        raise CurateError(f"sample {key}'s provenance is not mfsgen's (curate_round {made_in!r}): run `mfsgen verify`")
    return made_in


def _staged_intact(layout: OutputLayout, round_: int, shard: int, staged: Mapping[str, Any]) -> bool:
    """Whether the staged files of ``shard`` in round ``round_`` are there and are what its
    marker ``staged`` records."""
    store = layout.storage
    paths = {suffix: layout.curate_file(round_, shard, suffix) for suffix in _STAGED}
    if not all(store.is_file(path) for path in paths.values()):
        return False
    table = index_stage.read_table(paths[".parquet"], store=store)
    stats = _read_json(store, paths["_stats.json"]) or {}
    return (
        index_stage.digest_problem(table) is None
        and content_digest(table) == staged.get("result")
        and stats.get("tar_bytes") == store.size(paths[".tar"])
    )


# The staged copies of a shard in curate/round<R>/.
_STAGED = (".tar", ".parquet", "_stats.json")


def _read_json(store: storage.Storage, path: str) -> dict[str, Any] | None:
    """A JSON object mfsgen wrote, or None when it is missing, damaged or not an object."""
    try:
        value = load_json(store.read_text(path))
    except (FileNotFoundError, ValueError):  # a damaged marker is no marker: what it was about is redone
        return None
    return value if isinstance(value, dict) else None


class Regenerator:
    """Makes samples again with the run's own steps and seeds from :func:`curation_seed`: a round
    of a shard is the runner's own shard task (`mfsgen.runner.shard.process_shard`) with those
    samples, that round's seed rule and its staging folder."""

    def __init__(self, context: RunContext) -> None:
        self.context = _reading_outside_caches(context)
        self.inputs: Sequence[InputImage] = process_resources(context).inputs  # type: ignore[assignment]

    @classmethod
    def for_output(cls, layout: OutputLayout) -> Regenerator:
        """The run of ``layout`` (its resolved manifest, which must still be the one it ran)."""
        manifest = manifest_module.load(storage.local_path(layout.resolved_manifest), own=False)  # allows no import
        # one process makes the few samples again: no workers, no cluster (the fingerprint ignores the
        # executor); the run's own executor.threads, so that its networks compute what the run's did
        run_plan = plan(manifest.with_executor(backend="sequential", n_jobs=1), layout.root)
        recorded = load_json(layout.storage.read_text(layout.run_marker))
        if recorded.get("fingerprint") != run_plan.fingerprint:
            raise CurateError(f"{layout.resolved_manifest} is not the manifest of the run in {layout.root}")
        rows = index_stage.read_parquet(layout.inputs, store=layout.storage).to_pylist()
        chained = next((row for row in rows if "::" in f"{row['root']}{row['source']}"), None)
        if chained is not None:  # as for an index row's depth_cache (`check_depth_cache_entry`)
            raise CurateError(
                f"{layout.inputs} names input {chained['index']} at a chained fsspec URL ({chained['root']!r}): regenerating "
                "reads an output folder's inputs through none (their cache layers write outside the output folder)"
            )
        # the resolved manifest records no storage options (redacted): fsspec's own configuration
        # applies, as in any process given none
        context = replace(run_plan.context([InputImage(**row) for row in rows]), storage=storage.DEFAULT)
        regenerator = cls(context)
        regenerator.check_models(recorded)
        return regenerator

    def check_models(self, recorded: Mapping[str, Any]) -> None:
        """Load the run's networks, as its start-up did; CurateError when one is another file than
        the run's (run.json ``recorded``: `models_problem`): the samples made again would be another
        network's."""
        resources = process_resources(self.context)
        try:
            for step in self.context.steps:
                step.step.start_up(step.settings, resources)
        except StartUpError as error:
            raise CurateError(str(error)) from error
        problem = models_problem(recorded, resources.model_digests)
        if problem is not None:
            raise CurateError(f"{self.context.layout.root} {problem}, or curate without --rounds")

    def check_inputs(self, indices: Sequence[int]) -> None:
        """Raise UnfinishedOutputError when an input of ``indices`` is gone: making a sample again
        reads its input image."""
        store = self.context.storage
        gone = [self.inputs[i] for i in indices if not store.is_file(storage.join(self.inputs[i].root, self.inputs[i].source))]
        if gone:
            raise UnfinishedOutputError(
                f"{len(gone)} inputs of samples to make again are gone ({storage.join(gone[0].root, gone[0].source)}, ...): "
                "regenerating reads the run's inputs; put them back, or curate without --rounds"
            )

    def stage(self, round_: int, shard: int, indices: Sequence[int]) -> set[int]:
        """Write the shard with ``indices`` regenerated to ``curate/round<R>/``; the others are
        copied byte for byte. A sample whose regeneration fails keeps its old members. Returns
        the samples made again."""
        process_shard(self.context, ShardTask(shard, tuple(indices), round_))
        staged = index_stage.read_parquet(
            self.context.layout.curate_file(round_, shard, ".parquet"),
            columns=["index", "curate_round"],
            store=self.context.storage,
        )
        return {row["index"] for row in staged.to_pylist() if row["curate_round"] == round_}


def _reading_outside_caches(context: RunContext) -> RunContext:
    """``context`` whose depth step only reads a depth cache outside OUT (``depth.cache_dir`` in
    the resolved manifest, which is the output folder's word, not the user's): a regenerated
    sample keeps its depth, which the run cached there, and a map missing there fails that
    sample's regeneration (``depth.cache_missing``: it keeps its members) instead of being
    written outside OUT. A cache inside OUT, or none, leaves ``context`` as it is."""
    settings = context.settings().get(DepthStep.name)
    if settings is None or settings.precomputed is not None:
        return context
    model = depth_network(settings, process_resources(context))
    folder = model.cache_dir
    if folder is None or safety.lies_inside(str(folder), str(context.out_dir)):  # resolved: OUT/../x is outside
        return context
    return replace(context, services={DepthStep.name: SameForEveryShard(CacheSource(model, folder, {}, record_path=True))})


def _run_name(layout: OutputLayout) -> str:
    table = index_stage.read_parquet(layout.index, columns=["name"], store=layout.storage)
    names = [name for name in table.column("name").to_pylist() if name]
    return names[0] if names else ""


def check_finished(layout: OutputLayout) -> None:
    """Raise UnfinishedOutputError unless ``layout`` holds a finished run, as `mfsgen verify`
    checks its records: index.parquet and inputs.parquet match their digests, the index holds one
    row per input, every shard is complete for run.json's manifest and input list (its stats,
    parquet and tar agree) and index.parquet holds its rows (or those a commit of this curation
    replaced). A curation never re-signs records that do not match their digest."""
    problems = _finished_problems(layout)
    if problems:
        more = f" and {len(problems) - 3} more" if len(problems) > 3 else ""
        # a merged folder has no manifest to finish it with: it is made again from its parts
        remake = (
            "Merge its parts again (`mfsgen merge`)"
            if is_merged(layout)
            else "Finish the run (`mfsgen run` with its manifest again)"
        )
        raise UnfinishedOutputError(
            f"{layout.root} is not a finished run to curate: {'; '.join(problems[:3])}{more}. "
            f"{remake} and check it (`mfsgen verify {layout.root}`) first"
        )


def _finished_problems(layout: OutputLayout) -> list[str]:
    store = layout.storage
    try:
        index = index_stage.read_table(layout.index, store=store)
        inputs = index_stage.read_parquet(layout.inputs, store=store)
        fingerprint = load_json(store.read_text(layout.run_marker))["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError, pa.ArrowException) as error:
        return [f"its records do not read ({error})"]
    problems = [
        f"{name}: {problem}"
        for name, table in ((INDEX, index), (INPUTS, inputs))
        if (problem := index_stage.digest_problem(table)) is not None
    ]
    if problems:
        return problems
    if sorted(index.column("index").to_pylist()) != list(range(inputs.num_rows)):
        problems.append(f"{INDEX} does not hold one row per input of {INPUTS} ({inputs.num_rows} inputs)")
    shards = sorted(set(index.column("shard").to_pylist()) - {None})
    identity = {"fingerprint": fingerprint, "inputs_sha256": _inputs_sha256(layout, inputs, shards)}
    for shard in shards:
        problems += _shard_problems(layout, shard, identity, index.filter(pc.field("shard") == shard))
    return problems


def _inputs_sha256(layout: OutputLayout, inputs: pa.Table, shards: Sequence[int]) -> str | None:
    """The input-list digest every shard's stats must name: that of inputs.parquet's list for a
    run; a merged folder's (`mfsgen merge`) is a digest of its parts' digests, which it does not
    hold, so it is the one its first shard names, which every other must name too (as `mfsgen
    verify` checks). A merged folder is never rerun: no shard of it is of a run stopped part-way."""
    if shards and is_merged(layout):
        return (read_stats(layout, shards[0]) or {}).get("inputs_sha256")
    return inputs_digest([InputImage(**row) for row in inputs.to_pylist()])


def _shard_problems(layout: OutputLayout, shard: int, identity: Mapping[str, Any], indexed: pa.Table) -> list[str]:
    """Why shard ``shard`` is not complete, or not the one ``indexed`` (its index rows) lists."""
    store, name = layout.storage, layout.relative(layout.shard_index(shard))
    stats = read_stats(layout, shard)
    if stats is None:
        return [f"{layout.relative(layout.shard_stats(shard))} is missing: shard {shard} is not finished"]
    if any(stats.get(key) != value for key, value in identity.items()):
        return [f"shard {shard} was made for another manifest or input list than run.json's (a run stopped part-way)"]
    try:
        table = index_stage.read_table(layout.shard_index(shard), store=store)
    except (OSError, pa.ArrowException) as error:
        return [f"{name} does not read ({error})"]
    digest = index_stage.digest_problem(table)
    if digest is not None:
        return [f"{name}: {digest}"]
    try:
        tar_bytes: int | None = store.size(layout.shard_tar(shard))
    except OSError:
        tar_bytes = None
    current = content_digest(table)
    under_way = _commit_under_way(layout, shard, current)  # its copies are done again: their records may disagree
    found = [] if under_way else [f"shard {shard}: {text}" for text in shard_problems(layout, shard, stats, table, tar_bytes)]
    if not found and not _committed_since(layout, shard, content_digest(indexed), under_way or current):
        found.append(f"index.parquet does not hold the rows of {name}")
    return found


def _commit_under_way(layout: OutputLayout, shard: int, current: str) -> str | None:
    """The content a commit of this curation was staged from, when one of ``shard`` stopped
    half-way (its staged files intact, the shard holding what it was staged from or some of
    what was staged), else None."""
    for round_ in _rounds_on_disk(layout):
        staged = _read_json(layout.storage, layout.curate_file(round_, shard, "_staged.json")) or {}
        if current in (staged.get("source"), staged.get("result")) and _staged_intact(layout, round_, shard, staged):
            return staged.get("source")
    return None


def _committed_since(layout: OutputLayout, shard: int, indexed: str, current: str) -> bool:
    """Whether the shard content ``indexed`` became ``current`` through this curation's commits
    (a curation killed before it merged index.parquet), or is it."""
    store = layout.storage
    for round_ in _rounds_on_disk(layout):
        if indexed == current:
            break
        staged = _read_json(store, layout.curate_file(round_, shard, "_staged.json")) or {}
        committed = _read_json(store, layout.curate_file(round_, shard, "_regenerated.json")) or {}
        if staged.get("source") == indexed and "result" in staged and committed.get("sha256") == staged["result"]:
            indexed = staged["result"]
    return indexed == current


def _rounds_on_disk(layout: OutputLayout) -> list[int]:
    """The rounds ``curate/`` holds a folder of, in order."""
    if not layout.storage.is_dir(layout.curation):
        return []
    names = [Path(path).name for path in layout.storage.glob(layout.curation, "round*")]
    return sorted(int(name[5:]) for name in names if name[5:].isdigit())


def _start(layout: OutputLayout, identity: Mapping[str, Any]) -> None:
    """Record the curation ``identity`` in ``curate/settings.json``. One of another model or spec
    starts a new curation: the files of the earlier one go (the samples it made stay)."""
    store, path = layout.storage, storage.join(layout.curation, "settings.json")
    earlier = _read_json(store, path)
    if earlier == identity:
        return
    if store.is_file(path) or scores_files(layout):  # scores of another network (or of an unknown one)
        log.warning("curate: %s held the scores of another model or spec (%s); starting a new curation", layout.curation, earlier)
        for name in _curation_files(layout):
            store.remove(storage.join(layout.root, *name.split("/")))
    write_settings(layout, identity)


def _curation_files(layout: OutputLayout) -> list[str]:
    """The regular files a curation wrote under ``curate/`` (relative, '/'-separated); links and
    anything else are left alone."""
    base, top = storage.local_path(layout.root), storage.local_path(layout.curation)
    if top.is_symlink():  # it leads outside the output: nothing there is the curation's
        return []
    found = []
    for folder, folders, files in os.walk(top, followlinks=False):
        folders[:] = [name for name in folders if not (Path(folder) / name).is_symlink()]
        for name in files:
            path = Path(folder) / name
            relative = path.relative_to(base).as_posix()
            if stat.S_ISREG(path.lstat().st_mode) and is_written(relative):
                found.append(relative)
    return sorted(found)


def curate_lines(out_dir: Path, settings: CurateSettings, *, threads: int = 1) -> Iterator[str]:
    """``mfsgen curate``: `curate`, then what it prints of the summary (per round, the samples
    scored and those not kept; the samples kept)."""
    summary = curate(out_dir, settings, threads=threads)
    for entry in summary["rounds"]:
        made = "made again" if entry["round"] else "from the run"
        yield f"round {entry['round']}: {entry['samples']} samples {made}, {entry['above']} not kept"
    if summary["invalid"]:
        yield f"{summary['invalid']} samples have no valid score (the network gave NaN or ±inf on their pixels): not kept"
    yield (
        f"{summary['kept']} of {summary['scored']} samples have {settings.metric} <= {settings.max:g} (curate_keep); "
        f"scores in {out_dir / 'index.parquet'}"
    )


def curate(out_dir: str | Path, settings: CurateSettings, *, threads: int = 1) -> dict[str, Any]:
    """Curate the finished run in ``out_dir`` (a local folder); returns done.json's summary.

    threads: the stereo network's ONNX Runtime threads, 1 unless given, never the machine's cores:
    its floats depend on the count (`mfsgen.runner.executors.network_threads`), so the scores and
    the samples kept are the same on every machine.
    Raises UnfinishedOutputError when the folder holds no finished, verified run (or inputs to
    regenerate from are gone), ModelSpecError for a model that is not a stereo graph.
    """
    if not storage.is_local(out_dir):
        # it regenerates shards in place from the run's resolved manifest, read as a local file
        raise CurateError(
            f"curate works on local output folders only, not {out_dir}: copy it (aws s3 sync, gsutil rsync), "
            "curate the copy and sync it back (docs/curation.md)"
        )
    layout = OutputLayout(str(Path(out_dir).resolve()))
    if not layout.storage.exists(layout.index):  # a FIFO or a folder there is refused by name when read
        raise UnfinishedOutputError(layout.missing_index())
    if settings.rounds and is_merged(layout):
        raise CurateError(
            f"{layout.root} is a merged folder (`mfsgen merge`): it has no run manifest to make samples again from, "
            "so it can only be scored (--rounds 0); curate the parts with --rounds before merging them"
        )
    model = StereoModel(settings.model, StereoSpec.from_dict(dict(settings.spec)), threads=threads)
    identity = settings.identity(model.sha256)  # `model_digest`, computed as the model loaded
    with locked_output(layout):
        safety.remove_temporaries(layout)  # those of a killed curation (or run)
        check_finished(layout)
        _start(layout, identity)
        damaged = score_file_problems(layout)  # of this curation: another's are gone
        if damaged:
            raise UnfinishedOutputError(
                f"curate/ holds scores it cannot trust: {'; '.join(damaged)}; remove those files to score again"
            )
        curation = Curation(layout, settings, Scorer(model))
        summary = curation.run()
    if curation.reused:  # a folder handed over may hold scores its provider filed: say they were not computed
        log.warning(
            "curate: %d samples' scores were read from %s, filed by an earlier curate with this model, spec and "
            "--threads, not computed now; to score every sample anew, remove that folder and run curate again",
            curation.reused, layout.curation,
        )  # fmt: skip
    return summary
