"""One shard task: copy what it does not make, run the pipeline's steps over each batch, write.

`process_shard` is what a worker runs, for every way a shard is written: a fresh shard,
``--retry-failed`` and a curation round are one `ShardTask` each ("these samples again, with this
seed rule"). It streams the shard's inputs in batches (the pipeline's batch size: batched
inference), hands what the task makes to the steps in order (`mfsgen.common.steps.run_step`
records failures and times), and writes the tar, the shard's parquet and finally its stats (the
resume marker), each atomically. Everything a sample contains is a function of the manifest, the
seed rule and the input position, so shards are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
import socket
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from mfsgen.common.failures import RunLevelError
from mfsgen.common.memory import keep_freed_memory
from mfsgen.common.software import differences, software
from mfsgen.common.steps import (
    InputRecord,
    Sample,
    ServiceHandle,
    ShardIdentity,
    ShardTask,
    Step,
    StepResources,
    Timers,
    run_step,
)
from mfsgen.common.storage import Storage
from mfsgen.depth.settings import DEFAULT_BATCH_SIZE
from mfsgen.runner.pipeline import ResolvedStep
from mfsgen.shards import index as index_stage
from mfsgen.shards.layout import OutputLayout, sample_key
from mfsgen.shards.read import MemberReader, SampleReadError
from mfsgen.shards.record import failure_row
from mfsgen.shards.records import row_counts
from mfsgen.shards.stats import ShardStats
from mfsgen.shards.writer import ShardWriter
from mfsgen.sources.listing import InputImage

log = logging.getLogger("mfsgen")
# Separates the curation seeds from every other stream drawn from a sample's seed.
_CURATE_STREAM = 3


@dataclass(frozen=True)
class RunContext:
    """What every shard task needs, typed; small and picklable (the input list is read from disk).
    It is also what a step's service sees of the run (`mfsgen.common.steps.ServiceRun`).

    cache_dirs: the run's caches by purpose (``depth``, ``inpaint``). storage: the storage options
    of the output, the depth cache and every input (`RunPlan.storage`). services: the handles of
    the services the run's process started, by name; each gives a shard's steps what they are
    handed (``StepResources.provided``).
    """

    out_dir: str
    run_name: str
    seed: int
    samples_per_shard: int
    fingerprint: str
    n_inputs: int
    inputs_sha256: str
    threads: int
    network_threads: int
    steps: tuple[ResolvedStep, ...]
    cache_dirs: Mapping[str, str]
    storage: Storage
    services: Mapping[str, ServiceHandle] = field(default_factory=dict)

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

    def batches(self, task: ShardTask) -> list[list[InputRecord]]:
        """The inputs ``task`` makes, in the batches its worker runs (those with any)."""
        earlier = EarlierShard(self.layout, task.shard) if task.copies else None
        try:
            return [made for _, made in _windows(self, task, earlier) if made]
        finally:
            if earlier is not None:
                earlier.close()

    def sample(self, item: InputRecord) -> Sample:
        """The sample of ``item`` as a shard task starts it (the run's seed)."""
        return Sample(
            item.index, sample_key(item.index), sample_seed(self.seed, item.index), item.root, item.source, item.dataset
        )

    def marker(self, service: str, shard: int) -> str:
        return self.layout.shard_marker(shard, service)

    def markers(self, service: str) -> list[str]:
        return self.storage.glob(self.layout.shards, f"*_{service}.json")

    def scratch(self, service: str, shard: int | None = None) -> str:
        return self.layout.service_folder(service, shard)

    def clear_scratch(self, service: str, shard: int | None = None) -> None:
        self.layout.remove_written(self.scratch(service, shard))

    def relative(self, path: str) -> str:
        return self.layout.relative(path)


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


def curation_seed(seed: int, round_: int) -> int:
    """The seed of a sample regenerated in curation round ``round_`` (>= 1) from a sample of seed ``seed``."""
    state = np.random.SeedSequence([seed, round_, _CURATE_STREAM]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def prepare_process(context: RunContext) -> None:
    """Set up a process for the run's shards (idempotent): threads, kept memory."""
    # n_jobs workers × `threads` threads each = the machine's cores; ONNX Runtime gets
    # `network_threads` instead, which the manifest fixes (its floats depend on the count)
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
            threads=context.network_threads,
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
    """The shard as an earlier pass wrote it: its rows by input index, and which of its ok samples
    are still intact (``intact``).

    A sample is intact only if every member still has the size and SHA-256 its row records; one
    that is not (or whose tar is gone) is never copied, so corruption is never re-recorded as
    verified. Members are read twice (checked here, copied later) rather than held in memory.
    """

    def __init__(self, layout: OutputLayout, shard: int) -> None:
        table = index_stage.read_table(layout.shard_index(shard), store=layout.storage).to_pylist()
        self.rows: dict[int, dict[str, Any]] = {row["index"]: row for row in table}
        self.intact: set[int] = set()
        self.reader = MemberReader(layout.root, layout.storage, sequential=True)
        for row in (r for r in table if r["status"] == index_stage.STATUS_OK):
            try:
                self.reader.read_members(row)
            except SampleReadError as error:
                log.warning("sample %s is missing or corrupt: %s", row["key"], error)
                continue
            self.intact.add(row["index"])

    def members(self, row: Mapping[str, Any]) -> dict[str, bytes]:
        """The members of an ok row, checked against their SHA-256 (OSError when they do not match)."""
        try:
            return self.reader.read_members(row)
        except SampleReadError as error:
            raise OSError(f"{error} (run `mfsgen verify`)") from error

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


def _makes(task: ShardTask, earlier: EarlierShard | None, index: int) -> bool:
    """Whether ``task`` makes input ``index`` (else it copies the earlier shard's row)."""
    if task.redo == "all":
        return True
    if task.redo == "failed":
        assert earlier is not None  # a task that copies reads the shard
        return index not in earlier.intact
    return index in task.redo


def _windows(
    context: RunContext, task: ShardTask, earlier: EarlierShard | None
) -> Iterator[tuple[Sequence[InputRecord], list[InputRecord]]]:
    """The shard's inputs in batches of ``context.batch_size`` consecutive inputs, each with those
    the task makes: the same batches for the worker and for a service working ahead of it."""
    inputs = process_resources(context).inputs
    start, stop = context.identity(task.shard).range
    for batch_start in range(start, stop, context.batch_size):
        items = inputs[batch_start : min(batch_start + context.batch_size, stop)]
        yield items, [item for item in items if _makes(task, earlier, item.index)]


def _start(context: RunContext, task: ShardTask, earlier: EarlierShard | None, item: InputRecord) -> Sample:
    """The sample of ``item`` with the task's seed rule (see `ShardTask.round`)."""
    sample = context.sample(item)
    if task.round:
        assert earlier is not None  # a curation round copies what it does not make
        sample.seed, sample.curate_round = curation_seed(earlier.rows[item.index]["seed"], task.round), task.round
    return sample


def _write(
    context: RunContext,
    task: ShardTask,
    earlier: EarlierShard | None,
    writer: ShardWriter,
    item: InputRecord,
    sample: Sample | None,
) -> dict[str, Any]:
    """Write one input's members (made, or copied from the earlier shard); returns its row."""
    if sample is None or (not sample.ok and task.round):  # a curation sample that fails again keeps what it had
        if sample is not None:
            log.warning("curate: sample %s could not be made again (%s); it stays as it was", sample.key, sample.failure)
        assert earlier is not None  # only a task that copies leaves an input unmade
        row = earlier.rows[item.index]
        if row["status"] != index_stage.STATUS_OK:
            return row
        return {**row, **index_stage.member_columns(writer.add(row["key"], earlier.members(row)))}
    row = encoded_row(sample, task.shard, context)
    if not sample.ok:
        return row
    assert sample.members is not None  # encode gave them
    if task.round:  # the sample's record has its round (`Sample.curate_round`) in the json too
        row |= {"curate_round": task.round}
    return row | index_stage.member_columns(writer.add(sample.key, sample.members))


def _write_batches(
    context: RunContext,
    task: ShardTask,
    steps: Sequence[Step],
    earlier: EarlierShard | None,
    timers: Timers,
    on_progress: Callable[[int], None] | None,
    tar: str,
) -> list[dict[str, Any]]:
    """Run the steps over the inputs the task makes, batch by batch, and write the tar; returns the rows."""
    rows: list[dict[str, Any]] = []
    with ShardWriter(tar, context.storage) as writer:
        for items, made in _windows(context, task, earlier):
            samples = [_start(context, task, earlier, item) for item in made]
            for step in steps:
                run_step(step, samples, timers)
            by_index = {sample.index: sample for sample in samples}
            with timers("write"):
                for item in items:  # in input order: a retried shard is byte-identical to a fresh one
                    rows.append(_write(context, task, earlier, writer, item, by_index.get(item.index)))
            if on_progress is not None:
                on_progress(len(items))
    return rows


def _shard_stats(
    context: RunContext, shard: int, rows: list[dict[str, Any]], timers: Timers, wall: float, tar: str
) -> ShardStats:
    return ShardStats(
        **vars(context.identity(shard)),
        **row_counts(rows),  # ok, failed, failures, failure_codes: what resume and verify check against the parquet
        seconds={name: round(timers.seconds[name], 6) for name in (*(s.name for s in context.steps), "write")},
        wall_seconds=round(wall, 6),
        tar_bytes=context.storage.size(tar),
    )


def _targets(layout: OutputLayout, task: ShardTask) -> tuple[str, str, str]:
    """Where the task writes its tar, parquet and stats: the shard's own files, or a curation
    round's staging folder (``curate/round<R>/``)."""
    if task.round:
        return tuple(layout.curate_file(task.round, task.shard, suffix) for suffix in (".tar", ".parquet", "_stats.json"))  # type: ignore[return-value]
    return layout.shard_tar(task.shard), layout.shard_index(task.shard), layout.shard_stats(task.shard)


@dataclass(frozen=True)
class RemoteShardCall:
    """`process_shard` for workers that may be on other machines: the context travels as pickled
    bytes that the task loads itself, after comparing its software with the run's. A worker that
    joins after `mfsgen.runner.executors.workers.check_workers` (an autoscaled node) and runs
    other software, or lacks the module a step comes from, then stops the run with one line
    naming it, not with the backend's traceback while it unpacks the task."""

    software: Mapping[str, str]
    context: bytes

    @classmethod
    def of(cls, context: RunContext) -> RemoteShardCall:
        return cls(software(), pickle.dumps(context))

    def __call__(self, task: ShardTask, on_progress: Callable[[int], None] | None = None) -> ShardStats:
        where = socket.gethostname()
        if skew := differences(self.software, software()):
            raise RunLevelError(
                f"the worker on {where} has other software than the run ({'; '.join(skew)}): "
                "its shards may differ from the run's in bytes"
            )
        try:
            context = pickle.loads(self.context)
        except Exception as error:  # an import, attribute or pickling error: named, as check_workers names it
            raise RunLevelError(
                f"the worker on {where} cannot load the run's steps ({type(error).__name__}: {error}): install their module there"
            ) from error
        return process_shard(context, task, on_progress)


def process_shard(context: RunContext, task: ShardTask, on_progress: Callable[[int], None] | None = None) -> ShardStats:
    """Write one shard task; returns the shard's stats (also written as its resume marker).

    The inputs the task does not make (`ShardTask.redo`) are copied from the earlier shard byte
    for byte. ``on_progress(n)`` is called after each batch with its count (in a worker process, a
    picklable callback such as `progress.QueueProgress`).
    """
    started = time.perf_counter()
    prepare_process(context)
    layout, shard = context.layout, task.shard
    resources = process_resources(context)
    if context.services:
        resources = resources.with_provided({name: handle.for_shard(context, shard) for name, handle in context.services.items()})
    steps = build_pipeline(context.steps, resources)
    earlier = EarlierShard(layout, shard) if task.copies else None
    tar, parquet, marker = _targets(layout, task)
    # An earlier marker goes first, so that a marker only ever describes the tar and the parquet
    # written before it (object stores cannot replace the three together).
    layout.storage.remove(marker)
    timers = Timers()
    try:
        rows = _write_batches(context, task, steps, earlier, timers, on_progress, tar)
    finally:
        if earlier is not None:
            earlier.close()
    rows.sort(key=lambda r: r["index"])
    index_stage.write_table(index_stage.rows_to_table(rows), parquet, index_stage.SHARD_INDEX_COMPRESSION, store=layout.storage)
    stats = _shard_stats(context, shard, rows, timers, time.perf_counter() - started, tar)
    if task.round:  # a curation round keeps the run's figures of the shard (its counts, its seconds): only the tar changed
        stats = replace(ShardStats.from_json(layout.storage.read_text(layout.shard_stats(shard))), tar_bytes=stats.tar_bytes)
    # Written last (one atomic put): its presence says the tar and the parquet are complete.
    layout.storage.put_bytes(marker, stats.to_json())
    return stats
