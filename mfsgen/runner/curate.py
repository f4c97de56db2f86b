"""``mfsgen curate``: score every sample with a stereo network, regenerate those it fails on.

FoundationStereo's data (Wen et al., CVPR 2025) is curated this way: a stereo network trained on
it scores each sample against the sample's own disparity, and samples still above a bad-2 of 60 %
are made again, over two rounds. Here the network is any stereo ONNX graph, run and scored
exactly as ``mfsgen eval --model`` runs and scores a Middlebury scene (its inference size, its
devkit's rules, ``ndisp`` as ``mfsgen export ... middlebury`` writes it): the sample's valid
pixels are those with a finite, positive disparity.

It lives with the runner: it consumes a trained network (``mfsgen.evaluation``) and rewrites
shards with the run's own steps. Everything goes through ``OUT/curate/`` and every file is
written atomically, marker last, so that a killed curation rerun gives the same bytes:

* ``settings.json``: what the curation is (model SHA-256, metric, threshold, rounds);
* ``round<R>/NNNNNN.scores.parquet``: the scores of a shard's samples scored in round R (round
  0: every ok sample; round R >= 1: the samples regenerated in round R);
* ``round<R>/NNNNNN.tar`` + ``.parquet`` + ``_stats.json``: a shard with its regenerated samples,
  staged, then ``_staged.json`` (the marker: staged files complete, the regenerated indices);
  they are copied over the shard's files and ``_regenerated.json`` is written last;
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
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.common.steps import Sample, Timers, run_step
from mfsgen.depth.zoo import sha256_file
from mfsgen.evaluation.benchmarks import GroundTruth, get_benchmark
from mfsgen.evaluation.evaluate import score_prediction
from mfsgen.evaluation.protocol import Protocol, rules_for
from mfsgen.evaluation.stereo_model import StereoModel, StereoSpec
from mfsgen.loaders.export import middlebury_ndisp
from mfsgen.loaders.reader import StereoDataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner import safety
from mfsgen.runner.errors import RunError
from mfsgen.runner.run import locked_output, plan
from mfsgen.runner.shard import RunContext, build_pipeline, encoded_row, process_resources
from mfsgen.shards import index as index_stage
from mfsgen.shards.card import write_wids_index
from mfsgen.shards.index import CURATE_METRICS, CURATE_PREFIX
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.read import MemberReader, SampleReadError
from mfsgen.shards.stats import ShardStats
from mfsgen.shards.writer import ShardWriter
from mfsgen.sources.listing import InputImage

log = logging.getLogger("mfsgen")

# Samples are scored as `mfsgen eval` scores this benchmark's scenes (docs/curation.md).
BENCHMARK = "middlebury"
PROTOCOL: Protocol = "devkit"
# Separates the curation seeds from every other stream drawn from a sample's seed.
_CURATE_STREAM = 3
SCORED_FIELDS = ("left.png", "right.png", "disp.exr")


class CurateError(RunError):
    """A curation that cannot start or go on (no finished run, other settings in OUT/curate)."""


@dataclass(frozen=True)
class CurateSettings:
    """model: a stereo ONNX file; spec: its StereoSpec as a mapping (``mfsgen eval --spec``);
    metric: one of CURATE_METRICS (``bad2``: % of valid pixels off by more than 2 px); max: the
    metric's threshold; rounds: regeneration rounds (0: score only)."""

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
        if self.rounds < 0:
            raise ValueError(f"--rounds must be >= 0, got {self.rounds}")


