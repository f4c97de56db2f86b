"""The runner: plan shards, skip the complete ones, run the rest through an executor, merge the index.

``run`` is four parts: plan (what the run is, before anything is read or written), prepare (the
model, the input list, the run's files, which shards to do), execute (the executor, with the depth
pass ahead of it when it has one) and finalise (the merged index, the summary, the dataset card).
A shard is complete when its stats (written last) record this manifest's fingerprint, the same
input range and the same input list. Everything else is redone from scratch, under temporary
names, so a run killed at any point and started again ends with the same index and member bytes as
an uninterrupted one.
"""

from __future__ import annotations

import fcntl
import functools
import json
import logging
import math
import os
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
from tqdm import tqdm

from mfsgen.common import storage
from mfsgen.common.atomic import LinkedFileError, open_in_place
from mfsgen.common.steps import StepResources
from mfsgen.common.storage import Storage
from mfsgen.depth import builtin
from mfsgen.depth.onnx_model import DepthModel
from mfsgen.depth.step import DepthSettings, network
from mfsgen.depth.zoo import ZOO
from mfsgen.onnx.tensors import ModelSpecError
from mfsgen.runner import depth_pass, inpaint_pass, safety
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.errors import RunError
from mfsgen.runner.executors import Executor, ExecutorError, ShardTask, WorkerSetup, effective_jobs, make_executor
from mfsgen.runner.manifest import ResolvedManifest
from mfsgen.runner.progress import Bar, PeriodicLog
from mfsgen.runner.shard import RunContext, adopt_process_resources, inputs_digest, prepare_process, process_shard
from mfsgen.shards import index as index_stage
from mfsgen.shards.card import write_dataset_card
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.records import complete_shard
from mfsgen.shards.stats import ShardStats
from mfsgen.sources.listing import InputImage, dataset_name, list_inputs
from mfsgen.sources.recipes import RECIPES
from mfsgen.synthesis.inpaint_model import check_inpaint_model

log = logging.getLogger("mfsgen")


@dataclass(frozen=True)
class RunPlan:
    """What a run is, before anything is read or written."""

    manifest: ResolvedManifest
    layout: OutputLayout
    threads: int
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
    def depth(self) -> DepthSettings | None:
        """The depth step's settings; None: the pipeline makes geometry without depth."""
        return self.manifest.settings("depth") if self.manifest.has_step("depth") else None

    @property
    def depth_cache_dir(self) -> str:
        """Where depth maps are cached: ``depth.cache_dir``, else OUT/depth_cache."""
        return (self.depth.cache_dir if self.depth else None) or self.layout.depth_cache

    @property
    def cache_dirs(self) -> dict[str, str]:
        """The run's caches by purpose: depth maps, views a model fill made."""
        return {"depth": self.depth_cache_dir, "inpaint": self.layout.inpaint_cache}

    def context(self, inputs: Sequence[InputImage], depth_pass_info: depth_pass.DepthPassInfo | None = None) -> RunContext:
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
            steps=manifest.steps,
            cache_dirs=self.cache_dirs,
            storage=self.storage,
            depth_pass=depth_pass_info,
        )


