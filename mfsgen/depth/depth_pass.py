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
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2

from mfsgen.common.jsonio import load_json
from mfsgen.common.memory import keep_freed_memory
from mfsgen.common.steps import (
    Sample,
    Service,
    ServiceError,
    ServiceRun,
    ServiceSetup,
    ShardIdentity,
    ShardTask,
    Step,
    StepResources,
    Timers,
    guarded,
    prepared_images,
)
from mfsgen.depth.onnx_model import DepthModel
from mfsgen.depth.sources import CacheSource, NetworkSource
from mfsgen.onnx import network
from mfsgen.onnx.serving import NetworkService
from mfsgen.sources.listing import InputImage

# Batches decoded ahead of the one in inference (the design's queue depth of 2-3).
PREFETCH_BATCHES = 2
# Threads that decode and resize ahead (OpenCV and the JPEG decoder release the GIL).
PREFETCH_THREADS = min(8, os.cpu_count() or 1)


# The pass's name: the depth step's, its key in provided, summary.json and executor (executor.depth).
NAME = "depth"


class DepthPassError(ServiceError):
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
class DepthMarker(ShardIdentity):
    """The pass has put every map of the shard in ``cache_dir`` (relative to the output) with the
    model of ``model_sha256``; failures: input index -> (code, detail) of the samples whose depth
    failed. Written last, as ``shards/NNNNNN_depth.json``."""

    model_sha256: str = ""
    cache_dir: str = ""
    failures: dict[int, tuple[str, str]] = field(default_factory=dict)
    seconds: float = 0.0

    def to_json(self) -> bytes:
        failures = {str(index): list(failure) for index, failure in sorted(self.failures.items())}
        return ShardIdentity.marker_bytes(asdict(self) | {"failures": failures})

    @classmethod
    def from_json(cls, data: str | bytes) -> DepthMarker:
        try:
            values = ShardIdentity.marker_fields(load_json(data))
            values["failures"] = {int(index): (str(code), str(detail)) for index, (code, detail) in values["failures"].items()}
            return cls(**values)
        except (TypeError, KeyError, AttributeError, ValueError) as error:
            raise ValueError(f"not a depth marker: {error}") from error

    def same_run(self, identity: ShardIdentity, model_sha256: str, cache_dir: str) -> bool:
        return ShardIdentity(self.shard, self.range, self.fingerprint, self.inputs_sha256) == identity and (
            self.model_sha256,
            self.cache_dir,
        ) == (model_sha256, cache_dir)


@dataclass(frozen=True)
class DepthPassInfo:
    """The pass's handle, what a shard task gets; picklable (the model travels without its session).

    kept_cache: the run's depth cache when ``depth.cache`` is on (rows name its files), else None:
    each shard's maps are in the run-private ``depth_pass/NNNNNN/``.
    """

    model: DepthModel
    kept_cache: str | None

    def cache_dir(self, run: ServiceRun, shard: int) -> str:
        return self.kept_cache or run.scratch(NAME, shard)

    def for_shard(self, run: ServiceRun, shard: int) -> CacheSource:
        """The depth source of a shard whose depth marker the pass has written."""
        path = run.marker(NAME, shard)
        try:
            marker = DepthMarker.from_json(run.storage.read_text(path))
        except (OSError, ValueError) as error:
            raise DepthPassError(f"shard {shard} was started before its depth marker {path} was readable: {error}") from error
        return CacheSource(self.model, self.cache_dir(run, shard), marker.failures, record_path=self.kept_cache is not None)


def marker_is_complete(run: ServiceRun, info: DepthPassInfo, shard: int) -> bool:
    """Whether the shard's depth marker is this run's: its identity, model and cache."""
    try:
        marker = DepthMarker.from_json(run.storage.read_text(run.marker(NAME, shard)))
    except (OSError, ValueError):
        return False
    return marker.same_run(run.identity(shard), info.model.sha256, run.relative(info.cache_dir(run, shard)))


