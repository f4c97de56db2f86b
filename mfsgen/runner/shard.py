"""One shard: copy what is already good, run the pipeline's steps over each batch, write.

`process_shard` is what a worker runs. It streams the shard's inputs in batches (the pipeline's
batch size: batched inference), hands each batch to the steps in order
(`mfsgen.common.steps.run_step` records failures and times), and writes the tar, the shard's
parquet and finally its stats (the resume marker), each atomically. Everything a sample contains
is a function of the manifest, the seed and the input position, so shards are byte-identical
whatever the number of workers.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from mfsgen.common.memory import keep_freed_memory
from mfsgen.common.steps import InputRecord, Sample, Step, StepResources, Timers, run_step
from mfsgen.common.storage import Storage
from mfsgen.depth.settings import DEFAULT_BATCH_SIZE
from mfsgen.runner.executors import ShardTask
from mfsgen.runner.pipeline import ResolvedStep
from mfsgen.shards import index as index_stage
from mfsgen.shards.layout import OutputLayout, sample_key
from mfsgen.shards.read import MemberReader, SampleReadError
from mfsgen.shards.record import failure_row
from mfsgen.shards.records import row_counts
from mfsgen.shards.stats import ShardIdentity, ShardStats
from mfsgen.shards.writer import ShardWriter
from mfsgen.sources.listing import InputImage
from mfsgen.synthesis.inpaint_model import PROVIDED_KEY

log = logging.getLogger("mfsgen")

if TYPE_CHECKING:
    from mfsgen.runner.depth_pass import DepthPassInfo
    from mfsgen.runner.inpaint_pass import InpaintClient


@dataclass(frozen=True)
class RunContext:
    """What every shard task needs, typed; small and picklable (the input list is read from disk).

    cache_dirs: the run's caches by purpose (``depth``, ``inpaint``). storage: the storage options
    of the output, the depth cache and every input (`RunPlan.storage`).
    depth_pass: set when a depth pass fills the cache ahead of the workers. inpaint_pass: the
    client of the inpaint pass that serves the model fill from the run's process, when it does.
    """

    out_dir: str
    run_name: str
    seed: int
    samples_per_shard: int
    fingerprint: str
    n_inputs: int
    inputs_sha256: str
    threads: int
    steps: tuple[ResolvedStep, ...]
    cache_dirs: Mapping[str, str]
    storage: Storage
    depth_pass: DepthPassInfo | None = None
    inpaint_pass: InpaintClient | None = None

    @property
    def layout(self) -> OutputLayout:
        return OutputLayout(self.out_dir, self.storage)

    @property
    def batch_size(self) -> int:
        """The first batch size a step asks for (the depth step's), else the default."""
        sizes = [size for step in self.steps if (size := step.step.batch_size(step.settings)) is not None]
        return sizes[0] if sizes else DEFAULT_BATCH_SIZE

    def settings(self) -> dict[str, Any]:
        return {step.name: step.settings for step in self.steps}

    def identity(self, shard: int) -> ShardIdentity:
        start = shard * self.samples_per_shard
        return ShardIdentity(
            shard, (start, min(start + self.samples_per_shard, self.n_inputs)), self.fingerprint, self.inputs_sha256
        )


def inputs_digest(items: Sequence[InputImage]) -> str:
    """SHA-256 of the run's input list. A resumed shard must come from the same collection, not
    just the same images: its backgrounds were drawn from all of it (so a `--limit` trial's shards
    are redone by the full run)."""
    digest = hashlib.sha256()
    for item in items:
        digest.update(f"{item.index}\0{item.root}\0{item.source}\0{item.error}\n".encode())
    return digest.hexdigest()


def sample_seed(seed: int, index: int) -> int:
    """The per-sample seed recorded in the index: ``synthesize(..., rng=seed)`` reproduces it."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def prepare_process(context: RunContext) -> None:
    """Set up a process for the run's shards (idempotent): threads, kept memory."""
    # n_jobs workers × `threads` threads each = the machine's cores (ONNX Runtime gets the same)
    cv2.setNumThreads(context.threads)
    keep_freed_memory()  # every sample allocates the same large arrays again


# This process's resources for the run it works for (a worker serves one run; the run's own
# process may run several one after another): the input list and model sessions, made once.
_process_resources: dict[tuple[str, str, str], StepResources] = {}


def _run_key(context: RunContext) -> tuple[str, str, str]:
    return (context.out_dir, context.fingerprint, context.inputs_sha256)


def adopt_process_resources(context: RunContext, resources: StepResources) -> None:
    """Make ``resources`` (the run's own, with the sessions it loaded at start-up) this process's."""
    _process_resources.clear()
    _process_resources[_run_key(context)] = resources


def process_resources(context: RunContext) -> StepResources:
    """The step resources of this process for ``context``'s run, made on first use."""
    key = _run_key(context)
    if key not in _process_resources:
        _process_resources.clear()  # another run's sessions and input list
        rows = index_stage.read_parquet(context.layout.inputs, store=context.storage).to_pylist()
        _process_resources[key] = StepResources(
            run_name=context.run_name,
            seed=context.seed,
            threads=context.threads,
            inputs=tuple(InputImage(**row) for row in rows),
            settings=context.settings(),
            cache_dirs=context.cache_dirs,
            storage=context.storage,
        )
    return _process_resources[key]


def build_pipeline(steps: Sequence[ResolvedStep], resources: StepResources) -> list[Step]:
    """The pipeline's steps, each built from its settings and the resources."""
    return [step.step.build(step.settings, resources) for step in steps]


class EarlierShard:
    """The samples that succeeded in an earlier pass over a shard and are still intact.

    A sample is copied only if every member still has the size and SHA-256 its row records; one
    that does not (or whose tar is gone) is made again, so corruption is never re-recorded as
    verified. Members are read twice (checked here, copied later) rather than held in memory.
    """

    def __init__(self, layout: OutputLayout, shard: int) -> None:
        table = index_stage.read_table(layout.shard_index(shard), store=layout.storage).to_pylist()
        self.rows: dict[int, dict[str, Any]] = {}
        self.reader = MemberReader(layout.root, layout.storage, sequential=True)
        for row in (r for r in table if r["status"] == index_stage.STATUS_OK):
            try:
                self.reader.read_members(row)
            except SampleReadError as error:
                log.warning("sample %s is missing or corrupt, made again: %s", row["key"], error)
                continue
            self.rows[row["index"]] = row

    def members(self, row: Mapping[str, Any]) -> dict[str, bytes]:
        try:
            return self.reader.read_members(row)
        except SampleReadError as error:  # checked intact moments ago, under the output lock
            raise OSError(f"{row['tar']} changed while its shard was being retried: {error}") from error

    def close(self) -> None:
        self.reader.close()


def encoded_row(sample: Sample, shard: int, context: RunContext) -> dict[str, Any]:
    """The index row of a sample but its member locations: its record's, or its failure's."""
    if sample.failure is not None:
        synthesis = context.settings().get("synthesis")
        return failure_row(sample, shard, context.run_name, None if synthesis is None else synthesis.method)
    assert sample.record is not None  # encode, which gives it, succeeded
    layout = context.layout
    return sample.record.index_row(shard, layout.shard_name(shard), layout.relative)


def _sample(item: InputRecord, manifest_seed: int) -> Sample:
    return Sample(
        item.index, sample_key(item.index), sample_seed(manifest_seed, item.index), item.root, item.source, item.dataset
    )


def _write_batches(
    context: RunContext,
    shard: int,
    steps: Sequence[Step],
    earlier: EarlierShard | None,
    timers: Timers,
    on_progress: Callable[[int], None] | None,
) -> list[dict[str, Any]]:
    """Run the steps over the shard's inputs batch by batch and write the tar; returns the rows."""
    layout, inputs = context.layout, process_resources(context).inputs
    start, stop = context.identity(shard).range
    rows: list[dict[str, Any]] = []
    with ShardWriter(layout.shard_tar(shard), layout.storage) as writer:
        for batch_start in range(start, stop, context.batch_size):
            items = inputs[batch_start : min(batch_start + context.batch_size, stop)]
            copied = {} if earlier is None else {i.index: earlier.rows[i.index] for i in items if i.index in earlier.rows}
            samples = {item.index: _sample(item, context.seed) for item in items if item.index not in copied}
            for step in steps:
                run_step(step, list(samples.values()), timers)
            with timers("write"):
                for item in items:  # in input order: a retried shard is byte-identical to a fresh one
                    if item.index in copied:
                        row = copied[item.index]
                        rows.append({**row, **index_stage.member_columns(writer.add(row["key"], earlier.members(row)))})  # type: ignore[union-attr]
                        continue
                    sample = samples[item.index]
                    row = encoded_row(sample, shard, context)
                    if sample.ok:
                        assert sample.members is not None  # encode gave them
                        row |= index_stage.member_columns(writer.add(sample.key, sample.members))
                    rows.append(row)
            if on_progress is not None:
                on_progress(len(items))
    return rows


def _shard_stats(context: RunContext, shard: int, rows: list[dict[str, Any]], timers: Timers, wall: float) -> ShardStats:
    return ShardStats(
        **vars(context.identity(shard)),
        **row_counts(rows),  # ok, failed, failures, failure_codes: what resume and verify check against the parquet
        seconds={name: round(timers.seconds[name], 6) for name in (*(s.name for s in context.steps), "write")},
        wall_seconds=round(wall, 6),
        tar_bytes=context.storage.size(context.layout.shard_tar(shard)),
    )


def process_shard(context: RunContext, task: ShardTask, on_progress: Callable[[int], None] | None = None) -> ShardStats:
    """Build one shard; returns its stats (also written as the shard's resume marker).

    With ``task.retry_failed``, samples that succeeded in the earlier pass are copied byte for byte
    and only the failed inputs are processed again. ``on_progress(n)`` is called after each batch
    with its count (in a worker process, a picklable callback such as `progress.QueueProgress`).
    """
    started = time.perf_counter()
    prepare_process(context)
    layout, shard = context.layout, task.shard
    resources = process_resources(context)
    provided: dict[str, Any] = {} if context.inpaint_pass is None else {PROVIDED_KEY: context.inpaint_pass}
    if context.depth_pass is not None:
        provided["depth"] = context.depth_pass.source(layout, shard)
    if provided:
        resources = resources.with_provided(provided)
    steps = build_pipeline(context.steps, resources)
    earlier = EarlierShard(layout, shard) if task.retry_failed else None
    # An earlier marker goes first, so that a marker only ever describes the tar and the parquet
    # written before it (object stores cannot replace the three together).
    layout.storage.remove(layout.shard_stats(shard))
    timers = Timers()
    try:
        rows = _write_batches(context, shard, steps, earlier, timers, on_progress)
    finally:
        if earlier is not None:
            earlier.close()
    rows.sort(key=lambda r: r["index"])
    index_stage.write_table(
        index_stage.rows_to_table(rows), layout.shard_index(shard), index_stage.SHARD_INDEX_COMPRESSION, store=layout.storage
    )
    stats = _shard_stats(context, shard, rows, timers, time.perf_counter() - started)
    # Written last (one atomic put): its presence says the tar and the parquet are complete.
    layout.storage.put_bytes(layout.shard_stats(shard), stats.to_json())
    return stats
