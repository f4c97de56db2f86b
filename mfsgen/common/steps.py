"""The step protocol: a pipeline is a list of steps, each a call over a batch of samples.

A step has a ``name`` (its stage: the name of its timer, its summary line and its section in a
pipeline file), a frozen settings dataclass (``Settings``; the manifest schema is built from it)
and ``__call__(samples)``, which fills fields of the samples it is given. :func:`run_step` hands a
step only the samples that have not failed, times it under its name, and turns an exception into
a failure of the sample it concerns (or of the whole batch, for a batch-level exception):
failures are recorded here and nowhere else.

Adding a step::

    @dataclass(frozen=True)
    class GraySettings:
        weight: float = 1.0

    class Gray(SampleStep):
        name = "gray"
        Settings = GraySettings

        def process(self, sample: Sample) -> None:
            sample.image = np.repeat(sample.image.mean(axis=2, keepdims=True), 3, axis=2).astype(np.uint8)
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from mfsgen.common.failures import Failure, SampleError

log = logging.getLogger("mfsgen")


@dataclass
class Sample:
    """One input image on its way through a pipeline. Steps fill the fields in data-flow order.

    index, key, seed: input position, tar key, per-sample seed. root, source, dataset: where the
    image comes from. image: (H, W, 3) uint8 RGB left view; orig_size: (W, H) decoded size;
    exif_focal_px: the focal length the file's EXIF gives, pixels of ``image`` (None: none).
    depth: (H, W) float32 map of kind ``depth_kind`` (``inverse_depth`` or ``disparity``, pixels);
    depth_info: model, model_sha256, inference_size, depth_cache. result: the synthesis output.
    members: encoded tar members by field. failure: set once a step fails the sample.
    """

    index: int
    key: str
    seed: int
    root: str
    source: str
    dataset: str
    listing_error: str | None = None
    image: np.ndarray | None = None
    orig_size: tuple[int, int] | None = None
    exif_focal_px: float | None = None
    depth: np.ndarray | None = None
    depth_kind: str = "inverse_depth"
    depth_info: dict[str, Any] = field(default_factory=dict)
    result: Any = None
    members: dict[str, bytes] | None = None
    failure: Failure | None = None

    @property
    def ok(self) -> bool:
        return self.failure is None

    def fail(self, stage: str, code: str, detail: str) -> None:
        self.failure = Failure(stage, code, detail)
        self.image = self.depth = self.result = self.members = None  # free memory early


class Step:
    """A pipeline step: a name, a settings dataclass, and a call over a batch of live samples."""

    name: ClassVar[str]
    Settings: ClassVar[type]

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
        self.seconds: Counter[str] = Counter()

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
    is a run-level problem.
    """
    try:
        call(*args)
    except SampleError as error:
        for sample in samples:
            sample.fail(stage, error.code, error.detail)
    except Exception as error:  # a decoder bug on one odd file must not stop the run
        where = samples[0].source if samples else "?"
        log.warning("%s failed on %s", stage, where, exc_info=error)
        for sample in samples:
            sample.fail(stage, f"{stage}.unexpected", f"unexpected {type(error).__name__}: {error}")


def run_step(step: Step, samples: Sequence[Sample], timers: Timers) -> None:
    """Apply ``step`` to the samples that have not failed, timed under ``step.name``."""
    live = [s for s in samples if s.ok]
    if not live:
        return
    with timers(step.name):
        guarded(step.name, live, step, live)
