"""examples/train_stereo.py --views: multi-baseline training on a many-view output, a few CPU steps."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def test_views_on_an_output_without_them_is_a_usage_error(tmp_path, monkeypatch, capsys):
    # the loader's refusal, not its traceback
    from tests.helpers.examples import load_script

    build_output(tmp_path / "data", n=2, size=(96, 64))
    example = load_script("examples/train_stereo.py")
    for views, says in (("pair", "views"), ("0,7", "7")):
        argv = ["train_stereo.py", str(tmp_path / "data"), "--tiny", "--views", views, "--out", str(tmp_path / "train")]
        monkeypatch.setattr(sys, "argv", argv)
        with pytest.raises(SystemExit) as exited:
            example.main()
        error = capsys.readouterr().err
        assert exited.value.code == 2 and "train_stereo.py: error:" in error and says in error, error
