"""examples/train_stereo.py --views: multi-baseline training on a many-view output, a few CPU steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from tests.helpers.shards import build_output

ROOT = Path(__file__).resolve().parents[2]


def test_multi_baseline_training_runs_on_pairs_of_views(tmp_path):
    build_output(tmp_path / "data", n=4, size=(96, 64), settings={"views": [-1.0, 0.5, 1.0, 2.0]})
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    command = [sys.executable, str(ROOT / "examples/train_stereo.py"), str(tmp_path / "data"), "--tiny", "--steps", "8"]
    done = subprocess.run(
        [*command, "--views", "pair", "--out", str(tmp_path / "train")],
        check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    summary = json.loads((tmp_path / "train/summary.json").read_text())
    assert summary["views"] == "pair" and summary["steps"] == 8
    assert all(np.isfinite(entry["loss"]) for entry in summary["loss"])
