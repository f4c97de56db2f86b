"""What every worker of a cluster must share with the run's process, checked before any shard.

A worker on another machine runs its own install: another mfsgen (a commit apart has the same
``__version__``) or another numpy, OpenCV or ONNX Runtime writes other bytes for the same manifest
and seed, without any error. It may also lack a module the run's steps come from (a step of the
user's own), or not see the run's local output folder or input images. Each worker therefore
reports (:func:`report_here`) its software, whether it can load the run's tasks, and which of the
run's local paths it sees; the run's process compares the reports with its own and refuses the
run naming each worker and what differs (:func:`check_workers`). A worker that joins later is
checked by each of its shard tasks alike (`mfsgen.runner.shard.RemoteShardCall`).
"""

from __future__ import annotations

import os
import pickle
import secrets
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from mfsgen.common import storage
from mfsgen.common.software import differences, software
from mfsgen.common.steps import InputRecord
from mfsgen.runner.executors.base import Executor, ExecutorError
from mfsgen.shards.layout import WORKER_PROBE_PREFIX

# Input images a worker looks for: the first of each input root, at most this many.
INPUT_PROBES = 8


@dataclass(frozen=True)
class WorkerCheck:
    """What a worker checks: the run's software (:func:`software`), its pickled shard context,
    a probe file the run's process wrote in a local output folder (None: object storage), and
    local input images (one per root)."""

    software: Mapping[str, str]
    tasks: bytes
    probe: str | None
    inputs: tuple[str, ...]


@dataclass(frozen=True)
class WorkerReport:
    """A worker's answer: the versions that differ, why it cannot load the run's tasks (None: it
    can), whether it sees the probe, and the input images it does not see."""

    differences: tuple[str, ...]
    load_error: str | None
    sees_output: bool
    missing_inputs: tuple[str, ...]


def report_here(check: WorkerCheck) -> WorkerReport:
    """Run on a worker: its :class:`WorkerReport` for ``check``."""
    try:
        pickle.loads(check.tasks)
        load_error = None
    except Exception as error:  # noqa: BLE001 - an import, attribute or pickling error: reported by name
        load_error = f"{type(error).__name__}: {error}"
    return WorkerReport(
        tuple(differences(check.software, software())),
        load_error,
        check.probe is None or os.path.isfile(check.probe),
        tuple(path for path in check.inputs if not os.path.isfile(path)),
    )


def _problems(report: WorkerReport | BaseException, out: str) -> list[str]:
    """What a report (or the error of a worker that could not run the check) says is wrong."""
    if isinstance(report, BaseException):
        cause = str(report).strip().splitlines()[0] if str(report).strip() else type(report).__name__
        return [f"cannot run mfsgen's worker check ({cause}): its mfsgen is not the run's"]
    problems = []
    if report.differences:
        problems.append(f"other software ({'; '.join(report.differences)}): its shards may differ from the run's in bytes")
    if report.load_error is not None:
        problems.append(f"cannot load the run's steps ({report.load_error}): install their module there")
    if not report.sees_output:
        problems.append(
            f"output.dir {out} is a local folder it does not see: put the output on a file system every "
            "worker mounts at the same path, or on object storage (s3://...)"
        )
    if report.missing_inputs:
        missing = ", ".join(report.missing_inputs)
        problems.append(f"does not see the input images {missing}: put them where every worker sees them")
    return problems


def _probed_inputs(inputs: Sequence[InputRecord]) -> tuple[str, ...]:
    firsts: dict[str, str] = {}
    for item in inputs:
        if item.error is None and storage.is_local(item.root) and len(firsts) < INPUT_PROBES:
            firsts.setdefault(item.root, storage.join(item.root, item.source))
    return tuple(firsts.values())


def check_workers(executor: Executor[Any], context: Any, inputs: Sequence[InputRecord]) -> None:
    """Refuse the run, before any shard, when a worker of a remote executor differs from this
    process (see the module); ``context`` is the run's `RunContext`. Raises ExecutorError."""
    if not executor.remote:
        return
    layout = context.layout
    probe = storage.join(layout.root, f"{WORKER_PROBE_PREFIX}{secrets.token_hex(8)}") if layout.is_local else None
    if probe is not None:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600))
    try:
        check = WorkerCheck(software(), pickle.dumps(context), probe, _probed_inputs(inputs))
        reports = executor.on_every_worker(report_here, check)
    finally:
        if probe is not None:
            os.remove(probe)
    workers_by_problems: defaultdict[tuple[str, ...], list[str]] = defaultdict(list)
    for worker, report in sorted(reports.items()):
        problems = tuple(_problems(report, layout.root))
        if problems:
            workers_by_problems[problems].append(worker)
    if workers_by_problems:
        raise ExecutorError(
            " | ".join(
                f"{executor.worker_kind} at {', '.join(where)}: {'; '.join(problems)}"
                for problems, where in workers_by_problems.items()
            )
        )
