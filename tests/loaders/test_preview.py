import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.preview import (
    FOOTER_HEIGHT,
    HEADER_HEIGHT,
    LABEL_HEIGHT,
    colourise_disparity,
    contact_sheet,
)
from tests.helpers.shards import build_output


def sample(rng, h=20, w=30):
    return {
        "left": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        "right": rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
        "disparity": rng.random((h, w), dtype=np.float32) * 100,
        "covered": rng.random((h, w)) > 0.2,
    }


def test_contact_sheet_has_one_row_per_sample():
    rng = np.random.default_rng(0)
    sheet = contact_sheet([sample(rng), sample(rng)], width=240)
    assert sheet.shape == (HEADER_HEIGHT + 2 * 40 + FOOTER_HEIGHT, 240, 3) and sheet.dtype == np.uint8
    with pytest.raises(ValueError, match="at least one"):
        contact_sheet([])


def test_near_is_brighter_than_far():
    colours = colourise_disparity(np.array([[1.0, 100.0]], np.float32))
    assert colours[0, 1].astype(int).sum() > colours[0, 0].astype(int).sum()


def test_preview_command_writes_a_png(tmp_path):
    built = build_output(tmp_path / "out", 3)
    result = CliRunner().invoke(main, ["preview", str(built.root), "--count", "2", "-o", str(tmp_path / "p.png")])
    assert result.exit_code == 0, result.stderr
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    missing = CliRunner().invoke(main, ["preview", str(tmp_path), "-o", str(tmp_path / "q.png")])
    assert missing.exit_code == 1 and "index.parquet" in missing.stderr
    jpeg = CliRunner().invoke(main, ["preview", str(built.root), "-o", str(tmp_path / "p.jpg")])
    assert jpeg.exit_code == 2 and "the sheet is a PNG: name it p.png\n" in jpeg.stderr and not (tmp_path / "p.jpg").exists()


def test_preview_draws_into_the_folders_own_sheet_by_default(tmp_path, monkeypatch):
    # not ./preview.png in whatever folder the command was typed in
    built = build_output(tmp_path / "out", 3)
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["preview", str(built.root), "--count", "2"])
    assert result.exit_code == 0, result.stderr
    assert result.stdout == f"{built.root / 'preview.png'}\n" and not (tmp_path / "preview.png").exists()
    assert (built.root / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    remote = CliRunner().invoke(main, ["preview", "memory://nowhere/out"])
    assert remote.exit_code == 2 and "is not on this machine: name the sheet's file with --output FILE.png" in remote.stderr


def test_columns_are_titled_and_the_colour_bar_spans_the_disparity_range():
    rng = np.random.default_rng(1)
    samples = [sample(rng), sample(rng)]
    samples[1]["disparity"][0, 0] = 150.0  # the sheet's largest disparity
    sheet = contact_sheet(samples, width=800)
    header = sheet[:HEADER_HEIGHT]
    for n in range(4):  # text (bright pixels) over every column
        assert (header[:, n * 200 : (n + 1) * 200].max(axis=2) > 150).sum() > 20, n
    footer = sheet[-FOOTER_HEIGHT:]
    bar = footer[6:20, 400:600]
    expected = colourise_disparity(np.linspace(0, 150, 200, dtype=np.float32)[None, :], 150.0)[0]
    np.testing.assert_array_equal(bar[5], expected)
    assert (footer[:, :400] == footer[0, 0]).all() and (footer[:, 600:] == footer[0, 0]).all()
    # one scale for the whole sheet: the first row is coloured against the second row's maximum
    one = contact_sheet(samples[:1], width=800, max_disparity=150.0)
    np.testing.assert_array_equal(sheet[: HEADER_HEIGHT + 40], one[: HEADER_HEIGHT + 40])
    assert not np.array_equal(
        contact_sheet(samples[:1], width=800)[HEADER_HEIGHT : HEADER_HEIGHT + 40], one[HEADER_HEIGHT : HEADER_HEIGHT + 40]
    )


def test_preview_count_is_clamped_to_the_run_and_capped(tmp_path):
    built = build_output(tmp_path / "out", 3)
    output = tmp_path / "p.png"
    result = CliRunner().invoke(main, ["preview", str(built.root), "--count", "10", "-o", str(output)])
    assert result.exit_code == 0 and "has 3 successful samples; showing all 3" in result.stderr
    import cv2

    # 3 rows, 96x64 each at 300 px wide, each under its label
    assert cv2.imread(str(output)).shape[0] == HEADER_HEIGHT + 3 * (200 + LABEL_HEIGHT) + FOOTER_HEIGHT
    too_many = CliRunner().invoke(main, ["preview", str(built.root), "--count", "500", "-o", str(tmp_path / "q.png")])
    assert too_many.exit_code == 2 and "1<=x<=64" in too_many.stderr and not (tmp_path / "q.png").exists()


def test_every_view_is_a_column_in_baseline_order_and_a_missing_one_is_empty():
    """Extra views (synthesis.views) sit beside left and right by baseline; a sample of a sheet
    without one of them leaves its cell the background."""
    h, w, width = 20, 30, 600  # six columns of 100 px, rows 67 px high

    def flat(value):
        return np.full((h, w, 3), value, np.uint8)

    samples = [
        {"left": flat(10), "right": flat(40), "disparity": np.ones((h, w), np.float32), "covered": np.ones((h, w), bool)}
    ] * 2
    sheet = contact_sheet(samples, width=width, views=[{-1.0: flat(200), 2.0: flat(120)}, {2.0: flat(120)}])
    rows = [HEADER_HEIGHT + 33, HEADER_HEIGHT + 67 + 33]
    cells = [[int(sheet[y, 100 * n + 50, 0]) for n in range(4)] for y in rows]
    assert cells == [[200, 10, 40, 120], [32, 10, 40, 120]]  # 32: the sheet's background
    header = sheet[:HEADER_HEIGHT]
    assert all((header[:, n * 100 : (n + 1) * 100].max(axis=2) > 150).sum() > 20 for n in range(6))
    with pytest.raises(ValueError, match="1 sets of extra views for 2 samples"):
        contact_sheet(samples, views=[{}])
