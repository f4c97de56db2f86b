"""`SampleRecord.provenance()`: one schema for every run, so that shards of runs with other settings load together."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mfsgen import __version__
from mfsgen.common.settings import to_dict
from mfsgen.common.steps import DepthInfo, Sample
from mfsgen.shards.members import encode_sample
from mfsgen.shards.record import SampleRecord
from mfsgen.shards.step import EncodeSettings, EncodeStep
from mfsgen.shards.writer import ShardWriter
from mfsgen.synthesis.methods import METHODS, recorded_settings
from mfsgen.synthesis.mfs import SynthesisSettings
from mfsgen.synthesis.result import SynthesisResult

STATS = {
    "scale": 120.5,
    "disp_min": 0.0,
    "disp_max": 120.5,
    "disp_mean": 40.25,
    "flying_fraction": 0.01,
    "hole_fraction": 0.1,
    "collision_fraction": 0.02,
    "all_flying": False,
}


def mfs_settings(**changes):
    """The settings the encode step records for the mfs method: its settings, resolved, and the depth kind."""
    return {**recorded_settings(SynthesisSettings(**changes)), "depth_kind": "inverse_depth"}


def provenance(**values):
    return SampleRecord(**values).provenance()


def values(**changes):
    """The fields of a default-pipeline sample's `SampleRecord`, with `changes`."""
    base = {
        "index": 3,
        "depth_cache": None,
        "name": "t1_mfs",
        "key": "000000003",
        "source": "a/b.jpg",
        "root": "/data",
        "dataset": "coco",
        "seed": 123456789,
        "manifest_seed": 0,
        "background": "a/c.jpg",
        "model": "builtin",
        "model_sha256": "ab" * 32,
        "inference_size": "192x128",
        "size": (608, 400),
        "orig_size": (640, 421),
        "settings": mfs_settings(),
        "stats": STATS,
        "encode": to_dict(EncodeSettings()),
        "mfsgen_version": __version__,
    }
    return {**base, **changes}


def encode_step_dict(v):
    """The provenance the encode step writes (`EncodeStep.provenance`), from the same values."""
    result = SynthesisResult(
        right=np.zeros((1, 1, 3), np.uint8), disparity=np.zeros((1, 1), np.float32), covered=np.ones((1, 1), bool),
        stats=v["stats"], background=v["background"],
    )  # fmt: skip
    width, height = v["size"]
    sample = Sample(
        index=int(v["key"]), key=v["key"], seed=v["seed"], root=v["root"], source=v["source"], dataset=v["dataset"],
        image=np.zeros((height, width, 3), np.uint8), orig_size=tuple(v["orig_size"]), depth_kind=v["settings"]["depth_kind"],
        depth_info=DepthInfo(**{k: v[k] for k in ("model", "model_sha256", "inference_size")}), result=result,
    )  # fmt: skip
    synthesis = SynthesisSettings.from_dict({k: x for k, x in v["settings"].items() if k != "depth_kind"})
    step = EncodeStep(EncodeSettings(), v["name"], v["manifest_seed"], {"synthesis": synthesis})
    assert v["mfsgen_version"] == __version__
    return step.record(sample, step.written(sample)).provenance()


def json_member(record):
    members = encode_sample(
        np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2, 3), np.uint8), np.zeros((2, 2), np.float32),
        np.ones((2, 2), bool), record,
    )  # fmt: skip
    return members["json"]


def test_the_encode_step_writes_the_stable_provenance():
    v = values()
    assert json_member(encode_step_dict(v)) == json_member(provenance(**v))
    assert b'"max_disparity":[50.0,225.0]' in json_member(encode_step_dict(v))


def test_no_value_is_ever_null_and_numbers_keep_their_type():
    record = provenance(
        **values(
            background=None,  # fill: black
            model="precomputed",
            model_sha256=None,
            inference_size=None,
            seed=np.uint64(7),
            size=(np.int64(608), 400),
            settings=mfs_settings(rule="released", fill="black", max_disparity=(40, 180)),
            stats={**STATS, "all_flying": np.bool_(True), "scale": np.float32(3)},
        )
    )
    assert record["background"] == record["model_sha256"] == record["inference_size"] == ""
    assert record["settings"]["max_disparity"] == [40.0, 180.0]
    assert all(type(v) is float for v in record["settings"]["max_disparity"])
    assert type(record["seed"]) is int and record["size"] == [608, 400] and type(record["size"][0]) is int
    assert record["stats"]["all_flying"] is True and type(record["stats"]["scale"]) is float
    assert "null" not in json.dumps(record)
    released = provenance(**values(settings=mfs_settings(rule="released")))
    assert released["settings"]["max_disparity"] == [50.0, 192.0]
    width = provenance(**values(settings=mfs_settings(rule="width")))
    assert width["settings"]["max_disparity"] == [0.05, 0.15]


def test_a_null_setting_without_a_resolution_is_an_error_naming_it():
    with pytest.raises(ValueError, match=r"settings\.d_max is null"):
        provenance(**values(settings={"method": "affine", "d_max": None}))


