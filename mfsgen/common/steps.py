"""The step protocol: a pipeline is a list of steps, each a call over a batch of samples.

A step is a class with a ``name`` (its stage: the name of its timer, its summary line, its section
in pipeline files and manifests), a frozen settings dataclass (``Settings``: the manifest schema is
built from it), the :class:`Sample` fields it ``needs`` and ``gives``, a :meth:`Step.build` that
makes it from its settings and the run's :class:`StepResources`, and ``__call__(samples)``, which
fills the fields of the samples it is given. :func:`run_step` hands a step only the samples that
have not failed, times it under its name, and turns an exception into a failure of the sample it
concerns (or of the whole batch, for a batch-level exception): failures are recorded here and
nowhere else. docs/ARCHITECTURE.md, "Adding a step", has a complete example.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from collections import defaultdict
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Literal, Protocol, TypeVar

import numpy as np

from mfsgen.common.failures import Failure, RunLevelError, SampleError
from mfsgen.common.storage import Storage

log = logging.getLogger("mfsgen")
T = TypeVar("T")


class StartUpError(ValueError):
    """A step cannot run with these settings here (a model not pulled, a spec that does not fit);
    the message names the setting. The run stops at start-up, before any image."""


class InputRecord(Protocol):
    """One entry of the run's input list (``mfsgen.sources.listing.InputImage``), as steps see it
    (read-only: the list is the run's, shared by its steps)."""

    @property
    def index(self) -> int: ...
    @property
    def root(self) -> str: ...
    @property
    def source(self) -> str: ...
    @property
    def dataset(self) -> str: ...
    @property
    def error(self) -> str | None: ...
    @property
    def error_code(self) -> str | None: ...
    @property
    def path(self) -> str: ...


class SampleResult(Protocol):
    """What a synthesis method makes (``mfsgen.synthesis.result.SynthesisResult``), as the steps
    after synthesis read it: right (H, W, 3) uint8; disparity (H, W) float32 px; covered (H, W)
    bool; stats; background; left (the stored left view when the method changed it);
    right_disparity (H, W) float32 px or None; views, the extra views (``synthesis.views``:
    ``mfsgen.synthesis.views.ExtraView``), empty for one view."""

    right: np.ndarray
    disparity: np.ndarray
    covered: np.ndarray
    stats: dict[str, float | bool | str]
    background: str | None
    left: np.ndarray | None
    right_disparity: np.ndarray | None
    views: tuple[Any, ...]


@dataclass(frozen=True)
class DepthInfo:
    """Where a sample's depth came from (index columns and provenance).

    model, model_sha256: the network or ``precomputed``; inference_size: ``"WxH"``; depth_cache:
    the cache file of the raw map when the run keeps it; focal_px: the focal length (image pixels)
    a point-map model fitted, else None."""

    model: str | None = None
    model_sha256: str | None = None
    inference_size: str | None = None
    depth_cache: str | None = None
    focal_px: float | None = None


class EncodedRecord(Protocol):
    """What the encode step records of a sample (``mfsgen.shards.record.SampleRecord``), as the
    shard writer reads it: its index row."""

    def index_row(self, shard: int, tar: str, relative: Callable[[str], str]) -> dict[str, Any]: ...


@dataclass
class Sample:
    """One input image on its way through a pipeline. Steps fill the fields in data-flow order.

    index, key, seed: input position, tar key, per-sample seed. root, source, dataset: where the
    image comes from. curate_round: the ``mfsgen curate`` round that makes it again (0: the run's
    own). image: (H, W, 3) uint8 RGB left view; orig_size: (W, H) decoded size;
    exif_focal_px: the focal length the file's EXIF gives, pixels of ``image`` (None: none).
    depth: (H, W) float32 map of kind ``depth_kind`` (``inverse_depth`` or ``disparity``, pixels);
    depth_info: where it came from. depth_confidence: (H, W) float32 in [0, 1], the depth's
    flip consistency (``depth.flip_consistency``), else None. result: the synthesis output.
    members: encoded tar members by field; record: what the encode step recorded (the index row
    and the json member). extra: the fields that steps of the user's own declare in their
    ``needs`` and ``gives`` beyond these (`value` reads either kind). failure: set once a step
    fails the sample.
    """

    index: int
    key: str
    seed: int
    root: str
    source: str
    dataset: str
    curate_round: int = 0
    image: np.ndarray | None = None
    orig_size: tuple[int, int] | None = None
    exif_focal_px: float | None = None
    depth: np.ndarray | None = None
    depth_kind: str = "inverse_depth"
    depth_info: DepthInfo = field(default_factory=DepthInfo)
    depth_confidence: np.ndarray | None = None
    result: SampleResult | None = None
    members: dict[str, bytes] | None = None
    record: EncodedRecord | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    failure: Failure | None = None

    @property
    def ok(self) -> bool:
        return self.failure is None

    def fail(self, stage: str, code: str, detail: str) -> None:
        self.failure = Failure(stage, code, detail)
        self.image = self.depth = self.depth_confidence = self.result = self.members = self.record = None  # free memory early
        self.extra = {}

    def value(self, name: str) -> Any:
        """The sample field ``name``, one of `SAMPLE_FIELDS` or an extension field (None: not given)."""
        return getattr(self, name) if name in SAMPLE_FIELDS else self.extra.get(name)


def prepared_images(samples: Sequence[Sample]) -> list[np.ndarray]:
    """The left views of ``samples``, for a step that needs ``image`` (a step before it gave them)."""
    images = [sample.image for sample in samples]
    missing = [sample.key for sample, image in zip(samples, images, strict=True) if image is None]
    if missing:
        raise ValueError(f"samples {', '.join(missing)} reached a step that needs their image without one")
    return [image for image in images if image is not None]


# The sample fields a step may declare in ``needs`` and ``gives`` (one vocabulary for every step);
# any other identifier a step declares is an extension field, kept in ``Sample.extra``.
SAMPLE_FIELDS = frozenset(f.name for f in fields(Sample)) - {
    *("index", "key", "seed", "root", "source", "dataset", "curate_round", "extra", "failure")
}


class StepResources:
    """What a step may build itself from besides its settings, shared by the steps of a process.

    run_name, seed: the manifest's; threads: ONNX Runtime's intra-op threads, the same in every
    process of the run (``executor.threads``, else 1: a network's floats depend on it); inputs: the run's
    whole input list (other images of the collection); settings: every step's typed settings by
    name (provenance records them); cache_dirs: the run's caches by purpose (``depth``,
    ``inpaint``); storage: the run's storage options (`mfsgen.common.storage.Storage`) for every
    file a step reads or writes (input images, caches); provided: objects the runner hands
    a step instead of what it would make from its settings (a depth pass's cache source). One
    object lives per process: :meth:`shared` keeps what is costly to make (model sessions,
    decoders) for the process's later shards.
    """

    def __init__(
        self,
        *,
        run_name: str,
        seed: int,
        threads: int,
        inputs: Sequence[InputRecord],
        settings: Mapping[str, Any],
        cache_dirs: Mapping[str, str],
        storage: Storage,
        provided: Mapping[str, Any] | None = None,
    ) -> None:
        self.run_name, self.seed, self.threads = run_name, seed, threads
        self.inputs, self.settings, self.cache_dirs = inputs, settings, dict(cache_dirs)
        self.storage = storage
        self.provided = dict(provided or {})
        self._shared: dict[Hashable, Any] = {}
        # the SHA-256 of each network `shared` made (an object with a file digest, `sha256`), by
        # its key's first part (``depth``, ``inpaint``); kept after `release`: what a run records
        self.model_digests: dict[str, str] = {}

    def shared(self, key: Hashable, make: Callable[[], T]) -> T:
        """The object made by ``make()`` the first time ``key`` is asked for in this process."""
        if key not in self._shared:
            made = self._shared[key] = make()
            digest = getattr(made, "sha256", None)
            if isinstance(key, tuple) and key and isinstance(digest, str):
                self.model_digests[str(key[0])] = digest
        return self._shared[key]  # type: ignore[no-any-return]

    def with_provided(self, provided: Mapping[str, Any]) -> StepResources:
        """The same resources (sessions shared) with ``provided`` objects for one shard's steps."""
        other = copy.copy(self)
        other.provided = dict(provided)
        return other

    def release(self) -> None:
        """Forget what :meth:`shared` made (free a session's GPU memory)."""
        self._shared.clear()


@dataclass(frozen=True)
class ShardTask:
    """One shard to write, or to write again: "these samples again, with this seed rule".

    redo: which of the shard's inputs are made (``all``; ``failed``: those without an intact ok
    sample; or the input indices); the others are copied from the shard as it is, byte for byte.
    round: the seed rule: 0, the run's per-sample seeds, writing the shard's own files; R >= 1,
    curation round R (a seed drawn from the sample's recorded seed and R, recorded as its
    ``curate_round``), written to the round's staging folder, and a sample that fails again keeps
    what it had (docs/curation.md).
    """

    shard: int
    redo: Literal["all", "failed"] | tuple[int, ...] = "all"
    round: int = 0

    @property
    def copies(self) -> bool:
        """Whether the task reads the shard as it is (to copy the samples it does not make)."""
        return self.redo != "all"


@dataclass(frozen=True)
class ShardIdentity:
    """Which run a shard's marker belongs to: the manifest's fingerprint, the shard's input range
    [start, stop) and the SHA-256 of the whole input list (backgrounds are drawn from all of it)."""

    shard: int
    range: tuple[int, int]
    fingerprint: str
    inputs_sha256: str

    @property
    def size(self) -> int:
        return self.range[1] - self.range[0]

    @staticmethod
    def marker_bytes(values: Mapping[str, Any]) -> bytes:
        """A marker's JSON from its fields (``asdict`` of a subclass)."""
        return json.dumps({**values, "range": list(values["range"])}, indent=1).encode()

    @staticmethod
    def marker_fields(values: Mapping[str, Any]) -> dict[str, Any]:
        """The fields of a marker's parsed JSON, its identity typed (KeyError, ValueError...)."""
        start, stop = values["range"]
        return {**values, "shard": int(values["shard"]), "range": (int(start), int(stop))}


class PipelineEntry(Protocol):
    """One step of a resolved pipeline (``mfsgen.runner.pipeline.ResolvedStep``)."""

    @property
    def name(self) -> str: ...
    @property
    def step(self) -> type[Step]: ...
    @property
    def settings(self) -> Any: ...


class ServiceRun(Protocol):
    """What a service sees of the run it serves (``mfsgen.runner.shard.RunContext``; picklable,
    so a worker's handle gets it too): the pipeline, the storage, each shard's identity, the
    inputs a task makes in its worker's batches and their samples as the task starts them, and
    the files a service may keep (``marker``: ``shards/NNNNNN_<service>.json``; ``scratch``: a
    run-private folder, ``<service>_pass/``, or its part for one shard; ``clear_scratch`` deletes
    what the run wrote there, nothing else)."""

    @property
    def steps(self) -> Sequence[PipelineEntry]: ...
    @property
    def storage(self) -> Storage: ...
    @property
    def services(self) -> Mapping[str, ServiceHandle]: ...  # of the services started before this one
    def identity(self, shard: int) -> ShardIdentity: ...
    def batches(self, task: ShardTask) -> list[list[InputRecord]]: ...
    def sample(self, item: InputRecord) -> Sample: ...
    def marker(self, service: str, shard: int) -> str: ...
    def markers(self, service: str) -> list[str]: ...
    def scratch(self, service: str, shard: int | None = None) -> str: ...
    def clear_scratch(self, service: str, shard: int | None = None) -> None: ...
    def relative(self, path: str) -> str: ...


@dataclass(frozen=True)
class ServiceSetup:
    """What the runner tells a step's service at start-up. jobs: shard tasks in flight at most;
    remote: whether workers may be on other machines (then they cannot reach 127.0.0.1 of the
    run's process: ``mfsgen.runner.executors.Executor.remote`` says so, in one place); workers:
    where they are, for messages (``the Dask cluster at tcp://...``); modes: the
    ``executor.<service>`` settings (``auto``, ``inline``, ``pass``) by service name; networks:
    the executor's own place for the run's networks (Ray actors), else None."""

    jobs: int
    remote: bool
    workers: str = "the executor"
    modes: Mapping[str, str] = field(default_factory=dict)
    networks: NetworkHost | None = None

    def mode(self, service: str) -> str:
        return self.modes.get(service, "auto")


class NetworkHost(Protocol):
    """Places a network's session on the executor's own servers (Ray actors, one per GPU):
    ``serve`` opens it there and returns the workers' stand-in, an ``mfsgen.onnx.network.Served``
    (picklable; its ``run`` is the network's)."""

    def serve(self, name: str, network: Any) -> Any: ...


class ServiceError(RunLevelError):
    """A service cannot start or serve (the run stops with this message; finished shards are kept)."""


class Service:
    """An object a step's :meth:`Step.service` makes in the run's process at start-up (before any
    image), started once around the shard tasks and handed to every worker: the depth pass and the
    inpaint pass are two. name: its key in ``StepResources.provided`` (the worker's step finds
    what it is handed there), in ``summary.json`` and in ``executor`` (``executor.depth: pass``);
    mode: ``inline`` (the workers do the work themselves; nothing starts) or ``pass``.

    The runner calls :meth:`start` with the run (its return value, a picklable handle with
    ``for_shard(run, shard)``, travels to the workers in ``RunContext.services``), passes the shard
    tasks through :meth:`tasks` (a service may hand them on as it is ready for them), reports each
    finished shard to :meth:`shard_done`, and calls :meth:`stop` however the tasks end.
    """

    def __init__(self, name: str, mode: str = "inline") -> None:
        self.name, self.mode = name, mode

    def start(self, run: ServiceRun) -> ServiceHandle | None:
        return None

    def tasks(self, tasks: Iterable[ShardTask]) -> Iterable[ShardTask]:
        return tasks

    def shard_done(self, shard: int) -> None:
        pass

    def stop(self, completed: bool) -> None:
        """completed: every task finished (a service may then remove what it kept in transit)."""

    def summary(self) -> dict[str, Any]:
        return {"mode": self.mode}


class ServiceHandle(Protocol):
    """What a worker gets of a started service: the object its step is handed for one shard."""

    def for_shard(self, run: ServiceRun, shard: int) -> Any: ...


@dataclass(frozen=True)
class SameForEveryShard:
    """A service handle that hands every shard's step the same picklable value."""

    value: Any

    def for_shard(self, run: ServiceRun, shard: int) -> Any:
        return self.value


class Step:
    """A pipeline step: a name, a settings dataclass, what it needs and gives, and a call over a
    batch of live samples. Subclasses set the class attributes; :meth:`build` makes one.

    What the runner needs besides is declared here too: :meth:`problems` (what ``mfsgen
    validate`` checks on this machine), :meth:`warnings` (what it warns of), :meth:`start_up`
    (what the run's process loads before any image, failing the run there), :meth:`caches` (its
    cache folders) and :meth:`service` (an object the run's process starts once and hands to
    every worker)."""

    name: ClassVar[str]
    Settings: ClassVar[type]
    needs: ClassVar[tuple[str, ...]] = ()
    gives: ClassVar[tuple[str, ...]] = ()
    # Fields the step gives only with a setting, and that setting as a manifest writes it (the
    # depth step's confidence: ``{"depth_confidence": "flip_consistency: true"}``), so that a step
    # that needs one says what to set.
    gives_with: ClassVar[Mapping[str, str]] = {}
    # Settings whose value may name code by import path (synthesis's ``method: my_module:METHOD``):
    # the runner allows that import only where the user allowed the module, as for steps.
    code_settings: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def settings_type(cls, values: Mapping[str, Any]) -> type:
        """The settings dataclass for these raw values (a step whose settings depend on a choice,
        like synthesis's ``method``, overrides it)."""
        return cls.Settings

    @classmethod
    def requirements(cls, settings: Any) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(needs, gives): the sample fields the step reads and fills with these settings."""
        return cls.needs, cls.gives

    @classmethod
    def batch_size(cls, settings: Any) -> int | None:
        """The batch the step wants (batched inference), or None: any."""
        return None

    @classmethod
    def build(cls, settings: Any, resources: StepResources) -> Step:
        """The step for a run; most steps need only their settings."""
        return cls(settings)  # type: ignore[call-arg]

    @classmethod
    def problems(cls, settings: Any) -> list[str]:
        """What stops these settings from running on this machine (a model not pulled, a missing
        file), one message per problem naming its key (``depth.model: ...``); read-only."""
        return []

    @classmethod
    def warnings(cls, settings: Any) -> list[str]:
        """What these settings alone show to be likely a mistake, though they run (validate prints
        it, a run logs it before any image), one line each naming its key."""
        return []

    @classmethod
    def caches(cls, settings: Any) -> dict[str, str | None]:
        """The run's cache folders the step uses, by purpose (``StepResources.cache_dirs``); None:
        the output folder's ``<purpose>_cache``."""
        return {}

    @classmethod
    def start_up(cls, settings: Any, resources: StepResources) -> None:
        """Load in the run's process what the step's workers will need (kept with
        ``resources.shared``), so that a model not pulled or a spec that does not fit its graph
        fails the run before any image: raise :class:`StartUpError`."""

    @classmethod
    def check_inputs(cls, settings: Any, inputs: Sequence[InputRecord]) -> None:
        """Check the settings against the run's listed ``inputs`` (a precomputed pattern that finds
        none of their files) before any image is read: raise :class:`StartUpError`. A run calls it
        once they are listed, after :meth:`start_up`, which loads before the listing."""

    @classmethod
    def service(cls, settings: Any, resources: StepResources, setup: ServiceSetup) -> Service | None:
        """The step's service for a run (after :meth:`start_up`, with its resources), or None; a
        mode it cannot have raises ServiceError."""
        return None

    def __call__(self, samples: Sequence[Sample]) -> None:
        raise NotImplementedError


class SampleStep(Step):
    """A step that treats samples one at a time: an exception fails only that sample."""

    def __call__(self, samples: Sequence[Sample]) -> None:
        for sample in samples:
            guarded(self.name, [sample], self.process, sample)

    def process(self, sample: Sample) -> None:
        raise NotImplementedError


class Timers:
    """Seconds spent per step name, summed over a shard."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start


def guarded(stage: str, samples: Sequence[Sample], call: Any, *args: Any) -> None:
    """Run ``call(*args)``; a SampleError or any other exception fails ``samples``, not the run.

    Steps never write output (the shard writer does, outside the steps), so nothing a step raises
    is a run-level problem, except a RunLevelError (a service of the run's process is gone).
    """
    try:
        call(*args)
    except RunLevelError:
        raise
    except SampleError as error:
        for sample in samples:
            sample.fail(stage, error.code, error.detail)
    except Exception as error:  # a decoder bug on one odd file must not stop the run
        where = samples[0].source if samples else "?"
        batch = f" and the {len(samples) - 1} others of its batch" if len(samples) > 1 else ""
        # one line a batch (a model failing on every batch printed a 30-line traceback each); -v adds it
        log.warning("%s failed on %s%s: unexpected %s: %s", stage, where, batch, type(error).__name__, error)
        log.info("%s: the traceback of that failure", stage, exc_info=error)
        for sample in samples:
            sample.fail(stage, f"{stage}.unexpected", f"unexpected {type(error).__name__}: {error}")


def run_step(step: Step, samples: Sequence[Sample], timers: Timers) -> None:
    """Apply ``step`` to the samples that have not failed, timed under ``step.name``."""
    live = [s for s in samples if s.ok]
    if not live:
        return
    with timers(step.name):
        guarded(step.name, live, step, live)
