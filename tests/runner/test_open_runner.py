"""docs/ARCHITECTURE.md's "What a change touches", rows "a step with a service" and "an executor
backend", proven from outside mfsgen/: this module adds both, a pipeline file and a manifest name
them, and nothing of mfsgen/ changes.

The step fails images much darker than the collection's median grey level. The median is a fact
of the whole collection, so no worker can know it: the step's service computes it once in the
run's process and hands it to every worker. The executor runs the shard tasks on a pool of
threads of the run's process.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.common.failures import SampleError
from mfsgen.common.settings import setting
from mfsgen.common.steps import (
    SameForEveryShard,
    Sample,
    SampleStep,
    Service,
    ServiceRun,
    ServiceSetup,
    ShardTask,
    StartUpError,
    StepResources,
)
from mfsgen.depth import zoo
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.executors import Executor
from mfsgen.runner.preflight import problems
from mfsgen.runner.run import RunError, run
from tests.helpers.photos import write_photos
from tests.runner.test_runner import tar_bytes

HERE = __name__  # pipelines and manifests name this module's classes as module:Class


@dataclass(frozen=True)
class RelativeBrightnessSettings:
    fraction: float = setting(0.5, minimum=0, help="images darker than this share of the collection's median grey level fail")


class MedianService(Service):
    """Reads every input once, in the run's process, before the first shard task."""

    def __init__(self, resources: StepResources) -> None:
        super().__init__(RelativeBrightnessStep.name, "pass")
        self.resources = resources
        self.grey: float | None = None
        self.done: list[int] = []
        self.handed: list[int] = []

    def start(self, run: ServiceRun) -> SameForEveryShard:
        greys = [float(cv2.imread(item.path, cv2.IMREAD_GRAYSCALE).mean()) for item in self.resources.inputs]
        self.grey = float(np.median(greys))
        return SameForEveryShard(self.grey)  # every worker gets the median

    def tasks(self, tasks: Iterable[ShardTask]) -> Iterator[ShardTask]:
        for task in tasks:  # a service sees each task before a worker does
            self.handed.append(task.shard)
            yield task

    def shard_done(self, shard: int) -> None:
        self.done.append(shard)

    def summary(self) -> dict[str, Any]:
        return {"mode": self.mode, "median_grey": self.grey, "handed": sorted(self.handed), "done": sorted(self.done)}


class RelativeBrightnessStep(SampleStep):
    name = "relative_brightness"
    Settings = RelativeBrightnessSettings
    needs = ("image",)

    def __init__(self, settings: RelativeBrightnessSettings, median: float) -> None:
        self.settings, self.median = settings, median

    @classmethod
    def service(cls, settings: RelativeBrightnessSettings, resources: StepResources, setup: ServiceSetup) -> Service:
        return MedianService(resources)

    @classmethod
    def build(cls, settings: RelativeBrightnessSettings, resources: StepResources) -> RelativeBrightnessStep:
        return cls(settings, resources.provided[cls.name])  # the service's value, in whichever process

    def process(self, sample: Sample) -> None:
        grey = float(cv2.cvtColor(sample.image, cv2.COLOR_RGB2GRAY).mean())
        if grey < self.settings.fraction * self.median:
            raise SampleError(
                "relative_brightness.too_dark", f"grey level {grey:.1f} is below {self.settings.fraction} x {self.median:.1f}"
            )


class ThreadExecutor(Executor):
    """Shard tasks on threads of the run's process (its sessions and inputs are shared)."""

    name = "threads"
    in_process = True
    _pool: ThreadPoolExecutor | None = None

    def start(self) -> None:
        if self.setup.prepare is not None:
            self.setup.prepare(*self.setup.args)
        self._pool = ThreadPoolExecutor(self.jobs, thread_name_prefix="test-shard")

    def stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def submit(self, call, *args) -> Future:
        assert self._pool is not None
        return self._pool.submit(call, *args)


