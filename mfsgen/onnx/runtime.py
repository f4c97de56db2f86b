"""ONNX Runtime: the execution providers, sessions and one inference call (with I/O binding on CUDA)."""

from __future__ import annotations

import functools
import importlib.metadata
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

try:
    import onnxruntime as ort
except ImportError as error:  # neither extra was chosen at install time
    raise ImportError(
        "ONNX Runtime is not installed: pip install onnxruntime (or, on a CUDA machine, onnxruntime-gpu)"
    ) from error

from mfsgen.onnx.download import cache_dir, not_a_model_file
from mfsgen.onnx.tensors import ModelSpecError

# Preference order for `providers: auto`. TensorRT builds an engine per input shape, which is
# minutes of start-up for every new size, so it is only chosen for fixed-size inputs.
AUTO_PROVIDERS = (
    "TensorrtExecutionProvider",
    "CUDAExecutionProvider",
    "ROCMExecutionProvider",
    "CoreMLExecutionProvider",
    "DmlExecutionProvider",
    "CPUExecutionProvider",
)
# Providers that run the network on a device other than the CPU: with one of them first, a run
# serves the network from one pass in its own process (`executor.depth` / `executor.inpaint: auto`).
ACCELERATOR_PROVIDERS = frozenset(AUTO_PROVIDERS) - {"CPUExecutionProvider"}
# Distributions that all install the `onnxruntime` module: two of them overwrite each other's files,
# and the one installed last decides which providers exist (CUDA disappears when the CPU package
# lands over the GPU one).
RUNTIME_DISTRIBUTIONS = ("onnxruntime", "onnxruntime-gpu", "onnxruntime-directml", "onnxruntime-openvino")
# Older runtimes read a model's external data (its weights in other files) from wherever the model
# says: `../../x`, an absolute path, a link leading out (1.24 refuses those for dense tensors, 1.27
# for sparse ones too). A downloaded model could so read the user's files into its weights. Checked
# at each session, because a swapped distribution (onnxruntime-gpu) escapes pip's requirement.
MIN_RUNTIME = (1, 27)


def installed_runtimes(version: Callable[[str], str] = importlib.metadata.version) -> list[str]:
    """The ONNX Runtime distributions of :data:`RUNTIME_DISTRIBUTIONS` that are installed.

    version: the metadata lookup (``importlib.metadata.version``; raises PackageNotFoundError).
    """
    found = []
    for name in RUNTIME_DISTRIBUTIONS:
        try:
            version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
        found.append(name)
    return found


def runtime_conflict(installed: Sequence[str]) -> str | None:
    """A warning for more than one installed ONNX Runtime distribution, else None."""
    if len(installed) < 2:
        return None
    keep = next(name for name in installed if name != "onnxruntime")
    return (
        f"{' and '.join(installed)} are installed side by side; they share the onnxruntime module, so "
        f"one overwrote the other and its execution providers may be missing (available now: "
        f"{', '.join(ort.get_available_providers())}). Keep one: "
        f"pip uninstall -y {' '.join(installed)} && pip install {keep}"
    )


@functools.cache
def warn_about_runtimes() -> None:
    """Warn once per process when several ONNX Runtime distributions are installed."""
    message = runtime_conflict(installed_runtimes())
    if message is not None:
        warnings.warn(message, RuntimeWarning, stacklevel=4)  # the caller of the model loader


def resolve_providers(requested: str | Sequence[str] | None, available: Sequence[str], fixed_size: bool) -> list[str]:
    """ONNX Runtime execution providers to use, in priority order.

    requested: ``auto``/None keeps those of :data:`AUTO_PROVIDERS` that are available (TensorRT
    only for fixed-size inputs; CPU is always last); a list is used as given, and each must be
    available.
    """
    if requested is None or requested == "auto":
        return [p for p in AUTO_PROVIDERS if p in available and (fixed_size or p != "TensorrtExecutionProvider")]
    if isinstance(requested, str) or not isinstance(requested, Sequence) or not requested:
        raise ModelSpecError(f"providers must be 'auto' or a non-empty list of provider names, got {requested!r}")
    missing = [p for p in requested if p not in available]
    if missing:
        raise ModelSpecError(
            f"execution providers {missing} are not offered by this onnxruntime; available: {list(available)} "
            "(onnxruntime-gpu instead of onnxruntime brings CUDA and TensorRT: see the README, 'Installing')"
        )
    return list(requested)


def provider_order(requested: str | Sequence[str] | None, fixed_size: bool) -> list[str]:
    """:func:`resolve_providers` against this onnxruntime (warning once about a mixed install)."""
    warn_about_runtimes()
    return resolve_providers(requested, ort.get_available_providers(), fixed_size)


_sessions_created = 0


def sessions_created() -> int:
    """How many ONNX Runtime sessions this process has opened (each one loads a model copy)."""
    return _sessions_created


def check_runtime_version(version: str) -> None:
    """ModelSpecError for an ONNX Runtime ``version`` older than `MIN_RUNTIME`."""
    found = tuple(int(part) for part in re.findall(r"\d+", version)[:2])
    if found < MIN_RUNTIME:
        raise ModelSpecError(
            f"onnxruntime {version} loads a model's external data from outside its folder (a model could read "
            f"your files); mfsgen needs {'.'.join(map(str, MIN_RUNTIME))} or later: pip install -U onnxruntime "
            "(or onnxruntime-gpu, whichever is installed)"
        )


def create_session(path: Path, providers: Sequence[str], threads: int | None) -> ort.InferenceSession:
    """An ONNX Runtime session: ``threads`` intra-op threads (None: all cores), one inter-op."""
    global _sessions_created
    check_runtime_version(ort.__version__)
    _sessions_created += 1
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or 0
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3  # errors only: provider fallbacks are not the user's problem
    # TensorRT engines take minutes to build: keep them beside the downloaded models.
    trt = {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(cache_dir() / "tensorrt")}
    chosen = [(p, trt) if p == "TensorrtExecutionProvider" else p for p in providers]
    try:
        return ort.InferenceSession(str(path), options, providers=chosen)
    except Exception as error:  # onnxruntime raises its own Fail/InvalidGraph/RuntimeException types
        problem = not_a_model_file(path)
        if problem is not None:
            raise ModelSpecError(problem) from error
        if isinstance(error, ort.capi.onnxruntime_pybind11_state.InvalidProtobuf):  # not a model: as `models inspect` says
            raise ModelSpecError(f"{path} is not a readable ONNX model (onnxruntime cannot parse it)") from error
        raise ModelSpecError(f"onnxruntime cannot load {path}: {error}") from error


def run_session(
    session: ort.InferenceSession, names: Sequence[str], feeds: Mapping[str, np.ndarray], provider_order: Sequence[str]
) -> list[np.ndarray]:
    """The outputs ``names`` of one inference call of a session opened with ``provider_order``.
    On CUDA through I/O binding: ONNX Runtime allocates the outputs on the device and copies them
    back once, after the run (not verified on a GPU here)."""
    cuda = "CUDAExecutionProvider"
    if cuda not in provider_order or session.get_providers()[0] != cuda:
        outputs: list[np.ndarray] = session.run(list(names), dict(feeds))
        return outputs
    binding = session.io_binding()
    for name, value in feeds.items():
        binding.bind_cpu_input(name, value)
    for name in names:
        binding.bind_output(name, "cuda")
    session.run_with_iobinding(binding)
    copied: list[np.ndarray] = binding.copy_outputs_to_cpu()
    return copied
