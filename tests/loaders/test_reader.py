"""The framework-neutral reader: random access, iteration, filters, decoding, verification."""

from __future__ import annotations

import pickle
import tarfile

import numpy as np
import pyarrow.compute as pc
import pytest

import mfsgen
from mfsgen.common.codecs import (
    DEFAULT_DISPARITY_PRECISION,
    disparity_step,
    encode_confidence,
    encode_exr,
    encode_png,
)
from mfsgen.loaders.reader import (
    MemberChecksumError,
    StereoDataset,
    open_dataset,
    webdataset_decoder,
)
from mfsgen.shards.members import FIELDS
from tests.helpers.shards import build_output, disparity_tolerance


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("out"), n=7, samples_per_shard=3, failed=(4,))


def test_samples_round_trip_the_written_arrays(built) -> None:
    ds = mfsgen.open_dataset(built.root)
    assert isinstance(ds, StereoDataset) and len(ds) == 6
    assert [ds.key(i) for i in range(len(ds))] == [f"{i:09d}" for i in (0, 1, 2, 3, 5, 6)]
    sample = ds[4]
    assert sample["key"] == "000000005" and sample["index"] == 5
    expected = built.samples[5]
    assert sample["left"].dtype == np.uint8 and sample["left"].shape == (64, 96, 3)
    assert sample["disparity"].dtype == np.float32 and sample["disparity"].shape == (64, 96)
    assert sample["covered"].dtype == bool
    for name in ("left", "right", "covered"):
        np.testing.assert_array_equal(sample[name], expected[name])
    # disp.exr holds the map at the precision its provenance records: within half a grid step
    assert sample["provenance"]["encode"]["disparity_precision"] == DEFAULT_DISPARITY_PRECISION
    tolerance = disparity_tolerance(sample["provenance"])
    assert tolerance == disparity_step(DEFAULT_DISPARITY_PRECISION) / 2
    np.testing.assert_allclose(sample["disparity"], expected["disparity"], rtol=0, atol=tolerance)
    assert sample["provenance"]["seed"] == 5 and "settings" in sample["provenance"]
    np.testing.assert_array_equal(ds[-1]["left"], built.samples[6]["left"])
    with pytest.raises(IndexError, match="out of range"):
        ds[6]
    assert ds.row(4)["source"] == "img_5.png"


def test_exact_precision_reads_back_bit_for_bit(tmp_path) -> None:
    built = build_output(tmp_path, n=1, depth_cache=False, disparity_precision="exact")
    sample = open_dataset(tmp_path)[0]
    assert disparity_tolerance(sample["provenance"]) == 0.0
    np.testing.assert_array_equal(sample["disparity"], built.samples[0]["disparity"])


def test_members_are_the_tar_members(built) -> None:
    ds = open_dataset(built.root)
    members = ds.read_members(3)
    with tarfile.open(built.root / "shards/000001.tar") as tar:
        for field in FIELDS:
            assert members[field] == tar.extractfile(f"000000003.{field}").read()
    subset = ds.read(3, ("disp.exr",))
    assert set(subset) == {"key", "index", "disparity"}
    with pytest.raises(ValueError, match="unknown member field 'depth.exr'") as unknown:
        ds.read(0, ("depth.exr",))
    assert "has ['left.png', 'right.png', 'disp.exr', 'mask.png', 'json']" in str(unknown.value)  # what it holds
    # one name alone was read letter by letter ("unknown member field 'd'"), in every read
    for read in (
        lambda: ds.read(0, "disp.exr"),
        lambda: ds.read_members(0, "disp.exr"),
        lambda: next(ds.iter_samples([0], "disp.exr")),
    ):
        says = r"fields: 'disp.exr' is one field name; pass a tuple of them: fields=\('disp.exr',\)"
        with pytest.raises(TypeError, match=says):
            read()


def test_iteration_goes_shard_by_shard_in_index_order(built) -> None:
    ds = open_dataset(built.root)
    assert ds.shards() == ["shards/000000.tar", "shards/000001.tar", "shards/000002.tar"]
    assert [s["index"] for s in ds] == [0, 1, 2, 3, 5, 6]
    per_shard = [[s["key"] for s in shard] for shard in ds.iter_shards()]
    assert per_shard == [["000000000", "000000001", "000000002"], ["000000003", "000000005"], ["000000006"]]
    backwards = [s["index"] for s in ds.iter_samples([5, 0, 3])]
    assert backwards == [6, 0, 3]


def test_filters_select_rows(built) -> None:
    everything = open_dataset(built.root, status=None)
    assert len(everything) == 7
    with pytest.raises(ValueError, match=r"000000004 failed \(decode: not an image\)"):
        everything[4]
    assert len(open_dataset(built.root, status="failed")) == 1
    coco = open_dataset(built.root, dataset="coco")
    assert [coco.input_index(i) for i in range(len(coco))] == [0, 2, 6]
    assert len(open_dataset(built.root, dataset=["coco", "ade20k"])) == 6
    holes = np.array(open_dataset(built.root).index["hole_fraction"])
    threshold = float(np.median(holes))
    assert len(open_dataset(built.root, max_hole_fraction=threshold)) == int((holes <= threshold).sum())
    scales = np.array(open_dataset(built.root).index["scale"])
    low, high = float(np.sort(scales)[1]), float(np.sort(scales)[4])
    assert len(open_dataset(built.root, scale_range=(low, high))) == 4
    wide = open_dataset(built.root, where=pc.field("index") >= 3)
    assert [wide.input_index(i) for i in range(len(wide))] == [3, 5, 6]


