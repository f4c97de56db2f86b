"""The step protocol: failed samples are skipped, exceptions become failures of their sample."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pytest

from mfsgen.common.failures import Failure, SampleError
from mfsgen.common.steps import Sample, SampleStep, Step, Timers, run_step


def samples(n: int) -> list[Sample]:
    return [Sample(i, f"{i:09d}", i, "/root", f"img{i}.jpg", "d") for i in range(n)]


@dataclass(frozen=True)
class MarkSettings:
    fail_on: int = -1


class Mark(SampleStep):
    name = "mark"
    Settings = MarkSettings

    def __init__(self, settings: MarkSettings) -> None:
        self.settings = settings
        self.seen: list[int] = []

    def process(self, sample: Sample) -> None:
        self.seen.append(sample.index)
        if sample.index == self.settings.fail_on:
            raise RuntimeError("boom")
        if sample.index == 0:
            raise SampleError("mark.zero", "index zero is refused")
        sample.exif_focal_px = 1.0  # a field the step fills


def test_a_failing_sample_fails_alone_and_is_skipped_by_later_steps():
    batch, timers = samples(4), Timers()
    first, second = Mark(MarkSettings(fail_on=2)), Mark(MarkSettings())
    run_step(first, batch, timers)
    run_step(second, batch, timers)
    assert batch[0].failure == Failure("mark", "mark.zero", "index zero is refused")
    assert batch[0].failure.reason == "mark: index zero is refused"
    assert batch[2].failure == Failure("mark", "mark.unexpected", "unexpected RuntimeError: boom")
    assert second.seen == [1, 3]  # failed samples never reach a later step
    assert [s.ok for s in batch] == [False, True, False, True]
    assert timers.seconds["mark"] > 0


def test_a_batch_step_exception_fails_the_whole_batch(caplog):
    class Explode(Step):
        name = "explode"

        def __call__(self, batch):
            raise ValueError("onnxruntime rejected the batch")

    batch = samples(3)
    with caplog.at_level(logging.WARNING, logger="mfsgen"):
        run_step(Explode(), batch, Timers())
    assert {s.failure.code for s in batch} == {"explode.unexpected"}
    # one line, no traceback (a model failing on every batch printed 30 lines a batch); -v adds it
    [record] = caplog.records
    assert record.exc_info is None and record.getMessage() == (
        f"explode failed on {batch[0].source} and the 2 others of its batch: "
        "unexpected ValueError: onnxruntime rejected the batch"
    )
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="mfsgen"):
        run_step(Explode(), samples(1), Timers())
    assert [r.exc_info is not None for r in caplog.records] == [False, True]


def test_failing_a_sample_frees_its_arrays():
    sample = samples(1)[0]
    sample.image = object()
    sample.fail("images", "decode.truncated", "corrupt or truncated JPEG file")
    assert sample.image is None and sample.failure.reason == "decode: corrupt or truncated JPEG file"


def test_reason_codes_are_dotted():
    with pytest.raises(ValueError, match="stage.reason"):
        SampleError("nodot", "x")
