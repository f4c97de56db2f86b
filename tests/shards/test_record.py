"""`SampleRecord`: a sample's index row and its json member are two views of one record, and
`mfsgen verify`'s cross-check reads the record back from the json."""

from __future__ import annotations

import numpy as np
import pytest

from mfsgen import __version__
from mfsgen.common.steps import DepthInfo, Sample
from mfsgen.images.step import ImageSettings
from mfsgen.shards.index import rows_to_table
from mfsgen.shards.record import SampleRecord, row_mismatches
from mfsgen.shards.step import EncodeSettings, EncodeStep
from mfsgen.synthesis.mfs import SynthesisSettings
from mfsgen.synthesis.result import SynthesisResult

STATS = {"scale": 9.5, "disp_min": 0.0, "disp_max": 9.5, "disp_mean": 3.25, "flying_fraction": 0.01, "hole_fraction": 0.1}
STATS |= {"collision_fraction": 0.0, "filled_fraction": 0.1, "all_flying": False, "fill": "background"}


def encoded(curate_round: int = 0, confidence: np.ndarray | None = None) -> SampleRecord:
    """The record the encode step makes of one sample of a pipeline images -> depth -> synthesis -> encode."""
    result = SynthesisResult(
        right=np.zeros((4, 6, 3), np.uint8), disparity=np.zeros((4, 6), np.float32), covered=np.ones((4, 6), bool),
        stats=STATS, background="b.jpg",
    )  # fmt: skip
    sample = Sample(
        7, "000000007", 1234, "/data", "a.jpg", "coco", curate_round=curate_round, image=np.zeros((4, 6, 3), np.uint8),
        orig_size=(12, 8), depth_info=DepthInfo("builtin", "ab" * 32, "6x4", "/cache/ab.exr"), result=result,
        depth_confidence=confidence,
    )  # fmt: skip
    steps = {"images": ImageSettings(), "synthesis": SynthesisSettings(), "encode": EncodeSettings()}
    step = EncodeStep(EncodeSettings(), "run", 5, steps)
    return step.record(sample, step.written(sample))


def test_the_index_row_and_the_json_come_from_one_record():
    record = encoded()
    row = record.index_row(0, "shards/000000.tar", lambda path: path.replace("/cache/", "depth_cache/"))
    rows_to_table([row])  # every column is one of the index's
    json = record.provenance()
    assert (row["seed"], row["width"], row["orig_height"], row["method"]) == (json["seed"], 6, 8, json["settings"]["method"])
    assert row["depth_cache"] == "depth_cache/ab.exr" and row["conf_mean"] is None and row["scale"] == json["stats"]["scale"]
    assert json["images"] == {**{k: v for k, v in vars(ImageSettings()).items() if k != "min_size"}, "min_size": [608, 320]}
    assert "synthesis" not in json and json["encode"]["optional_members"] == [] and json["mfsgen_version"] == __version__
    assert row_mismatches(row, json) == []
    assert row_mismatches({**row, "seed": 1}, json) == ["seed is 1, its provenance records 1234"]
    assert row_mismatches({**row, "background": None}, json) == ["background is None, its provenance records 'b.jpg'"]
    assert "not in mfsgen's form" in row_mismatches(row, {"key": "000000007"})[0]


def test_curation_and_the_depth_confidence_reach_the_record():
    record = encoded(curate_round=2, confidence=np.full((4, 6), 0.5, np.float32))
    json = record.provenance()
    assert json["curate_round"] == 2 and json["flip_consistency"] is True and json["encode"]["optional_members"] == ["conf.png"]
    assert record.index_row(0, "shards/000000.tar", str)["conf_mean"] == 0.5


def test_a_step_named_like_a_provenance_key_is_refused():
    steps = {"synthesis": SynthesisSettings(), "seed": ImageSettings()}
    with pytest.raises(ValueError, match="step 'seed': a step may not be named like a provenance key"):
        EncodeStep(EncodeSettings(), "run", 5, steps)