class StoringSource:
    """The pass's depth source: cached maps are kept, the others inferred and written to
    ``cache_dir`` by ``pool`` threads while the next batch infers (file writes and fsync release
    the GIL; ~20 ms per 1280x960 map, several times the network's share on a GPU). Fills nothing
    but failures: the pass's samples only carry them to the depth marker."""

    def __init__(self, model: DepthModel, cache_dir: str, pool: ThreadPoolExecutor) -> None:
        self.model = model
        self.cache_dir = cache_dir
        self.pool = pool
        self.writes: deque[list[Future]] = deque()
        self.files: dict[int, str] = {}  # input index -> cache file, hashed by a prefetch thread

    def predict(self, samples: Sequence[Sample]) -> None:
        images = prepared_images(samples)
        found, paths = self.model.lookup(images, self.cache_dir, [self.files.pop(s.index) for s in samples])
        writes = []
        for i, prediction in self.model.infer_missing(images, found).items():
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
    """The pass over the shards ``tasks`` in order; :meth:`run` is the body of its thread.
    ``ahead``: shards handed to the workers and not yet complete, at most."""

    def __init__(
        self,
        run: ServiceRun,
        info: DepthPassInfo,
        resources: StepResources,
        tasks: Sequence[ShardTask],
        ahead: int,
    ) -> None:
        self.context, self.info, self.model, self.tasks = run, info, info.model, tasks
        self.resources, self._depth = resources, [entry.name for entry in run.steps].index(NAME)
        self._before: tuple[int, list[Step]] | None = None  # (shard, `_before_depth` of it)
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
        nothing to infer gives one empty batch. Batches are the workers' own (``run.batches``: the
        inputs a task makes, batch by batch, less the rows a retry copies), so every inference
        call sees the images an inline run's would, and the maps are the same bits."""
        for task in self.tasks:
            if not task.copies and marker_is_complete(self.context, self.info, task.shard):
                yield task.shard, [], True, True
                continue
            batches: list[list[InputImage]] = self.context.batches(task) or [[]]  # type: ignore[assignment]
            for i, batch in enumerate(batches):
                yield task.shard, batch, i == len(batches) - 1, False

    def _before_depth(self, shard: int) -> list[Step]:
        """The steps before depth (images, and any filter between: their output is what depth
        sees), built for ``shard`` as a worker builds them, handed the services started before
        the pass (a step of one's own before depth may have one)."""
        if self._before is None or self._before[0] != shard:
            handles = self.context.services
            provided = {name: handle.for_shard(self.context, shard) for name, handle in handles.items()}
            resources = self.resources.with_provided(provided) if provided else self.resources
            self._before = shard, [entry.step.build(entry.settings, resources) for entry in self.context.steps[: self._depth]]
        return self._before[1]

    def _prepare(self, item: InputImage, cache_dir: str, before_depth: list[Step]) -> tuple[Sample, str | None]:
        """The sample of ``item`` after the steps ``before_depth`` and the cache file of its map:
        hashing the pixels here keeps it off the inference thread."""
        sample = self.context.sample(item)
        for step in before_depth:  # untimed: prefetch threads run this at once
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
                    cache_dir, steps = self.info.cache_dir(self.context, shard), self._before_depth(shard)
                    window.append((shard, last, skip, [pool.submit(self._prepare, item, cache_dir, steps) for item in batch]))

            for _ in range(PREFETCH_BATCHES + 1):
                submit()
            current, source = None, None
            failures: dict[int, tuple[str, str]] = {}
            while window and not self._stopped:
                shard, last, skip, futures = window.popleft()
                submit()
                if shard != current:
                    if not self._room():
                        return
                    current, failures, shard_started = shard, {}, time.perf_counter()
                    source = StoringSource(self.model, self.info.cache_dir(self.context, shard), pool)
                with self.timers("decode_wait"):
                    prepared = [future.result() for future in futures]
                samples = [sample for sample, _ in prepared]
                assert source is not None  # made with the shard's first batch
                source.files.update((sample.index, path) for sample, path in prepared if path is not None)
                live = [sample for sample in samples if sample.ok]
                with self.timers(NAME):  # the depth step's own call (run_step), over its source
                    guarded(NAME, live, source.predict, live)
                failures |= {
                    s.index: (s.failure.code, s.failure.detail) for s in samples if s.failure and s.failure.stage == NAME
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
            cache_dir=self.context.relative(self.info.cache_dir(self.context, shard)),
            failures=failures,
            seconds=round(seconds, 6),
        )
        self.context.storage.put_bytes(self.context.marker(NAME, shard), marker.to_json())

    def summary(self) -> dict[str, Any]:
        return {
            "images": self.images_done,
            "seconds": round(self.seconds, 3),
            "images_per_second": round(self.images_done / self.seconds, 3) if self.seconds and self.images_done else None,
            "stage_seconds": {k: round(v, 3) for k, v in self.timers.seconds.items()},
        }