PIPELINE = f"""
description: The paper's method without images much darker than the collection.
steps:
  - images
  - {HERE}:RelativeBrightnessStep: {{fraction: 0.5}}
  - depth
  - synthesis
  - encode
"""


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    write_photos(folder, 5)
    dark = cv2.imread(str(folder / "photo_02.jpg")) // 6
    cv2.imwrite(str(folder / "photo_02.jpg"), dark)
    return folder


def manifest(photos, out, pipeline, **executor):
    raw = {
        "name": "open",
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(out), "samples_per_shard": 2},
        "executor": executor,
    }
    return manifest_module.validate(raw, pipeline=str(pipeline), allow_import=[HERE])


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    path = tmp_path_factory.mktemp("pipelines") / "mfs_relative.yaml"
    path.write_text(PIPELINE)
    return path


@pytest.fixture(scope="module")
def sequential(photos, pipeline, tmp_path_factory):
    out = tmp_path_factory.mktemp("sequential") / "out"
    return out, run(manifest(photos, out, pipeline, backend="sequential"), progress=False)


def index_digests(out):
    table = pq.read_table(out / "index.parquet")
    return {c: table.column(c).to_pylist() for c in table.column_names if c.endswith("_sha256") or c in ("status", "error_code")}


def test_a_step_with_a_service_from_outside_mfsgen(sequential, photos):
    out, summary = sequential
    rows = pq.read_table(out / "index.parquet").to_pylist()
    assert [r["error_code"] for r in rows] == [None, None, "relative_brightness.too_dark", None, None]
    assert "below 0.5 x" in rows[2]["error"]
    service = summary["relative_brightness"]  # the service's summary, under its name
    greys = sorted(float(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE).mean()) for p in sorted(photos.glob("*.jpg")))
    assert service == {"mode": "pass", "median_grey": pytest.approx(greys[2]), "handed": [0, 1, 2], "done": [0, 1, 2]}
    assert "relative_brightness" in summary["stage_seconds"]


@pytest.mark.parametrize("backend", ["sequential", "loky"])
def test_a_step_with_a_service_before_depth_runs_with_the_depth_pass(sequential, photos, pipeline, tmp_path, backend):
    """The pass runs the steps before depth in the run's process: they are handed the services
    started before it, as a worker's are (a KeyError before any shard; `executor.depth: auto`
    chooses the pass on a GPU). The same bytes as inline depth."""
    reference, _ = sequential
    out = tmp_path / backend
    summary = run(manifest(photos, out, pipeline, backend=backend, n_jobs=2, depth="pass"), progress=False)
    assert summary["depth"]["mode"] == "pass" and summary["relative_brightness"]["done"] == [0, 1, 2]
    assert tar_bytes(out) == tar_bytes(reference)
    assert index_digests(out) == index_digests(reference)


def test_an_executor_backend_from_outside_mfsgen_writes_the_same_bytes(sequential, photos, pipeline, tmp_path):
    reference, _ = sequential
    out = tmp_path / "threads"
    summary = run(manifest(photos, out, pipeline, backend=f"{HERE}:ThreadExecutor", n_jobs=2), progress=False)
    assert summary["relative_brightness"]["done"] == [0, 1, 2] and summary["failed"] == 1
    assert tar_bytes(out) == tar_bytes(reference)
    assert index_digests(out) == index_digests(reference)
    resolved = (out / "manifest.resolved.yaml").read_text()
    assert f"backend: {HERE}:ThreadExecutor" in resolved


def test_the_default_pipeline_through_the_outside_backend(photos, tmp_path):
    outs = {}
    for name, executor in (
        ("sequential", {"backend": "sequential"}),
        ("threads", {"backend": f"{HERE}:ThreadExecutor", "n_jobs": 2}),
    ):
        outs[name] = tmp_path / name
        raw = {"name": "plain", "inputs": [{"path": str(photos)}], "output": {"dir": str(outs[name]), "samples_per_shard": 2}}
        run(manifest_module.validate({**raw, "executor": executor}, allow_import=[HERE]), progress=False)
    digest = {name: hashlib.sha256(b"".join(tar_bytes(out).values())).hexdigest() for name, out in outs.items()}
    assert digest["threads"] == digest["sequential"]


