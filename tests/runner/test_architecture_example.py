"""docs/ARCHITECTURE.md's "Adding a step" example, run as written: the module and the pipeline
are copied out of the document, nothing else changes."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import yaml

from tests.helpers.photos import write_photos

REPO = Path(__file__).resolve().parents[2]


def example_blocks() -> tuple[str, str]:
    """The example step module and its pipeline file, from the section "Adding a step"."""
    section = (REPO / "docs" / "ARCHITECTURE.md").read_text().split("### Adding a step", 1)[1].split("\n### ", 1)[0]
    python = re.search(r"```python\n# my_filters.py\n(.*?)```", section, re.S)
    pipeline = re.search(r"```yaml\n# pipelines/mfs_bright.yaml\n(.*?)```", section, re.S)
    assert python and pipeline, "the example blocks are gone from docs/ARCHITECTURE.md"
    return python.group(1), pipeline.group(1)


def test_the_documented_step_runs_from_its_own_module_and_a_pipeline_file(tmp_path):
    module, pipeline = example_blocks()
    (tmp_path / "my_filters.py").write_text(module)
    (tmp_path / "mfs_bright.yaml").write_text(pipeline)
    photos = tmp_path / "photos"
    write_photos(photos, 3)
    dark = cv2.imread(str(photos / "photo_01.jpg")) // 8  # mean grey well below 40
    cv2.imwrite(str(photos / "photo_01.jpg"), dark)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        yaml.safe_dump(
            {
                "name": "bright",
                "inputs": [{"path": str(photos)}],
                "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 2},
            }
        )
    )
    command = [
        *(sys.executable, "-m", "mfsgen.cli", "run", str(manifest), "--no-progress", "--n-jobs", "1"),
        *("--pipeline", str(tmp_path / "mfs_bright.yaml"), "--set", "brightness.min_mean=40", "--allow-import", "my_filters"),
    ]
    env = {"PYTHONPATH": f"{tmp_path}:{REPO}"}
    done = subprocess.run(command, capture_output=True, text=True, env={**__import__("os").environ, **env}, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert [r["error_code"] for r in rows] == [None, "brightness.too_dark", None]
    assert "is below 40.0" in rows[1]["error"]
    summary = yaml.safe_load((tmp_path / "out" / "summary.json").read_text())
    assert "brightness" in summary["stage_seconds"] and summary["ok"] == 2
    resolved = yaml.safe_load((tmp_path / "out" / "manifest.resolved.yaml").read_text())
    assert resolved["brightness"] == {"min_mean": 40.0}
    assert np.isfinite(rows[0]["disp_max"])