def run_storage(manifest: ResolvedManifest, out: str) -> Storage:
    """The run's storage: the fsspec options of the output ``out`` (and the depth cache) and of
    each input, by prefix (docs/ARCHITECTURE.md, "Object storage and clusters")."""
    options = manifest.output.storage_options
    prefixes: list[tuple[str, dict[str, Any] | None]] = [(out, options)]
    depth = manifest.settings("depth") if manifest.has_step("depth") else None
    if depth is not None and depth.cache_dir:
        prefixes.append((depth.cache_dir, options))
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
    depth_mode: str
    datasets: dict[str, dict[str, Any]]
    tasks: list[ShardTask] = field(default_factory=list)
    done: list[ShardStats] = field(default_factory=list)
    pass_report: dict[str, Any] = field(default_factory=dict)
    model_fill: inpaint_pass.ModelFill | None = None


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
    threads = manifest.executor.threads or max(1, (os.cpu_count() or 1) // jobs)
    root = storage.absolute(out)
    # one Storage per run: the context hands it to every worker, the layout to every output file
    layout = OutputLayout(root, run_storage(manifest, root))
    executor = make_executor(manifest.executor, threads, WorkerSetup(os.getpid()))
    return RunPlan(manifest, layout, threads, manifest_module.fingerprint(manifest), executor)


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
    with locked_output(run_plan.layout):
        if overwrite:
            safety.clear_output(run_plan.layout)
        prepared = prepare(run_plan, limit, retry_failed)
        results = list(prepared.done)
        bar = _bar(progress, prepared.context.n_inputs, sum(s.size for s in prepared.done))
        with bar:
            for stats in execute(run_plan, prepared, bar):
                results.append(stats)
                bar.set_postfix(failed=sum(r.failed for r in results))
        return finalise(run_plan, prepared, results, time.perf_counter() - started)


def _bar(progress: bool, total: int, initial: int) -> Any:
    if progress:
        return tqdm(total=total, initial=initial, unit="img", file=sys.stderr)
    return PeriodicLog(total, initial=initial)  # logs get a line every progress.LOG_INTERVAL seconds instead


@contextmanager
def locked_output(layout: OutputLayout) -> Iterator[None]:
    """Refuse two runs writing the same local output folder at once.

    Object stores have no lock: one run per output prefix at a time is the user's responsibility
    (docs/ARCHITECTURE.md, "Object storage and clusters").
    """
    if not layout.is_local:
        yield
        return
    layout.storage.makedirs(layout.root)
    try:  # never truncated, never through a link: a planted `.lock -> ~/.bashrc` is refused
        descriptor = open_in_place(Path(layout.lock), os.O_RDWR, "the output's lock")
    except LinkedFileError as error:
        raise safety.UnsafeOutputError(str(error)) from error
    with open(descriptor, "rb") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as error:
            raise RunError(f"another mfsgen run is writing {layout.root}") from error
        safety.check_links(layout)  # under the lock: no other run is making folders there
        yield


def _load_models(run_plan: RunPlan, resources: StepResources) -> DepthModel | None:
    """The networks, loaded in this process: binding a spec to its graph and verifying a zoo
    model's SHA-256 fail here, before any image is read, not once per worker. Returns the depth
    network (None: precomputed maps, or no depth step)."""
    if run_plan.manifest.has_step("synthesis"):
        try:
            check_inpaint_model(run_plan.manifest.settings("synthesis"), resources)
        except (ModelSpecError, FileNotFoundError) as error:
            raise RunError(f"synthesis.inpaint_model: {error}") from error
    depth = run_plan.depth
    if depth is None or depth.precomputed is not None:
        return None
    if depth.model == builtin.BUILTIN:
        log.warning(builtin.WARNING)
    try:
        return network(depth, resources)
    except (ModelSpecError, FileNotFoundError) as error:
        raise RunError(f"depth: {error}") from error


def _list_inputs(run_plan: RunPlan, limit: int | None) -> list[InputImage]:
    inputs = list_inputs(list(run_plan.manifest.inputs), store=run_plan.storage)
    if limit is not None:
        inputs = inputs[:limit]
    if not inputs:
        raise RunError("the manifest's inputs list no images")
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


def _write_run_files(run_plan: RunPlan, inputs: list[InputImage]) -> None:
    """run.json (the fingerprint), the resolved manifest and the input list; stale temporaries go."""
    layout = run_plan.layout
    layout.storage.put_bytes(layout.run_marker, json.dumps({"fingerprint": run_plan.fingerprint}).encode())
    layout.storage.put_bytes(layout.resolved_manifest, manifest_module.dump(run_plan.manifest).encode())
    columns = ("index", "root", "source", "dataset", "error", "error_code")
    rows = [{column: getattr(item, column) for column in columns} for item in inputs]
    index_stage.write_table(pa.Table.from_pylist(rows), layout.inputs, store=layout.storage)
    layout.storage.makedirs(layout.shards)
    safety.remove_temporaries(layout)  # left by a killed run or a full disk; never visible to readers


def prepare(run_plan: RunPlan, limit: int | None, retry_failed: bool) -> Prepared:
    """Check the folder, load the model, list the inputs, write the run's files, and sort the
    shards into those to do and those complete."""
    layout, manifest = run_plan.layout, run_plan.manifest
    if (
        layout.storage.exists(layout.run_marker)
        and json.loads(layout.storage.read_text(layout.run_marker)).get("fingerprint") != run_plan.fingerprint
    ):
        raise RunError(
            f"{run_plan.out} holds a run of a different manifest; rerun with --overwrite to replace it, or choose another --out"
        )
    settings = {step.name: step.settings for step in manifest.steps}
    resources = StepResources(
        run_name=manifest.name,
        seed=manifest.seed,
        threads=run_plan.threads,
        inputs=(),
        settings=settings,
        cache_dirs=run_plan.cache_dirs,
        storage=run_plan.storage,
    )
    if run_plan.depth is not None and run_plan.depth.cache and run_plan.depth.cache_dir:
        safety.check_shared_cache(run_plan.depth.cache_dir)
    model = _load_models(run_plan, resources)
    try:
        depth_mode = depth_pass.resolve_mode(manifest.executor.depth, model)
        model_fill = inpaint_pass.start_up(manifest, resources)
    except (depth_pass.DepthPassError, inpaint_pass.InpaintPassError) as error:
        raise RunError(str(error)) from error
    if depth_mode == "inline" and run_plan.executor.name != "sequential":
        resources.release()  # workers load their own; free this copy (GPU memory)
    inputs = _list_inputs(run_plan, limit)
    datasets = _dataset_counts(list(manifest.inputs), inputs, limited=limit is not None)
    _write_run_files(run_plan, inputs)
    resources.inputs = tuple(inputs)
    kept_cache = run_plan.depth_cache_dir if run_plan.depth is not None and run_plan.depth.cache else None
    # resolve_mode gives "pass" only with a network
    info = None if depth_mode == "inline" or model is None else depth_pass.DepthPassInfo(model, kept_cache)
    context = run_plan.context(inputs, info)
    adopt_process_resources(context, resources)
    prepared = Prepared(context, resources, depth_mode, datasets, model_fill=model_fill)
    for shard in range(math.ceil(len(inputs) / context.samples_per_shard)):
        stats = shard_is_complete(context, shard)
        if stats is None or (retry_failed and stats.failed):
            prepared.tasks.append(ShardTask(shard, retry_failed=stats is not None))
        else:
            prepared.done.append(stats)
    log.info(
        "%d shards: %d complete, %d to do", len(prepared.tasks) + len(prepared.done), len(prepared.done), len(prepared.tasks)
    )
    return prepared


def shard_is_complete(context: RunContext, shard: int) -> ShardStats | None:
    """The shard's stats when it is this run's and complete (`mfsgen.shards.records.complete_shard`:
    its tar of the recorded size, its parquet's rows matching their digest and the stats' counts);
    every other shard is made again from scratch."""
    identity = context.identity(shard)
    expected = {"fingerprint": identity.fingerprint, "range": list(identity.range), "inputs_sha256": identity.inputs_sha256}
    stats = complete_shard(context.layout, shard, expected)
    return None if stats is None else ShardStats.from_mapping(stats)


def execute(run_plan: RunPlan, prepared: Prepared, bar: Bar) -> Iterator[ShardStats]:
    """Run the shard tasks through the plan's executor; yields each shard's stats as it completes.

    The bar moves per batch where the executor carries workers' progress (this process, local
    pools), per shard elsewhere (Dask, whose workers may be on other machines).
    """
    if not prepared.tasks:
        return
    executor = run_plan.executor
    try:
        with inpaint_pass.serving(prepared.model_fill, prepared.context) as context:  # the client, with the pass
            executor.setup = WorkerSetup(os.getpid(), prepare_process, (context,))
            call = functools.partial(process_shard, context)
            with executor:
                if context.depth_pass is None:
                    stream = executor.run(call, prepared.tasks, bar.update)
                else:
                    stream = depth_pass.execute(
                        prepared.tasks, context, prepared.resources, executor, call, bar.update, prepared.pass_report
                    )
                for stats in stream:
                    if not executor.reports_batches:
                        bar.update(stats.size)
                    yield stats
    except (ExecutorError, depth_pass.DepthPassError, inpaint_pass.InpaintPassError) as error:
        raise RunError(str(error)) from error


def finalise(run_plan: RunPlan, prepared: Prepared, results: list[ShardStats], seconds: float) -> dict[str, Any]:
    """Merge the shard indexes, write the summary and the dataset card; returns the summary."""
    layout, manifest = run_plan.layout, run_plan.manifest
    shards = len(prepared.tasks) + len(prepared.done)
    safety.remove_temporaries(layout)  # those of workers killed mid-shard (their retries finished)
    table = index_stage.merge([layout.shard_index(shard) for shard in range(shards)], layout.index, store=layout.storage)
    summary = _summary(results, table, prepared.tasks, seconds, run_plan.out)
    summary["datasets"] = prepared.datasets
    summary["depth"] = {"mode": prepared.depth_mode, **prepared.pass_report}
    if prepared.model_fill is not None:
        summary["inpaint"] = prepared.model_fill.summary()
    kept = _kept_summary(layout, summary, prepared.tasks)
    layout.storage.put_bytes(layout.summary, json.dumps(kept, indent=1).encode())
    model = run_plan.depth.model if run_plan.depth is not None else None
    entry = ZOO.get(model) if model else None
    write_dataset_card(run_plan.out, kept, manifest_module.redacted(manifest), entry, store=layout.storage)
    return summary


def _kept_summary(layout: OutputLayout, summary: dict[str, Any], tasks: list[ShardTask]) -> dict[str, Any]:
    """What summary.json keeps: a rerun that processed nothing keeps the statistics of the run that
    made the shards (its time, speed, stage seconds) and is recorded under ``reruns``."""
    if tasks:
        return summary
    try:
        earlier = json.loads(layout.storage.read_text(layout.summary))
    except (OSError, ValueError):
        return summary
    rerun = {"seconds": summary["seconds"], "shards": summary["shards"], "shards_processed": 0}
    return {**earlier, "reruns": [*earlier.get("reruns", []), rerun]}


def _dataset_counts(sources: list[dict[str, Any]], inputs: list[InputImage], limited: bool) -> dict[str, dict[str, Any]]:
    """Images per dataset, beside the paper's count for recipes; warns when a recipe's root looks
    incomplete (a partial download lists far fewer images than the paper converted)."""
    counts = Counter(item.dataset for item in inputs)
    datasets = {}
    for source in sources:
        name = dataset_name(source)
        recipe = RECIPES.get(source.get("recipe", ""))
        paper = recipe.paper_count if recipe else None
        datasets[name] = {"images": counts.get(name, 0), "paper_count": paper}
        if recipe is not None and paper and not limited and counts.get(name, 0) < 0.99 * paper:
            log.warning(
                "recipe %s listed %d images under %s; the paper's collection has %d: is the dataset complete?",
                recipe.name,
                counts.get(name, 0),
                source["path"],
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
    processed = [s for s in results if s.shard in {t.shard for t in tasks}]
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
        "shards": len(results),
        "shards_processed": len(processed),
        "seconds": round(seconds, 3),
        "images_per_second": round(processed_images / seconds, 3) if processed_images else None,
        "stage_seconds": {k: round(v, 3) for k, v in stage_seconds.items()},
    }
