"""`mfsgen stats` (issue 11): counts, reasons, quantiles, the share of pixels above a network's range."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.stats import compute_stats, format_stats, plot_stats
from tests.helpers.shards import build_output


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("stats") / "out", n=7, failed=(2, 5))


def test_counts_reasons_and_exact_pixel_share(built):
    stats = compute_stats(built.root, max_disparity=8.0)
    assert (stats["rows"], stats["ok"], stats["failed"]) == (7, 5, 2)
    assert stats["datasets"] == {"ade20k": {"failed": 1, "ok": 2}, "coco": {"failed": 1, "ok": 3}}
    assert stats["failures_by_code"] == {"decode.not_an_image": 2}
    disparities = np.concatenate([s["disparity"].ravel() for s in built.samples.values()])
    assert stats["pixels"]["total"] == disparities.size
    assert stats["pixels"]["above_max_disparity"] == np.count_nonzero(disparities > 8.0) > 0
    assert sum(stats["pixels"]["histogram"]["counts"]) == disparities.size
    maxima = [s["disparity"].max() for s in built.samples.values()]
    assert stats["samples_above_max_disparity"] == sum(m > 8.0 for m in maxima)
    scale = stats["columns"]["scale"]["quantiles"]
    assert scale[0] <= scale[3] <= scale[-1] and sum(stats["columns"]["hole_fraction"]["histogram"]["counts"]) == 5
    text = format_stats(stats)
    assert "2 × decode.not_an_image" in text and "ade20k" in text and "pixels above 8 px:" in text
    assert "scale s (px)" in text and "hole fraction" in text and "flying-pixel fraction" in text
    assert plot_stats(stats)[:8] == b"\x89PNG\r\n\x1a\n"


def test_stats_command(built, tmp_path):
    figure = tmp_path / "s.png"
    result = CliRunner().invoke(main, ["stats", str(built.root), "-o", str(figure), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert "pixels above 192 px: 0 of" in result.stdout and figure.read_bytes()[:4] == b"\x89PNG"
    index_only = CliRunner().invoke(main, ["stats", str(built.root), "-o", str(figure), "--no-pixels"])
    assert index_only.exit_code == 0 and "pixels above" not in index_only.stdout
    assert "samples whose largest disparity exceeds 192 px: 0 of 5" in index_only.stdout
    missing = CliRunner().invoke(main, ["stats", str(tmp_path), "-o", str(figure)])
    assert missing.exit_code == 1 and missing.stderr.startswith("mfsgen: error:") and "index.parquet" in missing.stderr


@pytest.mark.parametrize(
    ("rule", "says"),
    [("hole_fractoin<0.1", "; did you mean `hole_fraction`?"), ("holes<0.1", "; columns with 'hole': hole_fraction")],
)
def test_a_keep_rule_naming_no_column_names_the_near_ones(built, rule, says):
    result = CliRunner().invoke(main, ["stats", str(built.root), "--no-pixels", "--keep", rule])
    assert result.exit_code == 2 and f"the index has no column {rule.split('<')[0]!r}{says}" in result.output


@pytest.mark.parametrize(
    ("rule", "says"),
    [
        ("dataset<3", "column 'dataset' holds text ('coco'), not numbers"),
        ("scale<=.", "is not COLUMN OP VALUE"),
        ("scale<=1e5e5", "is not COLUMN OP VALUE"),
    ],
)
def test_a_keep_rule_on_text_or_without_a_number_is_a_usage_error(built, rule, says):
    # float() of a text column or of `.` was a bare ValueError ("could not convert string to float"), exit 1
    result = CliRunner().invoke(main, ["stats", str(built.root), "--no-pixels", "--keep", rule])
    assert result.exit_code == 2 and says in result.output and "could not convert" not in result.output


def test_a_keep_rule_is_checked_against_the_index_when_no_sample_is_ok(tmp_path):
    # without an ok row to look at, a misspelt column was "keeps 0 of 0 ok samples"
    failed = build_output(tmp_path / "out", n=2, failed=(0, 1))
    result = CliRunner().invoke(main, ["stats", str(failed.root), "--no-pixels", "--keep", "hole_fractoin<0.1"])
    assert result.exit_code == 2 and "the index has no column 'hole_fractoin'; did you mean `hole_fraction`?" in result.output
    assert compute_stats(failed.root, pixels=False, keep=["hole_fraction<0.1"])["kept"] == {"hole_fraction<0.1": 0}