@pytest.mark.parametrize(
    "backend, message",
    [
        (f"{HERE}:Nowhere", "cannot be imported"),
        (f"{HERE}:RelativeBrightnessStep", "is not a subclass of mfsgen.runner.executors.Executor"),
    ],
)
def test_a_backend_that_is_not_an_executor_is_refused_before_any_work(backend, message, photos, pipeline, tmp_path):
    with pytest.raises(RunError, match=message):
        run(manifest(photos, tmp_path / "out", pipeline, backend=backend, n_jobs=2), progress=False)
    assert not (tmp_path / "out").exists()
    # validate says so too (it passed such a backend, which the run then refused)
    found = problems(manifest(photos, tmp_path / "out", pipeline, backend=backend, n_jobs=2))
    assert any(f"executor.backend '{backend}' " in problem and message in problem for problem in found), found


def test_an_outside_backend_needs_the_users_opt_in(photos, pipeline, tmp_path):
    raw = {"name": "x", "inputs": [{"path": str(photos)}], "executor": {"backend": f"{HERE}:ThreadExecutor"}}
    with pytest.raises(manifest_module.ManifestError, match=f"executor.backend '{HERE}:ThreadExecutor' is code from module"):
        manifest_module.validate(raw)
    assert manifest_module.validate(raw, allow_import=[HERE]).executor.backend == f"{HERE}:ThreadExecutor"


def test_an_unknown_backend_name_is_a_manifest_error(photos, pipeline, tmp_path):
    with pytest.raises(manifest_module.ManifestError, match="executor.backend: 'lokky' is not one of sequential, loky, dask"):
        manifest(photos, tmp_path / "out", pipeline, backend="lokky")


class NeedsALicenceStep(RelativeBrightnessStep):
    """A step whose start-up load fails (as a model not pulled does)."""

    name = "needs_a_licence"

    @classmethod
    def start_up(cls, settings: RelativeBrightnessSettings, resources: StepResources) -> None:
        raise StartUpError(f"{cls.name}: no licence file for this run")

    @classmethod
    def problems(cls, settings: RelativeBrightnessSettings) -> list[str]:
        return [f"{cls.name}.fraction: {settings.fraction} needs a licence file"]


def test_what_a_step_declares_for_validate_and_start_up(photos, tmp_path):
    path = tmp_path / "licensed.yaml"
    path.write_text(PIPELINE.replace("RelativeBrightnessStep: {fraction: 0.5}", "NeedsALicenceStep: {fraction: 0.25}"))
    resolved = manifest(photos, tmp_path / "out", path, backend="sequential")
    assert problems(resolved) == ["needs_a_licence.fraction: 0.25 needs a licence file"]
    with pytest.raises(RunError, match="needs_a_licence: no licence file for this run"):
        run(resolved, progress=False)
    assert not (tmp_path / "out" / "shards").exists()  # before any image


def test_validate_names_a_model_fill_that_cannot_load(photos, tmp_path, monkeypatch):
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "cache"))
    zoo_model = next(iter(zoo.INPAINT_ZOO))
    cases = {zoo_model: f"zoo model {zoo_model!r} is not downloaded", str(tmp_path / "gone.onnx"): "file not found"}
    for model, expected in cases.items():
        raw = {
            "name": "fill",
            "inputs": [{"path": str(photos)}],
            "synthesis": {"fill": "inpaint_model", "inpaint_model": {"model": model}},
        }
        found = problems(manifest_module.validate(raw))
        assert [p for p in found if p.startswith("synthesis.inpaint_model: ") and expected in p], found
