"""A dataset's name (by default its folder's) and the output folder's are drawn verbatim in `mfsgen
stats`'s figure: a pair of ``$`` in one (a folder ``cost_$5_$``) was mathtext to matplotlib, and
its parse error (``ParseFatalException: Unknown symbol: \\foo``, on four lines) ended the command."""

from __future__ import annotations

import shutil

from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.hostile.test_links import _raw


def test_names_with_dollar_signs_are_drawn_as_they_are(tmp_path):
    raw = _raw(tmp_path, tmp_path / "out$\\foo$")
    shutil.move(tmp_path / "photos", tmp_path / "cost_$5_$")
    raw["inputs"] = [{"path": str(tmp_path / "cost_$5_$")}]  # its dataset name: the folder's
    run(manifest_module.validate(raw), progress=False)
    figure = tmp_path / "stats.png"
    result = CliRunner().invoke(main, ["stats", str(tmp_path / "out$\\foo$"), "--no-pixels", "-o", str(figure)])
    assert result.exit_code == 0, result.output
    assert "cost_$5_$" in result.stdout and figure.stat().st_size > 0
