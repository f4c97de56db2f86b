"""`mfsgen stats` sizes nothing by an index value: the per-pixel histogram's range came from the
index's ``disp_max`` (an edited 3e8 made 75 million bins, 9 GB, and as many bars to draw; ``inf``
numpy's 'Maximum allowed size exceeded'), and a lone huge statistic gave numpy's 'Too many bins
for data range' instead of a line naming the column."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.stats import PIXEL_BIN_PX, PIXEL_HISTOGRAM_MAX_PX, compute_stats
from mfsgen.shards.index import write_table


def _edit(out: Path, column: str, values: list[float]) -> None:
    """Set ``column`` of the index's rows to ``values``, with a fresh digest (as anyone can write one)."""
    index = out / "index.parquet"
    table = pq.read_table(index)
    position = table.column_names.index(column)
    write_table(table.set_column(position, column, pa.array(values, table.schema.field(column).type)), str(index))


@pytest.mark.parametrize("value", [1e6, 3e8, float("inf")])
def test_an_edited_disp_max_does_not_size_the_pixel_histogram(out, value):
    before = compute_stats(out)["pixels"]
    _edit(out, "disp_max", [value, pq.read_table(out / "index.parquet")["disp_max"][1].as_py()])
    pixels = compute_stats(out)["pixels"]
    assert len(pixels["histogram"]["edges"]) <= PIXEL_HISTOGRAM_MAX_PX / PIXEL_BIN_PX + 1
    assert sum(pixels["histogram"]["counts"]) == pixels["total"] == before["total"]
    assert pixels["above_max_disparity"] == before["above_max_disparity"]


def test_a_lone_statistic_too_large_to_bin_is_named(out, tmp_path):
    _edit(out, "scale", [1e30, None])
    result = CliRunner().invoke(main, ["stats", str(out), "--no-pixels", "-o", str(tmp_path / "s.png")])
    assert result.exit_code == 1, result.output
    assert f"index column scale holds 1e+30, which no sample of mfsgen's has: `mfsgen verify {out}`" in result.stderr
    assert "bins" not in result.stderr
