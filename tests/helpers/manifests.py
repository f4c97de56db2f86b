"""Raw manifests (what a user's YAML file parses to) for tests that run a folder of images."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def folder_run(folder: Path, out: Path, samples_per_shard: int, /, **sections: dict[str, Any]) -> dict[str, Any]:
    """A sequential run of every image under `folder` into `out`; sections: further manifest
    sections (``images={"max_long_side": 96}``), which replace the defaults of the same name."""
    raw: dict[str, Any] = {
        "name": "test",
        "inputs": [{"path": str(folder)}],
        "output": {"dir": str(out), "samples_per_shard": samples_per_shard},
        "executor": {"backend": "sequential"},
    }
    return raw | sections