class DepthPassService(Service):
    """The depth pass as the depth step's service: started with the run, it hands each shard task
    on once its maps are in place (:meth:`tasks`), and each worker's depth step gets the shard's
    :class:`CacheSource` from its handle."""

    def __init__(self, info: DepthPassInfo, resources: StepResources, jobs: int) -> None:
        super().__init__(NAME, "pass")
        self.info, self.resources, self.jobs = info, resources, jobs
        self.run: ServiceRun | None = None
        self._pass: DepthPass | None = None
        self._thread: threading.Thread | None = None

    def start(self, run: ServiceRun) -> DepthPassInfo:
        self.run = run
        return self.info

    def tasks(self, tasks: Iterable[ShardTask]) -> Iterator[ShardTask]:
        """The tasks, each once the pass has put its maps in place."""
        assert self.run is not None, "tasks() before start()"
        tasks = list(tasks)  # the pass walks ahead of the workers
        self._pass = DepthPass(self.run, self.info, self.resources, tasks, max(2, 2 * self.jobs))
        events: queue.Queue[tuple[str, Any]] = queue.Queue()
        self._thread = threading.Thread(target=self._pass.run, args=(events,), name="mfsgen-depth-pass", daemon=True)
        self._thread.start()
        by_shard = {task.shard: task for task in tasks}
        for _ in tasks:
            kind, value = events.get()
            if kind == "error":
                raise DepthPassError(f"the depth pass stopped: {type(value).__name__}: {value}") from value
            yield by_shard[value]

    def shard_done(self, shard: int) -> None:
        assert self.run is not None and self._pass is not None
        self._pass.shard_done()
        if self.info.kept_cache is None:  # the maps were only in transit
            self.run.storage.remove(self.run.marker(NAME, shard))
            self.run.clear_scratch(NAME, shard)

    def stop(self, completed: bool) -> None:
        if self._pass is not None and self._thread is not None:
            self._pass.stop()
            self._thread.join()
        if completed and self.run is not None and self.info.kept_cache is None:
            # every shard is complete: nothing is in transit (a kill may have left some)
            self.run.clear_scratch(NAME)
            for marker in self.run.markers(NAME):
                self.run.storage.remove(marker)

    def summary(self) -> dict[str, Any]:
        return {"mode": self.mode, **(self._pass.summary() if self._pass is not None else {})}


def depth_service(model: DepthModel | None, kept_cache: str | None, resources: StepResources, setup: ServiceSetup) -> Service:
    """The depth step's service: the pass (``executor.depth``, see :func:`resolve_mode`) or inline.
    kept_cache: the depth cache when ``depth.cache`` is on."""
    if resolve_mode(setup.mode(NAME), model) == "inline" or model is None:  # resolve_mode gives "pass" only with a model
        return Service(NAME)
    if setup.networks is not None:  # the executor's own servers (Ray actors) hold the session
        return NetworkService(NAME, model, setup.networks, NetworkSource)
    return DepthPassService(DepthPassInfo(model, kept_cache), resources, setup.jobs)