def test_bad_filters_and_folders_are_named(built, tmp_path) -> None:
    with pytest.raises(ValueError, match="no_such_column"):
        open_dataset(built.root, where=pc.field("no_such_column") > 1)
    with pytest.raises(ValueError, match="max_hole_fraction"):
        open_dataset(built.root, max_hole_fraction=1.5)
    with pytest.raises(ValueError, match="scale_range"):
        open_dataset(built.root, scale_range=(100, 50))
    with pytest.raises(TypeError, match="pyarrow.compute.Expression"):
        open_dataset(built.root, where="index > 3")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="unexpected keyword"):
        open_dataset(built.root, holes=0.1)  # type: ignore[call-arg]
    with pytest.raises(FileNotFoundError, match="index.parquet"):
        open_dataset(tmp_path)


def test_checksum_verification_names_the_member(tmp_path) -> None:
    built = build_output(tmp_path, n=2)
    ds = open_dataset(built.root, verify=True)
    ds[1]
    offset = int(ds.index["right_offset"][1].as_py())
    with open(built.root / "shards/000000.tar", "r+b") as handle:
        handle.seek(offset + 100)
        byte = handle.read(1)
        handle.seek(offset + 100)
        handle.write(bytes([byte[0] ^ 0xFF]))
    with pytest.raises(MemberChecksumError, match=r"000000001\.right\.png .*SHA-256"):
        ds[1]
    ds[0]  # the other sample is intact
    unverified = open_dataset(built.root, verify=False).read_members(1, ("right.png",))["right.png"]
    assert unverified[100] == byte[0] ^ 0xFF


def test_truncated_tar_is_reported(tmp_path) -> None:
    built = build_output(tmp_path, n=2)
    ds = open_dataset(built.root)
    end = int(ds.index["json_offset"][1].as_py())
    with open(built.root / "shards/000000.tar", "r+b") as handle:
        handle.truncate(end)
    with pytest.raises(ValueError, match=r"member 000000001.json in .* at offset \d+: truncated"):
        ds[1]


def test_depth_cache_is_read_back(built, tmp_path) -> None:
    ds = open_dataset(built.root)
    np.testing.assert_array_equal(ds.depth(1), built.samples[1]["depth"])
    without = open_dataset(build_output(tmp_path, n=1, depth_cache=False).root)
    with pytest.raises(ValueError, match="depth.cache: true"):
        without.depth(0)


def test_dataset_pickles_for_worker_processes(built) -> None:
    ds = open_dataset(built.root, dataset="ade20k")
    ds.skipped = 2
    sent = pickle.dumps(ds)
    clone = pickle.loads(sent)
    assert len(clone) == len(ds) == 3
    np.testing.assert_array_equal(clone[2]["right"], ds[2]["right"])
    assert (clone.fields, clone.stored_fields, clone.shards(), clone.key(1), clone.skipped) == (
        ds.fields,
        ds.stored_fields,
        ds.shards(),
        ds.key(1),
        2,
    )
    # what it derives from its index (member offsets, keys) is not sent along
    assert len(sent) < len(pickle.dumps(ds.index)) + 2_000


class _Tagged(StereoDataset):
    """A subclass with an attribute of its own, as a training script may make."""

    def __init__(self, *args, tag: str, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.tag = tag


def test_a_pickled_dataset_keeps_what_it_does_not_derive(built) -> None:
    """A subclass's own attributes reach spawned workers; a shard of `iter_shards` sends its own
    rows, not its parent's whole index (whose skip count a copy elsewhere could not reach)."""
    ds = open_dataset(built.root)
    tagged = pickle.loads(pickle.dumps(_Tagged(ds.root, ds.index, tag="mine")))
    assert tagged.tag == "mine" and len(tagged) == len(ds)
    shard = next(ds.iter_shards())
    sent = pickle.dumps(shard)
    assert len(sent) < len(pickle.dumps(shard.index)) + 2_000
    assert pickle.loads(sent)._parent is None and shard._parent is ds


def test_webdataset_decoder_handles_only_exr_masks_and_confidence() -> None:
    disparity = np.linspace(0, 200, 12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(webdataset_decoder(".disp.exr", encode_exr(disparity)), disparity)
    mask = webdataset_decoder(".mask.png", encode_png(np.array([[0, 255]], np.uint8)))
    np.testing.assert_array_equal(mask, [[False, True]])
    confidence = np.array([[0.0, 0.5, 1.0]], np.float32)
    np.testing.assert_allclose(webdataset_decoder(".conf.png", encode_confidence(confidence)), confidence, atol=0.5 / 65535)
    assert webdataset_decoder(".left.png", encode_png(np.zeros((2, 2, 3), np.uint8))) is None
    assert webdataset_decoder(".json", b"{}") is None


def test_an_unknown_dataset_name_is_an_error_not_an_empty_selection(tmp_path):
    built = build_output(tmp_path / "out", 4, datasets=("coco", "ade20k"))
    with pytest.raises(ValueError, match="no dataset 'cocoo'"):
        mfsgen.open_dataset(built.root, dataset="cocoo")
    assert len(mfsgen.open_dataset(built.root, dataset=["coco"])) == 2


def test_a_file_url_opens_the_folder_its_path_names(built) -> None:
    # Path("file:///a") is the relative "file:/a": the reader said the folder was no output folder
    by_url = open_dataset(f"file://{built.root}")
    assert [s["index"] for s in by_url] == [s["index"] for s in open_dataset(built.root)]
    assert len(open_dataset([f"file://{built.root}"])) == len(by_url)
