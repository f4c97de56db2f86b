"""Every file of a real, messy image collection ends as a sample or as an explained failure row.

Runs on the generated messy folder always, and also on ../shared/data/photos (88 real images of
every kind: RGBA, grayscale, 100×130 to 3595×3723) when it is beside the checkout.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from mfsgen.sources.listing import IMAGE_EXTENSIONS
from tests.helpers.photos import write_messy_folder

SHARED_PHOTOS = Path(__file__).resolve().parents[3] / "shared" / "data" / "photos"


@pytest.mark.parametrize("corpus", ["generated", "shared"])
def test_every_file_is_a_sample_or_an_explained_failure(tmp_path, corpus):
    real = corpus == "shared"
    if real and not SHARED_PHOTOS.is_dir():
        pytest.skip("../shared/data/photos is not beside this checkout (the generated corpus runs instead)")
    folder = SHARED_PHOTOS if real else write_messy_folder(tmp_path / "photos")
    files = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS)
    manifest = manifest_module.validate(
        {
            "name": "corpus",
            "inputs": [{"path": str(folder)}],
            "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 16},
            "executor": {"backend": "loky", "n_jobs": 2},
        }
    )
    summary = run(manifest, progress=False)
    rows = pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()
    assert sorted(r["source"] for r in rows) == files
    assert summary["ok"] + summary["failed"] == len(files)
    for row in rows:
        if row["status"] == "ok":
            assert row["width"] >= 608 and row["height"] >= 320 and max(row["width"], row["height"]) >= 320
            assert 0 <= row["hole_fraction"] < 1 and row["disp_max"] <= 225 + 1e-3
        else:
            stage, _, reason = row["error"].partition(": ")
            assert stage in {"list", "read", "decode", "resize", "depth", "fill", "synthesis"} and reason
    failed = {r["source"] for r in rows if r["status"] != "ok"}
    if real:
        assert summary["ok"] >= 0.9 * len(files), failed
    else:
        assert failed == {"broken.jpg", "tiny.png"}
