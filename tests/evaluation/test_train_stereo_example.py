"""examples/train_stereo.py --tiny on shards made here: the loss goes down, evaluation runs, and the
exported ONNX gives `mfsgen eval --model` the same figures."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from tests.helpers.shards import build_output

ROOT = Path(__file__).resolve().parents[2]


def test_tiny_training_run(tmp_path):
    build_output(tmp_path / "data", n=6, size=(96, 64))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    data, train = str(tmp_path / "data"), str(tmp_path / "train")
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples/train_stereo.py"), data, "--tiny", "--out", train],
        check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "loss" in done.stdout and "Motorcycle" in done.stdout
    summary = json.loads((tmp_path / "train/summary.json").read_text())
    losses = [entry["loss"] for entry in summary["loss"]]
    assert summary["steps"] == len(losses) == 40
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    report = json.loads((tmp_path / "train/middlebury_metrics.json").read_text())
    assert [image["name"] for image in report["images"]] == ["Motorcycle"]
    assert np.isfinite(report["mean"]["epe_all"]) and 0 <= report["mean"]["bad2_all"] <= 100
    assert summary["checkpoints"][-1]["mean"] == pytest.approx(report["mean"])

    result = CliRunner().invoke(
        main,
        ["eval", "--benchmark", "middlebury", "--root", str(tmp_path / "train/motorcycle"), "--split", "all",
         "--model", str(tmp_path / "train/stereo.onnx"), "--out", str(tmp_path / "again"), "--no-progress"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    again = json.loads((tmp_path / "again/middlebury_metrics.json").read_text())
    assert again["images"][0]["epe_all"] == pytest.approx(report["images"][0]["epe_all"], rel=1e-4)


@pytest.mark.parametrize(
    ("given", "says"),
    [
        (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),  # it trained with the default batch
        (["--crop", "100", "100"], "--crop H W must be multiples of 8 (the features' stride), got 100 100"),
        # these failed only after training (the evaluation), were a traceback, or were ignored
        (["--steps", "-1"], "--steps must be at least 0, got -1"),
        (["--lr", "nan"], "--lr must be a positive number, got nan"),
        (["--max-disparity", "0"], "--max-disparity must be at least 8, got 0"),
        (["--split", "vall"], "--split must be one of val, all, got 'vall'"),
        (["--benchmark", "kitti2015"], "--benchmark applies to --eval-root: without it the Motorcycle pair"),
        (["--eval-root", "no/such/kitti"], "--eval-root no/such/kitti: middlebury: no such folder no/such/kitti"),
        (["--eval-root", ".", "--benchmark", "kitti2016"], "unknown benchmark 'kitti2016'; known: kitti2015"),
        # its summary.json replaced the run's
        (["--out", "out/demo"], "--out out/demo is the data folder out/demo or inside it"),
        (["--out", "out/demo/train"], "--out out/demo/train is the data folder out/demo or inside it"),
    ],
)
def test_arguments_the_help_rules_out_are_refused(monkeypatch, capsys, given, says):
    from tests.helpers.examples import load_script

    example = load_script("examples/train_stereo.py")
    monkeypatch.setattr(sys, "argv", ["train_stereo.py", "out/demo", *given])
    with pytest.raises(SystemExit) as exited:
        example.parse_arguments()
    assert exited.value.code == 2 and says in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["train_stereo.py", "out/demo", "--batch-size", "1", "--crop", "64", "96"])
    assert example.parse_arguments()[1].crop == [64, 96]
