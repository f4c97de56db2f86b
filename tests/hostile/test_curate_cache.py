"""`mfsgen curate --rounds` writes only inside OUT. The run's resolved manifest may name a depth
cache outside it (``depth.cache_dir``), which is the output folder's word, not the user's: curate
reads the maps the run cached there (a regenerated sample keeps its depth) and writes none."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.onnx_models import make_stereo_like
from tests.hostile.test_links import _raw, _tree


@pytest.fixture(params=["plain", "through OUT/.."])
def shared_run(tmp_path, request) -> tuple[Path, Path]:
    """(OUT, its depth cache outside it) of a two-sample run; the manifest names the cache as it
    is or as OUT/../shared_cache (a path below OUT as written, outside it resolved)."""
    cache = tmp_path / "shared_cache"
    raw = _raw(tmp_path, tmp_path / "out")
    named = cache if request.param == "plain" else tmp_path / "out" / ".." / "shared_cache"
    raw["depth"] |= {"cache": True, "cache_dir": str(named)}
    run(manifest_module.validate(raw), progress=False)
    return tmp_path / "out", cache


def curate_rounds(out: Path, model: Path) -> list[int | None]:
    result = CliRunner().invoke(main, ["curate", str(out), "--model", str(model), "--rounds", "1", "--max", "0"])
    assert result.exit_code == 0, result.output
    return pq.read_table(out / "index.parquet").column("curate_round").to_pylist()


def test_curate_regenerates_from_the_maps_of_a_depth_cache_outside_out(shared_run, tmp_path):
    out, cache = shared_run
    before = _tree(cache)
    assert curate_rounds(out, make_stereo_like(tmp_path / "stereo.onnx")) == [1, 1]
    assert _tree(cache) == before


def test_curate_writes_no_map_into_a_depth_cache_outside_out(shared_run, tmp_path):
    out, cache = shared_run
    shutil.rmtree(cache)  # on another machine, the folder the record names is someone else's
    cache.mkdir()
    assert curate_rounds(out, make_stereo_like(tmp_path / "stereo.onnx")) == [0, 0]  # each keeps its members
    assert not list(cache.rglob("*"))  # not even its ab/ folders
