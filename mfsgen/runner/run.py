"""The runner: plan shards, skip the complete ones, run the rest through an executor, merge the index.

``run`` is four parts: plan (what the run is, before anything is read or written), prepare (what
the steps load at start-up and their services, the input list, the run's files, which shards to
do), execute (the executor, with the steps' services started around it) and finalise (the merged
index, the summary, the dataset card). The runner names no step: what it needs from one, the
step declares (`mfsgen.common.steps.Step`).
A shard is complete when its stats (written last) record this manifest's fingerprint, the same
input range and the same input list. Everything else is redone from scratch, under temporary
names, so a run killed at any point and started again ends with the same index and member bytes as
an uninterrupted one.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from mfsgen.common import storage
from mfsgen.common.atomic import LinkedFileError, open_in_place
from mfsgen.common.failures import RunLevelError
from mfsgen.common.jsonio import load_json
from mfsgen.common.locking import lock_exclusively
from mfsgen.common.progress import Bar, progress_bar
from mfsgen.common.steps import Service, ServiceError, ServiceHandle, ServiceSetup, ShardTask, StartUpError, StepResources
from mfsgen.common.storage import Storage
from mfsgen.common.yamlio import YamlError, load_yaml
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner import safety
from mfsgen.runner.early import (
    changed_inputs_warning,
    first_shard_warnings,
    glob_hint,
    listing_warnings,
    shard_size_warning,
    worker_count_warning,
)
from mfsgen.runner.errors import RunError
from mfsgen.runner.executors import (
    Executor,
    ExecutorError,
    WorkerSetup,
    effective_jobs,
    make_executor,
    network_threads,
    usable_cores,
)
from mfsgen.runner.executors.workers import check_workers
from mfsgen.runner.manifest import ResolvedManifest
from mfsgen.runner.shard import (
    RemoteShardCall,
    RunContext,
    adopt_process_resources,
    inputs_digest,
    prepare_process,
    process_shard,
)
from mfsgen.shards import index as index_stage
from mfsgen.shards.card import write_dataset_card
from mfsgen.shards.layout import RESOLVED_MANIFEST, OutputLayout
from mfsgen.shards.records import complete_shard
from mfsgen.shards.stats import ShardStats
from mfsgen.sources.listing import InputImage, dataset_name, list_inputs
from mfsgen.sources.recipes import RECIPES

log = logging.getLogger("mfsgen")


@dataclass(frozen=True)
class RunPlan:
    """What a run is, before anything is read or written."""

    manifest: ResolvedManifest
    layout: OutputLayout
    threads: int  # OpenCV's, per worker
    network_threads: int  # ONNX Runtime's, per process: `network_threads`
    fingerprint: str
    executor: Executor[ShardStats]

    @property
    def out(self) -> str:
        return self.layout.root

    @property
    def storage(self) -> Storage:
        """The run's storage options (`run_storage`), carried by its layout."""
        return self.layout.storage

    @property
    def cache_dirs(self) -> dict[str, str]:
        """The run's caches by purpose (`cache_dirs`)."""
        return cache_dirs(self.manifest, self.layout)

    @property
    def shared_caches(self) -> dict[str, str]:
        """The caches a step keeps outside OUT, shared by runs (``depth.cache_dir``), by purpose."""
        return {
            purpose: folder
            for step in self.manifest.steps
            for purpose, folder in step.step.caches(step.settings).items()
            if folder is not None
        }

    def context(self, inputs: Sequence[InputImage]) -> RunContext:
        """What every shard task of this run needs, for its input list."""
        manifest = self.manifest
        return RunContext(
            out_dir=self.out,
            run_name=manifest.name,
            seed=manifest.seed,
            samples_per_shard=manifest.output.samples_per_shard,
            fingerprint=self.fingerprint,
            n_inputs=len(inputs),
            inputs_sha256=inputs_digest(inputs),
            threads=self.threads,
            network_threads=self.network_threads,
            steps=manifest.steps,
            cache_dirs=self.cache_dirs,
            storage=self.storage,
        )


