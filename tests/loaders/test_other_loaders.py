"""The recipes of docs/loader.md: webdataset, Hugging Face datasets, pyarrow and DuckDB."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.common.codecs import decode_exr, encode_confidence
from mfsgen.loaders.reader import open_dataset, webdataset_decoder, webdataset_fields
from tests.helpers.shards import build_output, disparity_tolerance


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("out"), n=5, samples_per_shard=2, failed=(1,))


def tar_urls(root) -> list[str]:
    return sorted(str(p) for p in (root / "shards").glob("*.tar"))


def test_webdataset_recipe(built) -> None:
    wds = pytest.importorskip("webdataset")
    urls = tar_urls(built.root)
    dataset = wds.WebDataset(urls, shardshuffle=False).decode(webdataset_decoder, "rgb8", only=webdataset_fields())
    samples = list(dataset)
    assert [s["__key__"] for s in samples] == ["000000000", "000000002", "000000003", "000000004"]
    for sample in samples:
        expected = built.samples[int(sample["__key__"])]
        np.testing.assert_array_equal(sample["left.png"], expected["left"])
        np.testing.assert_array_equal(sample["right.png"], expected["right"])
        np.testing.assert_allclose(sample["disp.exr"], expected["disparity"], rtol=0, atol=disparity_tolerance(sample["json"]))
        np.testing.assert_array_equal(sample["mask.png"], expected["covered"])
        assert sample["json"]["seed"] == int(sample["__key__"])


class _Payload:
    """Unpickled, it creates the file ``mark``: what a planted member's code would do."""

    def __init__(self, mark: Path) -> None:
        self.mark = mark

    def __reduce__(self):
        return (Path.touch, (self.mark,))


def test_the_webdataset_recipe_runs_no_code_of_a_member_added_to_a_shard(built, tmp_path) -> None:
    wds = pytest.importorskip("webdataset")
    import io
    import pickle
    import shutil
    import tarfile

    tar = tmp_path / "000000.tar"
    shutil.copyfile(tar_urls(built.root)[0], tar)
    with tarfile.open(tar, "a") as archive:  # after the last sample's members: no index offset moves
        for name in ("000000002.pyd", "000000002.pickle"):
            data = pickle.dumps(_Payload(tmp_path / "ran"))
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    samples = list(wds.WebDataset([str(tar)], shardshuffle=False).decode(webdataset_decoder, "rgb8", only=webdataset_fields()))
    assert not (tmp_path / "ran").exists() and isinstance(samples[-1]["pyd"], bytes)
    list(wds.WebDataset([str(tar)], shardshuffle=False).decode(webdataset_decoder, "rgb8"))  # the stock handlers
    assert (tmp_path / "ran").exists()  # they unpickle it: the test's payload works


def test_the_webdataset_recipe_reads_the_16_bit_confidence() -> None:
    """webdataset's image handlers turn a 16-bit grey PNG into 8-bit RGB, clipped: every
    confidence from 255/65535 up reads 255 (1.0 with "rgb"). The recipe's decoder comes first."""
    wds = pytest.importorskip("webdataset")
    confidence = np.array([[0.0, 0.25], [0.5, 1.0]], np.float32)
    data = encode_confidence(confidence)
    stock = wds.autodecode.ImageHandler("rgb8")("conf.png", data)
    assert stock.dtype == np.uint8 and (stock[0, 1:] == 255).all() and (stock[1] == 255).all()
    decoder = wds.autodecode.Decoder([webdataset_decoder, wds.autodecode.ImageHandler("rgb8")])
    decoded = decoder({"__key__": "0", "conf.png": data})
    np.testing.assert_allclose(decoded["conf.png"], confidence, rtol=0, atol=0.5 / 65535)


def test_hugging_face_datasets_recipe(built, tmp_path) -> None:
    datasets = pytest.importorskip("datasets")
    dataset = datasets.load_dataset(
        "webdataset", data_files={"train": tar_urls(built.root)}, split="train", cache_dir=str(tmp_path)
    )

    def decode(batch):
        return {
            "left": [np.asarray(image.convert("RGB")) for image in batch["left.png"]],
            "disparity": [decode_exr(data) for data in batch["disp.exr"]],
            "key": batch["__key__"],
        }

    dataset = dataset.with_transform(decode)
    assert len(dataset) == 4
    sample = dataset[2]
    assert sample["key"] == "000000003"
    np.testing.assert_array_equal(sample["left"], built.samples[3]["left"])
    np.testing.assert_allclose(sample["disparity"], built.samples[3]["disparity"], rtol=0, atol=built.tolerance)
    streamed = datasets.load_dataset("webdataset", data_files={"train": tar_urls(built.root)}, split="train", streaming=True)
    first = next(iter(streamed.map(lambda s: {"disparity": decode_exr(s["disp.exr"])})))
    np.testing.assert_allclose(first["disparity"], built.samples[0]["disparity"], rtol=0, atol=built.tolerance)


def test_pyarrow_recipe_reads_members_by_offset(built) -> None:
    selection = [("status", "=", "ok"), ("dataset", "=", "coco")]
    index = pq.read_table(built.root / "index.parquet", filters=selection)
    assert index["key"].to_pylist() == ["000000000", "000000002", "000000004"]
    row = index.slice(1, 1).to_pylist()[0]
    with open(built.root / row["tar"], "rb") as tar:
        tar.seek(row["disp_offset"])
        disparity = decode_exr(tar.read(row["disp_size"]))
    np.testing.assert_allclose(disparity, built.samples[2]["disparity"], rtol=0, atol=built.tolerance)
    failures = pq.read_table(built.root / "index.parquet", filters=[("status", "=", "failed")])
    assert failures["error"].to_pylist() == ["decode: not an image"]


def test_duckdb_recipe(built) -> None:
    import duckdb

    path = str(built.root / "index.parquet")
    rows = duckdb.sql(
        f"SELECT dataset, count(*) AS n FROM '{path}' WHERE status = 'ok' GROUP BY dataset ORDER BY dataset"
    ).fetchall()
    assert rows == [("ade20k", 1), ("coco", 3)]
    query = f"SELECT key FROM '{path}' WHERE status = 'ok' AND hole_fraction <= 1 ORDER BY key"
    keys = duckdb.sql(query).fetchall()
    ds = open_dataset(built.root)
    assert [k for (k,) in keys] == [ds.key(i) for i in range(len(ds))]
