"""Where shard tasks run: one small interface (:class:`Executor`), one class per backend.

``executor.backend`` names the class: a registered name (:data:`EXECUTORS`) or, for an executor
of the user's own, ``module:Class`` (imported when the run starts, never when a manifest is only
read); ``n_jobs: 1`` runs in this process where the backend allows it (``Executor.one_job_here``).
A backend that ships with mfsgen is one module here and its class in :data:`EXECUTORS`
(docs/ARCHITECTURE.md).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, Literal

from joblib.externals.loky import cpu_count

from mfsgen.common.constants import MAX_THREADS
from mfsgen.common.imports import ImportPathError, by_name, import_named, subclass_of
from mfsgen.common.settings import did_you_mean, setting
from mfsgen.runner.executors.base import MAX_SHARD_ATTEMPTS, Executor, ExecutorError, ShardTask, WorkerSetup
from mfsgen.runner.executors.dask import DaskExecutor
from mfsgen.runner.executors.loky import LokyExecutor
from mfsgen.runner.executors.ray import RayExecutor
from mfsgen.runner.executors.sequential import SequentialExecutor

EXECUTORS: dict[str, type[Executor[Any]]] = by_name(SequentialExecutor, LokyExecutor, DaskExecutor, RayExecutor)
# Where a step's service does its work (``executor.<service>``: see `mfsgen.common.steps.Service`).
ServiceMode = Literal["auto", "inline", "pass"]

__all__ = [
    "EXECUTORS",
    "MAX_SHARD_ATTEMPTS",
    "Executor",
    "ExecutorError",
    "ExecutorSettings",
    "ShardTask",
    "WorkerSetup",
    "effective_jobs",
    "network_threads",
    "executor_class",
    "make_executor",
]


# The most workers a run may have: loky's pool counts them in a C int (an OverflowError above it).
MAX_JOBS = 2**31 - 1


@dataclass(frozen=True)
class ExecutorSettings:
    backend: str = setting(
        "loky",
        pattern=r"^([A-Za-z_]\w*|[A-Za-z_][\w.]*:[A-Za-z_]\w*)$",
        help=f"{', '.join(EXECUTORS)}, or module:Class for an executor of your own (an Executor subclass)",
    )
    n_jobs: int = setting(-1, minimum=-1, maximum=MAX_JOBS, help="workers; -1: all cores (0 is not allowed)")
    threads: int | None = setting(
        None,
        minimum=1,
        maximum=MAX_THREADS,
        help="ONNX Runtime's threads in every process (null: 1; the networks' floats depend on the count, so it is "
        "part of what the bytes are: resume a run with the same) and OpenCV's per worker (null: the cores divided "
        "among the workers)",
    )
    address: str | None = setting(
        None,
        help="dask: scheduler address (tcp://host:8786); ray: auto (a running cluster, RAY_ADDRESS included), local, "
        "host:port or ray://host:port; null starts a local cluster (ray: joins RAY_ADDRESS's when it is set)",
    )
    allowed_failures: int = setting(
        MAX_SHARD_ATTEMPTS - 1,
        minimum=0,
        help="times a shard may be running on a worker that dies before the run stops (loky, ray, a local dask "
        "cluster; a dask cluster given by address: its scheduler's distributed.scheduler.allowed-failures)",
    )
    actor_gpus: float = setting(
        1.0,
        minimum=0,
        help="ray, with executor.depth or executor.inpaint pass: GPUs each network actor holds (one actor per that "
        "many GPUs of the cluster, each with every network of the run; one actor on a CPU when the cluster has none)",
    )
    depth: ServiceMode = setting(
        "auto",
        help="where the depth network runs: inline (in every worker), pass (one session in this process, "
        "ahead of the workers, through the depth cache), auto (pass when the provider is an accelerator)",
    )
    inpaint: ServiceMode = setting(
        "auto",
        help="where the model fill's network (synthesis.fill: inpaint_model) runs: inline (in every worker), pass (one "
        "session in this process, serving the workers' batches over 127.0.0.1; not with remote workers), auto (pass "
        "when the provider is an accelerator)",
    )

    def __post_init__(self) -> None:
        if self.n_jobs == 0:
            raise ValueError("n_jobs: 0 is not allowed; -1 means all cores")
        if ":" not in self.backend and self.backend not in EXECUTORS:
            raise ValueError(
                f"backend: {self.backend!r} is not one of {', '.join(EXECUTORS)} (or module:Class)"
                f"{did_you_mean(self.backend, EXECUTORS)}"
            )

    def address_problem(self) -> str | None:
        """What to say of an address beside a backend that joins no cluster (loky: ignored, the run
        went on this machine alone while its user thought it on the cluster), else None. A user's
        manifest is checked, not the settings: an output folder's record holds what its run was
        given (mfsgen took one before), and curate makes samples again with a sequential executor."""
        if self.address is None or self.backend not in EXECUTORS or EXECUTORS[self.backend].joins_address:
            return None
        joining = ", ".join(name for name, cls in EXECUTORS.items() if cls.joins_address)
        return (
            f"executor.address: {self.address!r} names a cluster, but backend {self.backend!r} runs on this machine: "
            f"set backend to the cluster's ({joining}), or leave address out"
        )

    def service_modes(self) -> dict[str, str]:
        """The ``executor.<service>`` settings by service name (``{"depth": "auto", ...}``)."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.type == "ServiceMode"}


def executor_class(backend: str) -> type[Executor[Any]]:
    """The executor class ``backend`` names: a registered name, or ``module:Class`` (imported now)."""
    if backend in EXECUTORS:
        return EXECUTORS[backend]
    try:
        expected = "a subclass of mfsgen.runner.executors.Executor"
        found: type[Executor[Any]] = import_named(backend, "executor.backend", subclass_of(Executor), expected)
    except ImportPathError as error:
        raise ExecutorError(str(error)) from error
    return found


def usable_cores() -> int:
    """The cores this process may use: the machine's, bounded by its CPU affinity and its cgroup
    quota (a container's share), as loky counts them."""
    return int(cpu_count())


def effective_jobs(settings: ExecutorSettings) -> int:
    """Workers: ``n_jobs``, or one per usable core for -1."""
    return usable_cores() if settings.n_jobs < 0 else settings.n_jobs


def network_threads(settings: ExecutorSettings) -> int:
    """ONNX Runtime's intra-op threads in every process of the run: ``threads``, else 1.

    ONNX Runtime cuts an operator's work into blocks by its thread count, and some kernels'
    results depend on where a block starts and ends (Softplus: the last bit of some floats), so
    a network's output depends on the thread count.
    It is therefore a setting, never derived from ``n_jobs`` or the machine's cores: the same
    manifest gives the same bytes on any backend, worker count and machine.
    """
    return settings.threads or 1


def make_executor(settings: ExecutorSettings, threads: int, setup: WorkerSetup) -> Executor[Any]:
    """The executor of ``settings``; one job runs in this process where the backend allows it."""
    jobs, chosen = effective_jobs(settings), executor_class(settings.backend)
    if jobs == 1 and chosen.one_job_here:
        chosen = SequentialExecutor
    executor = chosen(jobs, threads, setup, settings.address, settings.allowed_failures)
    executor.configure(settings)
    return executor