def run_storage(manifest: ResolvedManifest, out: str) -> Storage:
    """The run's storage: the fsspec options of the output ``out`` (and the depth cache) and of
    each input, by prefix (docs/ARCHITECTURE.md, "Object storage and clusters")."""
    options = manifest.output.storage_options
    prefixes: list[tuple[str, dict[str, Any] | None]] = [(out, options)]
    for step in manifest.steps:  # caches outside OUT (depth.cache_dir) take the output's options
        prefixes += [(folder, options) for folder in step.step.caches(step.settings).values() if folder]
    for source in manifest.inputs:
        for key in ("path", "root"):
            if key in source:
                prefixes.append((source[key], source.get("storage_options")))
    return Storage.of(prefixes)


@dataclass
class Prepared:
    """A prepared run: its shard context, this process's resources, what to do and what is done."""

    context: RunContext
    resources: StepResources
    services: list[Service]
    datasets: dict[str, dict[str, Any]]
    tasks: list[ShardTask] = field(default_factory=list)
    done: list[ShardStats] = field(default_factory=list)


def cache_dirs(manifest: ResolvedManifest, layout: OutputLayout) -> dict[str, str]:
    """The caches of a run of ``manifest`` into ``layout``'s folder by purpose, as its steps
    declare them (`Step.caches`: ``depth`` maps in ``depth.cache_dir``, else OUT/depth_cache;
    views a model fill made)."""
    return {
        purpose: folder or layout.cache(purpose)
        for step in manifest.steps
        for purpose, folder in step.step.caches(step.settings).items()
    }