def curation_seed(seed: int, round_: int) -> int:
    """The seed of a sample regenerated in round ``round_`` (>= 1) from a sample of seed ``seed``."""
    state = np.random.SeedSequence([seed, round_, _CURATE_STREAM]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


class Scorer:
    """A stereo network scoring samples as ``mfsgen eval --benchmark middlebury`` scores scenes."""

    def __init__(self, model: StereoModel) -> None:
        self.model = model
        self.bench = get_benchmark(BENCHMARK)
        self.rules = rules_for(BENCHMARK, PROTOCOL)

    def score(self, left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> dict[str, float]:
        """The CURATE_METRICS of one sample (left, right (H, W, 3) uint8; disparity (H, W) px)."""
        valid = np.isfinite(disparity) & (np.nan_to_num(disparity) > 0)
        truth = GroundTruth(np.where(valid, disparity, np.float32(np.nan)), valid, valid, middlebury_ndisp(disparity))
        prediction = self.model.predict(left, right, self.bench.inference_size)
        figures = score_prediction(self.bench, self.rules, truth, prediction)[0]
        return {metric: float(figures[f"{metric}_all"]) for metric in CURATE_METRICS}


@dataclass
class Curation:
    """One curation of an output folder; :meth:`run` does (or resumes) it."""

    layout: OutputLayout
    settings: CurateSettings
    scorer: Scorer
    threads: int
    latest: dict[int, tuple[int, dict[str, float]]] = field(default_factory=dict)  # index -> (round, scores)
    rounds: list[dict[str, int]] = field(default_factory=list)
    _regenerator: Regenerator | None = None

    def shards(self) -> list[int]:
        table = index_stage.read_parquet(self.layout.index, columns=["shard"], store=self.layout.storage)
        return sorted(set(table.column("shard").to_pylist()))

    def run(self) -> dict[str, Any]:
        shards = self.shards()
        for round_ in range(self.settings.rounds + 1):
            targets = self.ok_indices() if round_ == 0 else self.above()
            if not targets:
                break
            by_shard = self.by_shard(targets)
            regenerated = set(targets) if round_ == 0 else self.regenerate(round_, by_shard)
            for shard, indices in by_shard.items():
                self.score_shard(round_, shard, sorted(set(indices) & regenerated))
            self.rounds.append({"round": round_, "regenerated": len(regenerated) if round_ else 0, "above": len(self.above())})
        return self.apply(shards)

    def ok_indices(self) -> list[int]:
        table = index_stage.read_parquet(self.layout.index, columns=["index", "status"], store=self.layout.storage)
        return [row["index"] for row in table.to_pylist() if row["status"] == index_stage.STATUS_OK]

    def above(self) -> list[int]:
        metric, limit = self.settings.metric, self.settings.max
        return sorted(i for i, (_, scores) in self.latest.items() if scores[metric] > limit)

    def by_shard(self, indices: Sequence[int]) -> dict[int, list[int]]:
        table = index_stage.read_parquet(self.layout.index, columns=["index", "shard"], store=self.layout.storage)
        shard_of = dict(zip(table.column("index").to_pylist(), table.column("shard").to_pylist(), strict=True))
        grouped: dict[int, list[int]] = {}
        for index in indices:
            grouped.setdefault(shard_of[index], []).append(index)
        return dict(sorted(grouped.items()))

    def score_shard(self, round_: int, shard: int, indices: Sequence[int]) -> None:
        """Score ``indices`` of ``shard`` (read from the shard as it is now) once per round."""
        path = self.layout.curate_file(round_, shard, ".scores.parquet")
        store = self.layout.storage
        if not store.is_file(path):
            table = index_stage.read_table(self.layout.shard_index(shard), store=store)
            table = table.filter(pc.field("index").isin(list(indices)))
            dataset = StereoDataset(self.layout.root, table, storage=store)
            rows = []
            for i in range(len(dataset)):
                sample = dataset.read(i, SCORED_FIELDS)
                scores = self.scorer.score(sample["left"], sample["right"], sample["disparity"])
                rows.append({"index": dataset.input_index(i), **{f"{CURATE_PREFIX}{m}": v for m, v in scores.items()}})
            columns = ["index", *(f"{CURATE_PREFIX}{m}" for m in CURATE_METRICS)]
            schema = pa.schema([("index", pa.int64()), *[(c, pa.float64()) for c in columns[1:]]])
            index_stage.write_table(pa.Table.from_pylist(rows, schema=schema), path, store=store)
        for row in index_stage.read_parquet(path, store=store).to_pylist():
            self.latest[row["index"]] = (round_, {m: row[f"{CURATE_PREFIX}{m}"] for m in CURATE_METRICS})

    def regenerate(self, round_: int, by_shard: Mapping[int, Sequence[int]]) -> set[int]:
        """Regenerate the samples ``by_shard`` in round ``round_``; returns those replaced."""
        if self._regenerator is None:
            self._regenerator = Regenerator.for_output(self.layout, self.threads)
        replaced: set[int] = set()
        for shard, indices in by_shard.items():
            replaced |= self._regenerator.shard(round_, shard, indices)
        return replaced

    def apply(self, shards: Sequence[int]) -> dict[str, Any]:
        """Write the latest scores into the shard indexes and index.parquet, then done.json."""
        store = self.layout.storage
        for shard in shards:
            table = index_stage.read_table(self.layout.shard_index(shard), store=store)
            rows = [self._scored(row) for row in table.to_pylist()]
            index_stage.write_table(
                index_stage.rows_to_table(rows), self.layout.shard_index(shard), index_stage.SHARD_INDEX_COMPRESSION, store=store
            )
        merged = index_stage.merge([self.layout.shard_index(shard) for shard in shards], self.layout.index, store=store)
        write_wids_index(self.layout.root, _run_name(self.layout), store=store)
        metric = merged.column(f"{CURATE_PREFIX}{self.settings.metric}").to_numpy(zero_copy_only=False)
        scored = np.isfinite(metric.astype(np.float64))
        summary = {
            "settings": _settings_record(self.settings),
            "rounds": self.rounds,
            "scored": int(scored.sum()),
            "kept": int((metric[scored] <= self.settings.max).sum()),
        }
        store.put_bytes(storage.join(self.layout.curation, "done.json"), json.dumps(summary, indent=1).encode())
        return summary

    def _scored(self, row: dict[str, Any]) -> dict[str, Any]:
        round_, scores = self.latest.get(row["index"], (None, None))
        if scores is None:
            return row | {f"{CURATE_PREFIX}{m}": None for m in CURATE_METRICS} | {"curate_round": None}
        return row | {f"{CURATE_PREFIX}{m}": scores[m] for m in CURATE_METRICS} | {"curate_round": round_}


class Regenerator:
    """Makes samples again with the run's own steps and seeds from :func:`curation_seed`."""

    def __init__(self, context: RunContext) -> None:
        self.context = context
        self.resources = process_resources(context)
        self.steps = build_pipeline(context.steps, self.resources)
        self.inputs: Sequence[InputImage] = self.resources.inputs  # type: ignore[assignment]

    @classmethod
    def for_output(cls, layout: OutputLayout, threads: int) -> Regenerator:
        """The run of ``layout`` (its resolved manifest, which must still be the one it ran)."""
        manifest = manifest_module.load(storage.local_path(layout.resolved_manifest))
        # one process makes the few samples again: no workers, no cluster (the fingerprint ignores the executor)
        run_plan = plan(manifest.with_executor(backend="sequential", n_jobs=1, threads=threads), layout.root)
        recorded = json.loads(layout.storage.read_text(layout.run_marker)).get("fingerprint")
        if recorded != run_plan.fingerprint:
            raise CurateError(f"{layout.resolved_manifest} is not the manifest of the run in {layout.root}")
        rows = index_stage.read_parquet(layout.inputs, store=layout.storage).to_pylist()
        # the resolved manifest records no storage options (redacted): fsspec's own configuration
        # applies, as in any process given none
        context = replace(run_plan.context([InputImage(**row) for row in rows]), storage=storage.DEFAULT)
        return cls(context)

    def shard(self, round_: int, shard: int, indices: Sequence[int]) -> set[int]:
        """Stage, then commit, ``shard`` with ``indices`` made again; returns those replaced."""
        layout = self.context.layout
        store = layout.storage
        staged = layout.curate_file(round_, shard, "_staged.json")
        if not store.is_file(staged):
            replaced = self.stage(round_, shard, indices)
            store.put_bytes(staged, json.dumps({"regenerated": sorted(replaced)}).encode())
        replaced = set(json.loads(store.read_text(staged))["regenerated"])
        done = layout.curate_file(round_, shard, "_regenerated.json")
        staging = {suffix: layout.curate_file(round_, shard, suffix) for suffix in (".tar", ".parquet", "_stats.json")}
        if not store.is_file(done):
            # copies, not renames: a commit killed half-way is simply done again
            targets = {
                ".tar": layout.shard_tar(shard),
                ".parquet": layout.shard_index(shard),
                "_stats.json": layout.shard_stats(shard),
            }
            for suffix, target in targets.items():
                store.put_bytes(target, store.read_bytes(staging[suffix]))
            store.put_bytes(done, b"{}")
        for path in staging.values():  # committed: the staged copies are never read again
            store.remove(path)
        return replaced

    def stage(self, round_: int, shard: int, indices: Sequence[int]) -> set[int]:
        """Write the shard with ``indices`` regenerated to ``curate/round<R>/``; the others are
        copied byte for byte. A sample whose regeneration fails keeps its old members."""
        layout = self.context.layout
        store = layout.storage
        rows = index_stage.read_table(layout.shard_index(shard), store=store).to_pylist()
        by_index = {row["index"]: row for row in rows}
        fresh = self.make(round_, [by_index[i] for i in indices])
        out_rows = []
        with (
            MemberReader(layout.root, store, sequential=True) as source,
            ShardWriter(layout.curate_file(round_, shard, ".tar"), store) as writer,
        ):
            for row in rows:
                sample = fresh.get(row["index"])
                if sample is not None and sample.members is not None:
                    row = encoded_row(sample, shard, self.context) | {"curate_round": round_}
                    row |= index_stage.member_columns(writer.add(sample.key, sample.members))
                elif row["status"] == index_stage.STATUS_OK:
                    row = row | index_stage.member_columns(writer.add(row["key"], _members(source, row)))
                out_rows.append(row)
        index_stage.write_table(
            index_stage.rows_to_table(out_rows),
            layout.curate_file(round_, shard, ".parquet"),
            index_stage.SHARD_INDEX_COMPRESSION,
            store=store,
        )
        stats = ShardStats.from_json(store.read_text(layout.shard_stats(shard)))
        tar_bytes = store.size(layout.curate_file(round_, shard, ".tar"))
        store.put_bytes(
            layout.curate_file(round_, shard, "_stats.json"), ShardStats(**{**asdict(stats), "tar_bytes": tar_bytes}).to_json()
        )
        return set(fresh)

    def make(self, round_: int, rows: Sequence[Mapping[str, Any]]) -> dict[int, Sample]:
        """The samples of ``rows`` made again with their round's seeds (the failed ones left out)."""
        samples = []
        for row in rows:
            item = self.inputs[row["index"]]
            seed = curation_seed(row["seed"], round_)
            samples.append(Sample(item.index, row["key"], seed, item.root, item.source, item.dataset, curate_round=round_))
        timers = Timers()
        for start in range(0, len(samples), self.context.batch_size):
            batch = samples[start : start + self.context.batch_size]
            for step in self.steps:
                run_step(step, batch, timers)
        made = {}
        for sample in samples:
            if not sample.ok or sample.members is None:
                log.warning("curate: sample %s could not be made again (%s); it stays as it was", sample.key, sample.failure)
                continue
            made[sample.index] = sample
        return made


def _members(source: MemberReader, row: Mapping[str, Any]) -> dict[str, bytes]:
    """The members of an index row, checked against their SHA-256."""
    try:
        return source.read_members(row)
    except SampleReadError as error:
        raise CurateError(f"{error} (run `mfsgen verify`)") from error


def _run_name(layout: OutputLayout) -> str:
    table = index_stage.read_parquet(layout.index, columns=["name"], store=layout.storage)
    names = [name for name in table.column("name").to_pylist() if name]
    return names[0] if names else ""


def _settings_record(settings: CurateSettings, model_sha256: str | None = None) -> dict[str, Any]:
    record = {"metric": settings.metric, "max": settings.max, "rounds": settings.rounds, "spec": dict(settings.spec)}
    return record if model_sha256 is None else {"model_sha256": model_sha256, **record}


def curate(out_dir: str | Path, settings: CurateSettings, *, threads: int | None = None) -> dict[str, Any]:
    """Curate the finished run in ``out_dir`` (a local folder); returns done.json's summary.

    Raises CurateError when the folder holds no finished run or a curation with other settings,
    ModelSpecError for a model that is not a stereo graph.
    """
    layout = OutputLayout(str(Path(out_dir).resolve()))
    if not layout.storage.exists(layout.index):  # a FIFO or a folder there is refused by name when read
        raise CurateError(f"{layout.index} does not exist: curate a finished run's output folder")
    model = StereoModel(settings.model, StereoSpec.from_dict(dict(settings.spec)), threads=threads)
    record = _settings_record(settings, sha256_file(Path(settings.model)))
    path = storage.join(layout.curation, "settings.json")
    with locked_output(layout):
        safety.remove_temporaries(layout)  # those of a killed curation (or run)
        if layout.storage.is_file(path):
            earlier = json.loads(layout.storage.read_text(path))
            if earlier != record:
                raise CurateError(
                    f"{layout.curation} holds a curation with other settings ({earlier}); remove that folder to start another"
                )
        else:
            layout.storage.put_bytes(path, json.dumps(record, indent=1, sort_keys=True).encode())
        curation = Curation(layout, settings, Scorer(model), threads or (os.cpu_count() or 1))
        return curation.run()