def write_run(path: Path, records: list[dict]) -> list[str]:
    with ShardWriter(path) as writer:
        for record in records:
            members = encode_sample(
                np.zeros((4, 6, 3), np.uint8), np.zeros((4, 6, 3), np.uint8), np.ones((4, 6), np.float32),
                np.ones((4, 6), bool), record,
            )  # fmt: skip
            writer.add(record["key"], members)
    return [str(path)]


def two_runs(tmp_path: Path, build) -> tuple[list[str], list[str]]:
    """A default run (max_disparity, background, model fields at their defaults) and one with
    other settings: explicit range, black fill, precomputed depth."""
    default = [build(values(key=f"{i:09d}")) for i in range(3)]
    other_settings = {**mfs_settings(fill="black"), "max_disparity": [4.0, 12.0]}
    other = [
        build(
            values(
                key=f"{i:09d}",
                settings=other_settings,
                background=None,
                model="precomputed",
                model_sha256=None,
                inference_size=None,
            )
        )
        for i in range(3)
    ]
    return write_run(tmp_path / "a" / "000000.tar", default), write_run(tmp_path / "b" / "000000.tar", other)


@pytest.mark.parametrize("first", ["default", "other"])
def test_two_runs_with_different_settings_load_together_in_datasets(tmp_path, first):
    datasets = pytest.importorskip("datasets")
    default, other = two_runs(tmp_path, lambda v: provenance(**v))
    files = default + other if first == "default" else other + default
    ds = datasets.load_dataset("webdataset", data_files={"train": files}, split="train", cache_dir=str(tmp_path / "hf"))
    assert ds.num_rows == 6
    ranges = sorted(tuple(row["settings"]["max_disparity"]) for row in ds["json"])
    assert ranges == [(4.0, 12.0)] * 3 + [(50.0, 225.0)] * 3


def test_runs_with_other_members_load_together_typed_by_the_richer_run(tmp_path):
    """docs/loader.md, "Mixing runs": the builder types its columns from the first samples, where a
    default run's ``encode.optional_members`` is ``[]`` and ``disp_right.exr`` absent; the features
    of the run with the members type the default run's samples too, in either order."""
    datasets = pytest.importorskip("datasets")
    default = write_run(tmp_path / "a" / "000000.tar", [provenance(**values(key=f"{i:09d}")) for i in range(2)])
    encode = {**to_dict(EncodeSettings()), "optional_members": ["disp_right.exr"]}
    records = [provenance(**values(key=f"{i:09d}", encode=encode)) for i in range(2)]
    with ShardWriter(tmp_path / "b" / "000000.tar") as writer:
        for record in records:
            image, ones = np.zeros((4, 6, 3), np.uint8), np.ones((4, 6), np.float32)
            optional = {"disp_right.exr": ones}
            writer.add(record["key"], encode_sample(image, image, ones, ones > 0, record, optional=optional))
    richer = [str(tmp_path / "b" / "000000.tar")]
    with pytest.raises(datasets.exceptions.DatasetGenerationError):  # the failure the recipe avoids
        datasets.load_dataset(
            "webdataset", data_files={"train": default + richer}, split="train", cache_dir=str(tmp_path / "hf0")
        )
    features = datasets.load_dataset(
        "webdataset", data_files={"train": richer}, split="train", cache_dir=str(tmp_path / "hf1")
    ).features
    for i, files in enumerate((default + richer, richer + default)):
        ds = datasets.load_dataset(
            "webdataset", data_files={"train": files}, split="train", features=features, cache_dir=str(tmp_path / f"hf{i + 2}")
        )
        assert sorted(len(row["encode"]["optional_members"]) for row in ds["json"]) == [0, 0, 1, 1]
        assert sum(member is None for member in ds["disp_right.exr"]) == 2


def with_nulls(v):
    """Provenance as mfsgen 0.1 wrote it: null for a default range and for absent texts."""
    record = provenance(**v)
    if v["settings"]["max_disparity"] == [50.0, 225.0]:  # the default range, which 0.1 wrote as null
        record["settings"]["max_disparity"] = None
    return record | {k: None for k in ("background", "model_sha256", "inference_size") if v[k] is None}


def test_null_typed_provenance_does_not_load_together(tmp_path):
    """The failure the stable schema removes (issue 12): a null-typed column cannot take lists."""
    datasets = pytest.importorskip("datasets")
    default, other = two_runs(tmp_path, with_nulls)
    with pytest.raises(datasets.exceptions.DatasetGenerationError) as failure:
        datasets.load_dataset("webdataset", data_files={"train": default + other}, split="train", cache_dir=str(tmp_path / "hf"))
    assert "to null" in str(failure.value.__cause__)


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_records_its_default_settings_with_no_null(method):
    """The synthesis side resolves each method's defaults (`recorded_settings`); provenance accepts them."""
    settings = recorded_settings(METHODS[method].settings())
    record = provenance(**values(settings={**settings, "depth_kind": "inverse_depth"}))
    assert record["settings"]["method"] == method and "null" not in json.dumps(record)
    if "max_disparity" in settings:
        assert all(type(v) is float for v in record["settings"]["max_disparity"])