def plan(manifest: ResolvedManifest, out_dir: str | Path | None = None, n_jobs: int | None = None) -> RunPlan:
    """The run of ``manifest`` with the command line's output folder and workers."""
    if out_dir is not None:
        manifest = manifest.with_output(str(out_dir))
    out = manifest.output.dir
    if out is None:
        raise RunError("output.dir is not set: give it in the manifest or with --out")
    if n_jobs is not None:
        manifest = manifest.with_executor(n_jobs=n_jobs)
    jobs = effective_jobs(manifest.executor)
    threads = manifest.executor.threads or max(1, usable_cores() // jobs)
    root = storage.absolute(out)
    # one Storage per run: the context hands it to every worker, the layout to every output file
    layout = OutputLayout(root, run_storage(manifest, root))
    try:
        executor = make_executor(manifest.executor, threads, WorkerSetup(os.getpid()))
    except ExecutorError as error:
        raise RunError(str(error)) from error
    fingerprint = manifest_module.fingerprint(manifest)
    return RunPlan(manifest, layout, threads, network_threads(manifest.executor), fingerprint, executor)


def run(
    manifest: ResolvedManifest,
    *,
    out_dir: str | Path | None = None,
    n_jobs: int | None = None,
    limit: int | None = None,
    overwrite: bool = False,
    retry_failed: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run a validated manifest (see `mfsgen.runner.manifest.load`); returns the run summary.

    Raises RunError for run-level problems; per-image problems become failure rows.
    """
    started = time.perf_counter()
    run_plan = plan(manifest, out_dir, n_jobs)
    safety.check_output(run_plan.manifest.inputs, run_plan.layout)
    if not overwrite:  # before the lock, so that a folder refused gets no .lock (--overwrite refuses it too)
        safety.check_owned(run_plan.layout)
    with locked_output(run_plan.layout):
        if overwrite:
            safety.clear_output(run_plan.layout)
        prepared = prepare(run_plan, limit, retry_failed)
        results = list(prepared.done)
        failed = sum(s.failed for s in results)  # kept as it grows: a sum per shard is quadratic in shards
        bar = progress_bar(prepared.context.n_inputs, sum(s.size for s in prepared.done), enabled=progress)
        with bar:
            for stats in execute(run_plan, prepared, bar):
                if len(results) == len(prepared.done):  # the first this run made
                    _warn_of_first_shard(run_plan, prepared, stats)
                results.append(stats)
                failed += stats.failed
                bar.set_postfix(failed=failed)
        summary = finalise(run_plan, prepared, results, time.perf_counter() - started)
    check_failures(summary, run_plan.manifest.output.max_failed_fraction)
    return summary


def _warn_of_first_shard(run_plan: RunPlan, prepared: Prepared, stats: ShardStats) -> None:
    """Log what the first shard this run made shows of the whole run (`first_shard_warnings`),
    while the inputs in no finished shard are still to do."""
    remaining = prepared.context.n_inputs - sum(done.size for done in prepared.done) - stats.size
    for warning in first_shard_warnings(run_plan.layout, stats, remaining):
        log.warning(warning)


class TooManyFailures(RunError):
    """A finished run whose share of failed inputs is above the manifest's bound; ``summary``
    is its summary (the outputs are written: a rerun, or ``--retry-failed``, resumes)."""

    def __init__(self, message: str, summary: dict[str, Any]) -> None:
        super().__init__(message)
        self.summary = summary


def check_failures(summary: dict[str, Any], max_failed_fraction: float | None) -> None:
    """Raise TooManyFailures when more than ``max_failed_fraction`` of the inputs failed
    (``output.max_failed_fraction``; None: when every input failed)."""
    images, failed = summary["images"], summary["failed"]
    too_many = (failed == images > 0) if max_failed_fraction is None else failed > max_failed_fraction * images
    if not too_many:
        return
    codes = ", ".join(f"{code} ({count})" for code, count in list(summary["failures_by_code"].items())[:3])
    bound = "every input failed" if failed == images else f"more than output.max_failed_fraction {max_failed_fraction:g} failed"
    raise TooManyFailures(
        f"{failed} of {images} inputs failed ({100 * failed / images:.0f} %): {bound}; most common: {codes}; "
        f"each row's error is in {summary['index']} (`mfsgen stats {summary['output']}`)",
        summary,
    )


@contextmanager
def locked_output(layout: OutputLayout) -> Iterator[None]:
    """Refuse two runs writing the same local output folder at once.

    Object stores have no lock: one run per output prefix at a time is the user's responsibility
    (docs/ARCHITECTURE.md, "Object storage and clusters").
    """
    if not layout.is_local:
        yield
        return
    created = not os.path.lexists(layout.root)
    layout.storage.makedirs(layout.root)
    try:  # never truncated, never through a link: a planted `.lock -> ~/.bashrc` is refused
        descriptor = open_in_place(Path(layout.lock), os.O_RDWR, "the output's lock")
    except LinkedFileError as error:
        raise safety.UnsafeOutputError(str(error)) from error
    with open(descriptor, "rb") as handle:
        try:
            unlockable = lock_exclusively(handle.fileno())
        except BlockingIOError as error:
            # run, curate and merge take this lock: the message cannot know which one holds it
            raise RunError(f"another mfsgen run, curate or merge is writing {layout.root}") from error
        if unlockable is not None:
            log.warning(
                "%s cannot be locked on its file system (%s): two runs, curates or merges into it at once are "
                "not refused there; run one at a time",
                layout.root,
                unlockable,
            )
        safety.check_links(layout)  # under the lock: no other run is making folders there
        try:
            yield
        except BaseException:
            if created:  # refused before it wrote anything (a model that does not load): no folder left behind
                safety.remove_if_only_lock(layout)
            raise


def start_up(run_plan: RunPlan, resources: StepResources) -> list[Service]:
    """What each step loads in this process (`Step.start_up`: binding a spec to its graph and
    verifying a zoo model's SHA-256 fail here, before any image is read, not once per worker), then
    each step's service (`Step.service`), in pipeline order. Raises RunError."""
    manifest, executor = run_plan.manifest, run_plan.executor
    setup = ServiceSetup(
        executor.jobs, executor.remote, executor.workers, manifest.executor.service_modes(), executor.network_host
    )
    services: list[Service] = []
    try:
        for step in manifest.steps:
            step.step.start_up(step.settings, resources)
        for step in manifest.steps:
            service = step.step.service(step.settings, resources, setup)
            if service is not None:
                if service.name in {other.name for other in services}:
                    raise ServiceError(f"{step.name}: a second service named {service.name!r}")
                services.append(service)
    except (StartUpError, ServiceError) as error:
        raise RunError(str(error)) from error
    if not executor.in_process:
        resources.release()  # workers load their own; free this copy (GPU memory): services keep what they use
    return services


def _list_inputs(run_plan: RunPlan, limit: int | None) -> list[InputImage]:
    inputs = list_inputs(list(run_plan.manifest.inputs), store=run_plan.storage)
    if limit is not None:
        inputs = inputs[:limit]
    if not inputs:
        globs = "".join(glob_hint(src["glob"], str(src["path"])) for src in run_plan.manifest.inputs if "glob" in src)
        raise RunError(f"the manifest's inputs list no images{globs} (`mfsgen validate MANIFEST` says why of each input)")
    if limit is not None and run_plan.storage.exists(run_plan.layout.index):
        finished = index_stage.read_table(run_plan.layout.index, store=run_plan.storage).num_rows
        if finished != len(inputs):
            # its shards would be remade for the shorter input list, then its index replaced
            raise RunError(
                f"{run_plan.out} holds a finished run of {finished} images; a --limit {limit} trial "
                f"({len(inputs)} images) would replace its shards and index: rerun with "
                "--overwrite to replace it, or choose another --out"
            )
    return inputs


def _write_run_files(run_plan: RunPlan, inputs: list[InputImage], limit: int | None, models: Mapping[str, str]) -> None:
    """run.json (the fingerprint, the networks' threads and files' SHA-256 (``models``), and a
    --limit trial's limit, after which the run of all the inputs makes the trial's shards again
    without a warning), the resolved manifest and the input list; stale temporaries go."""
    layout = run_plan.layout
    recorded = {"fingerprint": run_plan.fingerprint, "network_threads": run_plan.network_threads}
    recorded |= {"models": dict(models)} if models else {}
    recorded |= {} if limit is None else {"limit": limit}
    layout.storage.put_bytes(layout.run_marker, json.dumps(recorded).encode())
    layout.storage.put_bytes(layout.resolved_manifest, manifest_module.dump(run_plan.manifest).encode())
    columns = ("index", "root", "source", "dataset", "error", "error_code")
    rows = [{column: getattr(item, column) for column in columns} for item in inputs]
    index_stage.write_table(pa.Table.from_pylist(rows), layout.inputs, store=layout.storage)
    layout.storage.makedirs(layout.shards)
    safety.remove_temporaries(layout)  # left by a killed run or a full disk; never visible to readers


def _recorded_run(layout: OutputLayout) -> dict[str, Any]:
    """What run.json records; RunError for a run.json that is no record mfsgen writes."""
    try:
        recorded = load_json(layout.storage.read_text(layout.run_marker))
    except ValueError as error:
        recorded = error
    if not isinstance(recorded, dict):
        raise RunError(
            f"{layout.run_marker} is not a run record mfsgen writes ({recorded}); "
            "rerun with --overwrite to replace the run, or choose another --out"
        )
    return recorded


def resume_problem(recorded: Mapping[str, Any], manifest: ResolvedManifest, threads: int, layout: OutputLayout) -> str | None:
    """Why a run of ``manifest`` whose networks get ``threads`` ONNX Runtime threads
    (`network_threads`) may not go on with the run in ``layout`` that run.json ``recorded``
    describes; None when it may. The thread count is not in the fingerprint (that would change
    every existing run's records), but a network's floats depend on it, so a resume must keep it;
    a run.json written before it was recorded there says nothing of it. Another manifest is
    named by the keys it changes (against the folder's manifest.resolved.yaml), so that an edit
    made since the first run can be undone to resume it."""
    if recorded.get("fingerprint") != manifest_module.fingerprint(manifest):
        try:  # a manifest's checks: the folder may be someone else's, its record nested aliases
            recorded_manifest = load_yaml(layout.storage.read_text(layout.resolved_manifest), RESOLVED_MANIFEST)
            changed = manifest_module.changes(recorded_manifest, manifest)
        except (OSError, ValueError, YamlError):  # no record, or a damaged one: the refusal alone
            changed = ""
        return f"holds a run of a different manifest ({changed})" if changed else "holds a run of a different manifest"
    started = recorded.get("network_threads", threads)
    if not isinstance(started, int) or isinstance(started, bool):
        return f"holds a run.json whose network_threads is {started!r}, not a count: not one mfsgen wrote"
    if started != threads:
        return (
            f"holds a run whose networks ran on {started} ONNX Runtime thread(s), and this one's would on {threads}: "
            f"a network's floats depend on the count, so its samples would differ; set executor.threads: {started} to resume it"
        )
    return None


def models_problem(recorded: Mapping[str, Any], models: Mapping[str, str]) -> str | None:
    """Why a run whose steps loaded networks of these file digests (``models``: purpose ->
    SHA-256, `StepResources.model_digests`) may not go on with the run that run.json
    ``recorded``: a model file replaced at the path the manifest names (a new export, another
    checkpoint) would mix two networks' samples in one dataset. None when it may (a run.json
    written before digests were recorded says nothing of them)."""
    before = recorded.get("models")
    if not isinstance(before, dict):
        return None
    changed = [name for name in sorted(set(before) | set(models)) if before.get(name) != models.get(name)]
    if not changed:
        return None
    name = changed[0]
    was, now = (str(digest)[:12] if digest else "none" for digest in (before.get(name), models.get(name)))
    return (
        f"holds a run whose {name} network was the file of SHA-256 {was}..., and the one loaded now is {now}...: the file "
        "at the path the manifest names changed, and the samples would mix two networks; put the run's file back"
    )


def settings_warnings(manifest: ResolvedManifest) -> list[str]:
    """What the run's settings alone show to be likely a mistake (`mfsgen validate` prints it
    too): input keys their kind of input ignores, each step's `Step.warnings` of its settings."""
    steps = [warning for entry in manifest.steps for warning in entry.step.warnings(entry.settings)]
    return manifest_module.ignored_input_keys(manifest.inputs) + steps


def prepare(run_plan: RunPlan, limit: int | None, retry_failed: bool) -> Prepared:
    """Check the folder, load the model, list the inputs, write the run's files, and sort the
    shards into those to do and those complete."""
    layout, manifest = run_plan.layout, run_plan.manifest
    recorded = _recorded_run(layout) if layout.storage.exists(layout.run_marker) else {}
    if recorded:
        problem = resume_problem(recorded, manifest, run_plan.network_threads, layout)
        if problem is not None:
            raise RunError(f"{run_plan.out} {problem}; rerun with --overwrite to replace it, or choose another --out")
    settings = {step.name: step.settings for step in manifest.steps}
    resources = StepResources(
        run_name=manifest.name,
        seed=manifest.seed,
        threads=run_plan.network_threads,
        inputs=(),
        settings=settings,
        cache_dirs=run_plan.cache_dirs,
        storage=run_plan.storage,
    )
    for purpose, folder in run_plan.shared_caches.items():
        safety.check_shared_cache(folder, purpose, run_plan.out)
    services = start_up(run_plan, resources)
    problem = models_problem(recorded, resources.model_digests)
    if problem is not None:
        raise RunError(f"{run_plan.out} {problem}, rerun with --overwrite to replace the run, or choose another --out")
    inputs = _list_inputs(run_plan, limit)
    context = run_plan.context(inputs)
    tasks, done = _sort_shards(context, retry_failed)
    _check_listed(manifest, inputs, tasks, context.samples_per_shard)
    for warning in (
        shard_size_warning(len(inputs), manifest.output.samples_per_shard, run_plan.executor.jobs),
        changed_inputs_warning(layout, inputs, manifest.output.samples_per_shard, after_trial="limit" in recorded),
        *listing_warnings(manifest.inputs, inputs),
        worker_count_warning(run_plan.executor.jobs, run_plan.executor.remote, usable_cores()),
        *settings_warnings(manifest),
    ):
        if warning is not None:
            log.warning(warning)
    datasets = _dataset_counts(list(manifest.inputs), inputs, limited=limit is not None)
    _write_run_files(run_plan, inputs, limit, resources.model_digests)
    resources.inputs = tuple(inputs)
    adopt_process_resources(context, resources)
    prepared = Prepared(context, resources, services, datasets, tasks, done)
    log.info(
        "%d shards: %d complete, %d to do", len(prepared.tasks) + len(prepared.done), len(prepared.done), len(prepared.tasks)
    )
    return prepared


def _sort_shards(context: RunContext, retry_failed: bool) -> tuple[list[ShardTask], list[ShardStats]]:
    """The shards to make (all, or a --retry-failed's failed samples) and the stats of those complete."""
    tasks: list[ShardTask] = []
    done: list[ShardStats] = []
    for shard in range(math.ceil(context.n_inputs / context.samples_per_shard)):
        stats = shard_is_complete(context, shard)
        if stats is not None and not (retry_failed and stats.failed):
            done.append(stats)
        elif stats is not None or (retry_failed and _rewrite_began(context, shard)):
            tasks.append(ShardTask(shard, redo="failed"))
        else:
            tasks.append(ShardTask(shard, redo="all"))
    return tasks, done


def _check_listed(
    manifest: ResolvedManifest, inputs: Sequence[InputImage], tasks: Sequence[ShardTask], samples_per_shard: int
) -> None:
    """Each step's check of the inputs the run will make (`Step.check_inputs`: a precomputed pattern
    relative to the wrong folder), before anything is written: `start_up` ran before they were
    listed. Only the shards to do: a resumed run whose complete shards' maps were since deleted
    reads none of them."""
    todo = [item for task in tasks for item in inputs[task.shard * samples_per_shard : (task.shard + 1) * samples_per_shard]]
    try:
        for step in manifest.steps:
            step.step.check_inputs(step.settings, todo)
    except StartUpError as error:
        raise RunError(str(error)) from error


def _rewrite_began(context: RunContext, shard: int) -> bool:
    """Whether the shard, without its marker, still has a parquet of one row per input of its range
    that matches its digest: a --retry-failed killed while it rewrote the shard (which removes the
    marker first). Its intact samples are copied then, as the killed task began to, not made
    anew: made again, a good sample may draw a background that the retry has made readable."""
    try:
        table = index_stage.read_table(context.layout.shard_index(shard), store=context.layout.storage)
    except (OSError, ValueError, pa.ArrowException):
        return False
    start, stop = context.identity(shard).range
    return index_stage.digest_problem(table) is None and sorted(table.column("index").to_pylist()) == list(range(start, stop))


def shard_is_complete(context: RunContext, shard: int) -> ShardStats | None:
    """The shard's stats when it is this run's and complete (`mfsgen.shards.records.complete_shard`:
    its tar of the recorded size, its parquet's rows matching their digest and the stats' counts);
    every other shard is made again from scratch."""
    identity = context.identity(shard)
    expected = {"fingerprint": identity.fingerprint, "range": list(identity.range), "inputs_sha256": identity.inputs_sha256}
    stats = complete_shard(context.layout, shard, expected)
    return None if stats is None else ShardStats.from_mapping(stats)


def execute(run_plan: RunPlan, prepared: Prepared, bar: Bar) -> Iterator[ShardStats]:
    """Run the shard tasks through the plan's executor, the steps' services started around it;
    yields each shard's stats as it completes. With no task the services still start and stop: a
    run killed once its last shard was written left their transit files (the depth pass's maps).

    The bar moves per batch where the executor carries workers' progress (this process, local
    pools), per shard elsewhere (Dask, whose workers may be on other machines).
    """
    executor = run_plan.executor
    started: list[Service] = []
    completed = False
    try:
        if prepared.tasks:  # before any service works on the shards' images
            # a worker per task at most: --n-jobs 100000 for 6 shards started that many processes
            executor.jobs = min(executor.jobs, len(prepared.tasks))
            check_workers(executor, prepared.context, prepared.resources.inputs)
        handles: dict[str, ServiceHandle] = {}
        tasks: Iterable[ShardTask] = prepared.tasks
        for service in prepared.services:
            handle = service.start(replace(prepared.context, services=dict(handles)))  # those started before it
            started.append(service)
            if handle is not None:
                handles[service.name] = handle
            tasks = service.tasks(tasks)  # a service may hand a task on once it is ready for it
        context = replace(prepared.context, services=handles)
        executor.setup = WorkerSetup(os.getpid(), prepare_process, (context,))
        if prepared.tasks:
            with executor:
                call = RemoteShardCall.of(context) if executor.remote else functools.partial(process_shard, context)
                for stats in executor.run(call, tasks, bar.update):
                    for service in prepared.services:
                        service.shard_done(stats.shard)
                    if not executor.reports_batches:
                        bar.update(stats.size)
                    yield stats
        completed = True
    except (ExecutorError, RunLevelError) as error:
        raise RunError(str(error)) from error
    finally:
        for service in reversed(started):  # however the tasks ended
            service.stop(completed)
        executor.stop()  # what check_workers or a service connected before the executor's block (Ray)
        if not completed and not executor.remote:  # its workers are gone: what they were writing is nobody's
            safety.remove_temporaries(run_plan.layout)


def finalise(run_plan: RunPlan, prepared: Prepared, results: list[ShardStats], seconds: float) -> dict[str, Any]:
    """Merge the shard indexes, write the summary and the dataset card; returns the summary."""
    layout, manifest = run_plan.layout, run_plan.manifest
    shards = len(prepared.tasks) + len(prepared.done)
    safety.remove_temporaries(layout)  # those of workers killed mid-shard (their retries finished)
    table = index_stage.merge([layout.shard_index(shard) for shard in range(shards)], layout.index, store=layout.storage)
    summary = _summary(results, table, prepared.tasks, seconds, run_plan.out)
    summary["datasets"] = prepared.datasets
    summary |= {service.name: service.summary() for service in prepared.services}
    kept = _kept_summary(layout, summary, prepared.tasks)
    layout.storage.put_bytes(layout.summary, json.dumps(kept, indent=1).encode())
    write_dataset_card(run_plan.out, kept, manifest_module.redacted(manifest), store=layout.storage)
    return summary


# What summary.json says of the samples (not of a run's speed): a rerun that processed nothing
# keeps an earlier summary only when these agree with the shards.
_SHARD_COUNTS = ("images", "ok", "failed", "failures_by_stage", "failures_by_code", "failures_by_reason", "shards", "datasets")


def _kept_summary(layout: OutputLayout, summary: dict[str, Any], tasks: list[ShardTask]) -> dict[str, Any]:
    """What summary.json keeps: a rerun that processed nothing keeps the statistics of the run that
    made the shards (its time, speed, stage seconds) and is recorded under ``reruns``."""
    if tasks:
        return summary
    try:
        earlier = load_json(layout.storage.read_text(layout.summary))
    except (OSError, ValueError):
        return summary
    if not isinstance(earlier, dict) or not isinstance(earlier.get("reruns", []), list):
        return summary  # no summary mfsgen wrote: this run's own stands
    if any(earlier.get(key) != summary[key] for key in _SHARD_COUNTS):
        # the run that made these shards was stopped before its summary (a --retry-failed
        # interrupted in its merge): the earlier one counts other samples
        return summary
    rerun = {"seconds": summary["seconds"], "shards": summary["shards"], "shards_processed": 0}
    return {**earlier, "reruns": [*earlier.get("reruns", []), rerun]}


def _dataset_counts(sources: list[dict[str, Any]], inputs: list[InputImage], limited: bool) -> dict[str, dict[str, Any]]:
    """Images per dataset, beside the paper's count for recipes; warns when a recipe's root looks
    incomplete (a partial download lists far fewer images than the paper converted)."""
    counts = Counter(item.dataset for item in inputs)
    # what the listing already rules out is no image (DIW's CSV names files a partial download lacks)
    found = Counter(item.dataset for item in inputs if item.error_code is None)
    datasets = {}
    for source in sources:
        name = dataset_name(source)
        recipe = RECIPES.get(source.get("recipe", ""))
        paper = recipe.paper_count if recipe else None
        datasets[name] = {"images": counts.get(name, 0), "paper_count": paper}
        if recipe is not None and paper and not limited and found.get(name, 0) < 0.99 * paper:
            ruled_out = counts.get(name, 0) - found.get(name, 0)
            log.warning(
                "recipe %s listed %d images under %s%s; the paper's collection has %d: is the dataset complete?",
                recipe.name,
                found.get(name, 0),
                source["path"],
                f" (and {ruled_out} entries the listing rules out, list.missing...)" if ruled_out else "",
                paper,
            )
    return datasets


def _summary(results: list[ShardStats], table: pa.Table, tasks: list[ShardTask], seconds: float, out: str) -> dict[str, Any]:
    failures: Counter[str] = Counter()
    codes: Counter[str] = Counter()
    stage_seconds: Counter[str] = Counter()
    for stats in results:
        failures.update(stats.failures)
        codes.update(stats.failure_codes)
    done_now = {task.shard for task in tasks}
    processed = [s for s in results if s.shard in done_now]
    for stats in processed:
        stage_seconds.update(stats.seconds)
    processed_images = sum(s.size for s in processed)
    by_stage: Counter[str] = Counter()
    for reason, count in failures.items():
        by_stage[reason.split(":", 1)[0]] += count
    return {
        "output": out,
        "index": OutputLayout(out).index,
        "images": table.num_rows,
        "ok": sum(s.ok for s in results),
        "failed": sum(s.failed for s in results),
        "failures_by_stage": dict(by_stage.most_common()),
        "failures_by_code": dict(codes.most_common()),
        "failures_by_reason": dict(failures.most_common()),
        "failure_examples": _failure_examples(table),
        "shards": len(results),
        "shards_processed": len(processed),
        "seconds": round(seconds, 3),
        "images_per_second": round(processed_images / seconds, 3) if processed_images else None,
        "stage_seconds": {k: round(v, 3) for k, v in stage_seconds.items()},
    }


def _failure_examples(table: pa.Table) -> dict[str, str]:
    """The first failure row of each code, in input order: ``{code: "source: error"}``."""
    failed = table.filter(pc.equal(table["status"], "failed")).select(["error_code", "source", "error"])
    examples: dict[str, str] = {}
    for row in failed.to_pylist():
        examples.setdefault(row["error_code"], f"{row['source']}: {row['error']}")
    return examples


# A failure's example in the run's last lines, cut at this many characters (the index has it whole).
_EXAMPLE_CHARACTERS = 160


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """What ``mfsgen run`` prints of a run's summary: counts, the commonest failure codes with an
    example each, where it is."""
    lines = [
        f"{summary['ok']} samples, {summary['failed']} failed, in {summary['seconds']:.1f} s "
        f"({summary['shards_processed']} of {summary['shards']} shards processed)"
    ]
    examples = summary.get("failure_examples", {})
    for code, count in list(summary["failures_by_code"].items())[:10]:
        # one line, and no control character a file's name could hold reaches the terminal (ESC)
        example = "".join(c if c.isprintable() else repr(c)[1:-1] for c in " ".join(examples.get(code, "").split()))
        if len(example) > _EXAMPLE_CHARACTERS:
            example = example[: _EXAMPLE_CHARACTERS - 1] + "…"
        lines.append(f"  {count:6d} × {code}" + (f", e.g. {example}" if example else ""))
    if summary["failed"]:
        lines.append("  (each failure row's `error` column says what exactly; `mfsgen stats OUT` summarises)")
    return [*lines, f"output: {summary['output']}", f"index:  {summary['index']}"]
