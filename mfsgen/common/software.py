"""The software whose code makes a shard's bytes, as one process has it, for comparing the
processes of a run (`mfsgen.runner.executors.workers`): a worker on another machine with another
mfsgen, numpy, OpenCV or ONNX Runtime writes other bytes for the same manifest and seed."""

from __future__ import annotations

import functools
import hashlib
import importlib
import platform
from collections.abc import Mapping
from pathlib import Path

# The modules whose code makes a shard's bytes (decoding, depth, warps, PNG/EXR, parquet).
BYTE_MAKERS = ("numpy", "cv2", "onnxruntime", "numba", "isal", "deflate", "OpenEXR", "pyarrow", "PIL")
# mfsgen's own files that make bytes: its code and its data (the zoo, the built-in model); not what
# else a checkout's folder may hold (an editor's backup, a note), which a wheel's install lacks.
PACKAGE_SUFFIXES = (".py", ".yaml", ".onnx")


def package_digest(package: Path) -> str:
    """A SHA-256 (12 hex digits) of the `PACKAGE_SUFFIXES` files below ``package``, names included."""
    digest = hashlib.sha256()
    files = (p for p in package.rglob("*") if p.suffix in PACKAGE_SUFFIXES and p.is_file() and "__pycache__" not in p.parts)
    for path in sorted(files):
        digest.update(f"{path.relative_to(package).as_posix()}\0".encode() + path.read_bytes())
    return digest.hexdigest()[:12]


@functools.cache
def software() -> dict[str, str]:
    """This process's Python (major.minor: a patch release changes no bytes mfsgen writes), its
    machine type (ISA-L, OpenCV and numba run other code on x86-64 and aarch64), mfsgen (its
    version and `package_digest`: two commits share a version) and the versions of
    :data:`BYTE_MAKERS`, by name."""
    import mfsgen

    python = ".".join(platform.python_version_tuple()[:2])
    found = {
        "python": python,
        "machine": platform.machine(),
        "mfsgen": f"{mfsgen.__version__} (files {package_digest(Path(mfsgen.__file__).parent)})",
    }
    for name in BYTE_MAKERS:
        try:
            found[name] = str(getattr(importlib.import_module(name), "__version__", "?"))
        except ImportError:
            found[name] = "not installed"
    return found


def differences(expected: Mapping[str, str], here: Mapping[str, str]) -> list[str]:
    """``NAME X here, Y in the run`` for each entry of ``expected`` (the run's) that ``here`` differs in."""
    return [f"{name} {here.get(name)} here, {wanted} in the run" for name, wanted in expected.items() if here.get(name) != wanted]
