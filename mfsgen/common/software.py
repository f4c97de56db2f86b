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
BYTE_MAKERS = ("numpy", "cv2", "onnxruntime", "numba", "deflate", "OpenEXR", "pyarrow", "PIL")


@functools.cache
def software() -> dict[str, str]:
    """This process's Python, mfsgen (its version and a SHA-256 of its package's files: two commits
    share a version) and the versions of :data:`BYTE_MAKERS`, by name."""
    import mfsgen

    package = Path(mfsgen.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(p for p in package.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        digest.update(f"{path.relative_to(package).as_posix()}\0".encode() + path.read_bytes())
    found = {"python": platform.python_version(), "mfsgen": f"{mfsgen.__version__} (files {digest.hexdigest()[:12]})"}
    for name in BYTE_MAKERS:
        try:
            found[name] = str(getattr(importlib.import_module(name), "__version__", "?"))
        except ImportError:
            found[name] = "not installed"
    return found


def differences(expected: Mapping[str, str], here: Mapping[str, str]) -> list[str]:
    """``NAME X here, Y in the run`` for each entry of ``expected`` (the run's) that ``here`` differs in."""
    return [f"{name} {here.get(name)} here, {wanted} in the run" for name, wanted in expected.items() if here.get(name) != wanted]
