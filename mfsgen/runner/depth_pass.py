"""The depth pass: one ONNX Runtime session per device, working ahead of the CPU workers.

With ``executor.depth: pass`` (or ``auto`` on an accelerator) the network runs in one place, a
thread of the main process, with the session the runner opened at start-up. The pass walks the
shards to do in order; threads decode and prepare each shard's images ahead of inference (with the
images step itself: the cache key hashes the prepared pixels), the images step's batches go
through the network as in a worker, every map goes to the depth cache, and the shard's depth
marker (``shards/NNNNNN_depth.json``) is written last. As each marker appears the shard is handed
to the workers, whose depth step reads the maps from the cache (:class:`CacheSource`) and never
loads the network; they write tar, parquet and stats as in an inline run, with the same bytes.

Without ``depth.cache`` the maps travel through ``depth_pass/NNNNNN/``, a run-private cache that
is removed with the shard's depth marker once the shard is complete; the index's ``depth_cache``
column stays null, as in an inline run without the cache. The pass runs at most ``2 x n_jobs``
shards ahead of the workers, so that folder stays small. See docs/depth.md, "Depth at scale".
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2

from mfsgen.common.memory import keep_freed_memory
from mfsgen.common.steps import Sample, Step, StepResources, Timers, guarded, prepared_images, run_step
from mfsgen.depth.onnx_model import DepthModel
from mfsgen.depth.step import CacheSource, DepthStep, NetworkSource
from mfsgen.onnx import network
from mfsgen.runner.executors import Executor, ShardTask
from mfsgen.runner.executors.base import Progress, TaskCall
from mfsgen.runner.shard import EarlierShard, RunContext, build_pipeline
from mfsgen.shards.layout import OutputLayout, sample_key
from mfsgen.shards.stats import DepthMarker, ShardStats
from mfsgen.sources.listing import InputImage

# Batches decoded ahead of the one in inference (the design's queue depth of 2-3).
PREFETCH_BATCHES = 2
# Threads that decode and resize ahead (OpenCV and the JPEG decoder release the GIL).
PREFETCH_THREADS = min(8, os.cpu_count() or 1)


class DepthPassError(RuntimeError):
    """The pass cannot go on (a run-level problem: the runner stops with its message)."""


def resolve_mode(setting: str, model: DepthModel | None) -> str:
    """``inline`` or ``pass`` for ``executor.depth``; model: the run's network (None: precomputed
    maps, or a pipeline without depth). ``auto`` is ``pass`` when the session's first provider is
    an accelerator."""
    if model is None:
        if setting == "pass":
            raise DepthPassError("executor.depth: 'pass' needs a depth network; this run's depth is precomputed or none")
        return "inline"
    return network.resolve_mode(setting, model.providers)


@dataclass(frozen=True)
class DepthPassInfo:
    """What a shard task needs from the pass; picklable (the model travels without its session).

    kept_cache: the run's depth cache when ``depth.cache`` is on (rows name its files), else None:
    each shard's maps are in the run-private ``depth_pass/NNNNNN/``.
    """

    model: DepthModel
    kept_cache: str | None

    def cache_dir(self, layout: OutputLayout, shard: int) -> str:
        return self.kept_cache or layout.shard_depth_maps(shard)

    def source(self, layout: OutputLayout, shard: int) -> CacheSource:
        """The depth source of a shard whose depth marker the pass has written."""
        path = layout.shard_depth(shard)
        try:
            marker = DepthMarker.from_json(layout.storage.read_text(path))
        except (OSError, ValueError) as error:
            raise DepthPassError(f"shard {shard} was started before its depth marker {path} was readable: {error}") from error
        return CacheSource(self.model, self.cache_dir(layout, shard), marker.failures, record_path=self.kept_cache is not None)


def marker_is_complete(context: RunContext, info: DepthPassInfo, shard: int) -> bool:
    """Whether the shard's depth marker is this run's: its identity, model and cache."""
    try:
        marker = DepthMarker.from_json(context.storage.read_text(context.layout.shard_depth(shard)))
    except (OSError, ValueError):
        return False
    cache_dir = context.layout.relative(info.cache_dir(context.layout, shard))
    return marker.same_run(context.identity(shard), info.model.sha256, cache_dir)


class StoringSource(NetworkSource):
    """The pass's depth source: cached maps are kept, the others inferred and written to
    ``cache_dir`` by ``pool`` threads while the next batch infers (file writes and fsync release
    the GIL; ~20 ms per 1280x960 map, several times the network's share on a GPU). Fills nothing
    but failures: the pass's samples only carry them to the depth marker."""

    def __init__(self, model: DepthModel, cache_dir: str, pool: ThreadPoolExecutor) -> None:
        super().__init__(model)
        self.cache_dir = cache_dir
        self.pool = pool
        self.writes: deque[list[Future]] = deque()
        self.files: dict[int, str] = {}  # input index -> cache file, hashed by a prefetch thread

    def predict(self, samples: Sequence[Sample]) -> None:
        images = prepared_images(samples)
        found, paths = self.model.lookup(images, self.cache_dir, [self.files.pop(s.index) for s in samples])
        misses = [i for i, hit in enumerate(found) if hit is None]
        writes = []
        for i, prediction in zip(misses, self.model.infer([images[i] for i in misses]), strict=True):
            if prediction.error:
                samples[i].fail("depth", "depth.invalid", prediction.error)
            else:
                writes.append(self.pool.submit(self.model.store, prediction, paths[i]))
        self.writes.append(writes)
        self.wait(PREFETCH_BATCHES)  # bounded: maps of at most a few batches wait in memory

    def wait(self, batches: int) -> None:
        """Until at most ``batches`` batches have maps still being written; raises a write's error."""
        while len(self.writes) > batches:
            for write in self.writes.popleft():
                write.result()


class DepthPass:
    """The pass over the shards ``tasks`` ((shard, retry_failed) in order); :meth:`run` is the body
    of its thread. ``ahead``: shards handed to the workers and not yet complete, at most."""

    def __init__(
        self,
        context: RunContext,
        info: DepthPassInfo,
        resources: StepResources,
        tasks: Sequence[ShardTask],
        ahead: int,
    ) -> None:
        self.context, self.info, self.model, self.tasks = context, info, info.model, tasks
        self.resources = resources
        self.inputs: Sequence[InputImage] = resources.inputs  # type: ignore[assignment]
        names = [step.name for step in context.steps]
        self.depth_settings = context.steps[names.index(DepthStep.name)].settings
        # the steps before depth (images, and any filter between): their output is what depth sees
        self.before_depth: list[Step] = build_pipeline(context.steps[: names.index(DepthStep.name)], resources)
        self.ahead = ahead
        self.timers = Timers()
        self.images_done = 0
        self.seconds = 0.0
        self._in_flight = 0
        self._stopped = False
        self._condition = threading.Condition()

    def shard_done(self) -> None:
        """A shard handed to the workers is complete: the pass may work one further ahead."""
        with self._condition:
            self._in_flight -= 1
            self._condition.notify_all()

    def stop(self) -> None:
        with self._condition:
            self._stopped = True
            self._condition.notify_all()

    def _room(self) -> bool:
        """Wait until the pass may start another shard; False once stopped."""
        with self._condition:
            self._condition.wait_for(lambda: self._stopped or self._in_flight < self.ahead)
            self._in_flight += not self._stopped
            return not self._stopped

    def _jobs(self) -> Iterator[tuple[int, list[InputImage], bool, bool]]:
        """(shard, batch, last batch of the shard?, maps already in place?) in order; a shard with
        nothing to infer gives one empty batch. Batches are the workers' own (``depth.batch_size``
        consecutive inputs, less the rows a retry copies), so every inference call sees the images
        an inline run's would, and the maps are the same bits."""
        layout, batch_size = self.context.layout, self.depth_settings.batch_size
        for shard, retry in ((task.shard, task.retry_failed) for task in self.tasks):
            if not retry and marker_is_complete(self.context, self.info, shard):
                yield shard, [], True, True
                continue
            copied: set[int] = set()
            if retry:  # the rows the worker will copy: those still intact
                earlier = EarlierShard(layout, shard)
                copied = set(earlier.rows)
                earlier.close()
            start, stop = self.context.identity(shard).range
            batches = [
                [item for item in self.inputs[b : min(b + batch_size, stop)] if item.index not in copied]
                for b in range(start, stop, batch_size)
            ]
            batches = [batch for batch in batches if batch] or [[]]
            for i, batch in enumerate(batches):
                yield shard, batch, i == len(batches) - 1, False

    def _prepare(self, item: InputImage, cache_dir: str) -> tuple[Sample, str | None]:
        """The sample of ``item`` after the steps before depth (its seed is not needed for depth)
        and the cache file of its map: hashing the pixels here keeps it off the inference thread."""
        sample = Sample(item.index, sample_key(item.index), 0, item.root, item.source, item.dataset)
        for step in self.before_depth:  # untimed: prefetch threads run this at once
            if sample.ok:
                guarded(step.name, [sample], step, [sample])
        return sample, None if sample.image is None or not sample.ok else self.model.cache_file(sample.image, cache_dir)

    def run(self, events: queue.Queue) -> None:
        """Puts ("ready", shard) as each shard's maps are in place; ("error", exception) if the
        pass cannot go on."""
        started = time.perf_counter()
        # The prefetch threads are the parallelism: OpenCV's own pool would oversubscribe the cores
        # (a process-wide setting; this process runs only the pass, or shards at its own setting).
        cv2.setNumThreads(1)
        keep_freed_memory()  # every batch allocates the same large arrays again
        pool = ThreadPoolExecutor(PREFETCH_THREADS, thread_name_prefix="mfsgen-prefetch")
        try:
            jobs = self._jobs()
            window: deque[tuple[int, bool, bool, list[Future[tuple[Sample, str | None]]]]] = deque()

            def submit() -> None:
                job = next(jobs, None)
                if job is not None:
                    shard, batch, last, skip = job
                    cache_dir = self.info.cache_dir(self.context.layout, shard)
                    window.append((shard, last, skip, [pool.submit(self._prepare, item, cache_dir) for item in batch]))

            for _ in range(PREFETCH_BATCHES + 1):
                submit()
            current, step = None, None
            failures: dict[int, tuple[str, str]] = {}
            while window and not self._stopped:
                shard, last, skip, futures = window.popleft()
                submit()
                if shard != current:
                    if not self._room():
                        return
                    current, failures, shard_started = shard, {}, time.perf_counter()
                    cache_dir = self.info.cache_dir(self.context.layout, shard)
                    source = StoringSource(self.model, cache_dir, pool)
                    step = DepthStep(source)
                with self.timers("decode_wait"):
                    prepared = [future.result() for future in futures]
                samples = [sample for sample, _ in prepared]
                source.files.update((sample.index, path) for sample, path in prepared if path is not None)
                assert step is not None  # made with the shard's first batch
                run_step(step, samples, self.timers)
                failures |= {
                    s.index: (s.failure.code, s.failure.detail) for s in samples if s.failure and s.failure.stage == "depth"
                }
                self.images_done += len(samples)
                if last:
                    with self.timers("store_wait"):
                        source.wait(0)  # the marker says every map is in place
                    if not skip:
                        self._write_marker(shard, failures, time.perf_counter() - shard_started)
                    events.put(("ready", shard))
        except BaseException as error:  # noqa: BLE001 - reported to the main thread, which stops the run
            events.put(("error", error))
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            self.seconds = time.perf_counter() - started

    def _write_marker(self, shard: int, failures: dict[int, tuple[str, str]], seconds: float) -> None:
        marker = DepthMarker(
            **vars(self.context.identity(shard)),
            model_sha256=self.model.sha256,
            cache_dir=self.context.layout.relative(self.info.cache_dir(self.context.layout, shard)),
            failures=failures,
            seconds=round(seconds, 6),
        )
        self.context.storage.put_bytes(self.context.layout.shard_depth(shard), marker.to_json())

    def summary(self) -> dict[str, Any]:
        return {
            "images": self.images_done,
            "seconds": round(self.seconds, 3),
            "images_per_second": round(self.images_done / self.seconds, 3) if self.seconds and self.images_done else None,
            "stage_seconds": {k: round(v, 3) for k, v in self.timers.seconds.items()},
        }


def execute(
    tasks: Sequence[ShardTask],
    context: RunContext,
    resources: StepResources,
    executor: Executor[ShardStats],
    call: TaskCall[ShardStats],
    on_progress: Progress,
    report: dict[str, Any],
) -> Iterator[ShardStats]:
    """Run ``tasks`` with the depth pass ahead of the executor's workers; yields each shard's
    stats as it completes. call: the shard task (``process_shard`` for the run's context);
    report: receives the pass's images, seconds and images/s once all is done."""
    info = context.depth_pass
    assert info is not None, "a depth pass needs context.depth_pass"
    layout = context.layout
    depth_pass = DepthPass(context, info, resources, tasks, max(2, 2 * executor.jobs))
    events: queue.Queue[tuple[str, Any]] = queue.Queue()
    thread = threading.Thread(target=depth_pass.run, args=(events,), name="mfsgen-depth-pass", daemon=True)
    by_shard = {task.shard: task for task in tasks}

    def ready() -> Iterator[ShardTask]:
        """The tasks, each once the pass has put its maps in place."""
        for _ in tasks:
            kind, value = events.get()
            if kind == "error":
                raise DepthPassError(f"the depth pass stopped: {type(value).__name__}: {value}") from value
            yield by_shard[value]

    thread.start()
    try:
        for stats in executor.run(call, ready(), on_progress):
            depth_pass.shard_done()
            if info.kept_cache is None:  # the maps were only in transit
                layout.storage.remove(layout.shard_depth(stats.shard))
                layout.storage.remove(layout.shard_depth_maps(stats.shard))
            yield stats
    finally:
        depth_pass.stop()
        thread.join()
    if info.kept_cache is None:  # every shard is complete: nothing is in transit (a kill may have left some)
        layout.storage.remove(layout.depth_pass)
        for marker in layout.storage.glob(layout.shards, "*_depth.json"):
            layout.storage.remove(marker)
    report.update(depth_pass.summary())
