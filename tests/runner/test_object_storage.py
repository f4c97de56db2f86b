"""Whole runs writing to, resuming from and reading inputs from an S3 server on 127.0.0.1 (moto),
against a local run of the same manifest: byte-identical tars, members and index."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import socket
import tarfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common import storage
from mfsgen.common.failures import SampleError
from mfsgen.common.steps import Sample, StepResources
from mfsgen.depth.step import DepthSettings, DepthStep
from mfsgen.images.decode import read_image_bytes
from mfsgen.images.step import ImageLoader, ImageSettings, ImagesStep
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from mfsgen.shards.index import read_table
from mfsgen.sources.listing import InputImage, list_inputs
from tests.helpers.photos import write_photos
from tests.helpers.s3 import bucket_storage, s3_bucket

BUCKET = "mfsgen-runs"


@pytest.fixture(scope="module")
def s3():
    with s3_bucket(BUCKET) as options:
        yield options


@pytest.fixture(scope="module")
def bucket(s3):
    """The test's own storage reaching the bucket (a run gets its options from its manifest only)."""
    return bucket_storage(BUCKET, s3)


def _manifest(inputs, out, storage_options, **executor):
    return manifest_module.validate(_raw_manifest(inputs, out, storage_options, **executor))


def _raw_manifest(inputs, out, storage_options, **executor):
    return {
        "name": "s3",
        "seed": 3,
        "inputs": inputs,
        "output": {"dir": out, "samples_per_shard": 2} | ({"storage_options": storage_options} if storage_options else {}),
        "executor": executor or {"backend": "sequential", "n_jobs": 1},
        "images": {"min_size": [128, 80], "max_long_side": 200},
        "depth": {"cache": True},
    }


def _tars(root: str, store: storage.Storage = storage.DEFAULT) -> dict[str, bytes]:
    return {Path(url).name: store.read_bytes(url) for url in store.glob(storage.join(root, "shards"), "*.tar")}


def _member_digests(tars: dict[str, bytes]) -> dict[str, str]:
    digests = {}
    for data in tars.values():
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            for member in tar.getmembers():
                digests[member.name] = hashlib.sha256(tar.extractfile(member).read()).hexdigest()
    return digests


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    folder = tmp_path_factory.mktemp("photos")
    write_photos(folder, 4)
    return folder


@pytest.fixture(scope="module")
def local_run(photos, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("local") / "out")
    run(_manifest([{"path": str(photos)}], out, None), progress=False)
    return out


def test_run_to_s3_resumes_byte_identical_to_a_local_run(s3, bucket, photos, local_run, tmp_path):
    out = f"s3://{BUCKET}/out"
    # Credentials travel in the manifest (to the loky workers) and are never written out.
    first = run(_manifest([{"path": str(photos)}], out, s3, backend="loky", n_jobs=2), progress=False)
    assert first["shards"] == first["shards_processed"] == 2 and first["output"] == out
    assert s3["secret"] not in bucket.read_text(f"{out}/manifest.resolved.yaml")
    assert s3["secret"] not in bucket.read_text(f"{out}/README.md")

    # A killed run: shard 1 lost its marker, shard 0's tar was replaced by one of another size.
    bucket.remove(f"{out}/shards/000001_stats.json")
    bucket.put_bytes(f"{out}/shards/000000.tar", b"partial")
    again = run(_manifest([{"path": str(photos)}], out, s3), progress=False)
    assert again["shards_processed"] == 2
    # The CLI takes a URL for --out; every marker matches its tar now, so nothing is redone.
    manifest = tmp_path / "m.yaml"
    manifest.write_text(yaml.safe_dump(_raw_manifest([{"path": str(photos)}], str(tmp_path / "unused"), s3)))
    result = CliRunner().invoke(main, ["run", str(manifest), "--out", out, "--no-progress"])
    assert result.exit_code == 0, result.output
    assert json.loads(bucket.read_text(f"{out}/summary.json"))["reruns"][-1]["shards_processed"] == 0
    assert not (tmp_path / "unused").exists()

    remote, local = _tars(out, bucket), _tars(local_run)
    assert sorted(remote) == ["000000.tar", "000001.tar"]
    assert remote == local and _member_digests(remote) == _member_digests(local)
    assert read_table(f"{out}/index.parquet", store=bucket).equals(read_table(storage.join(local_run, "index.parquet")))

    ds, reference = open_dataset(out, storage_options=s3, verify=True), open_dataset(local_run)
    assert len(ds) == len(reference) == 4
    for i in (0, 3):
        sample, expected = ds[i], reference[i]
        np.testing.assert_array_equal(sample["disparity"], expected["disparity"])
        np.testing.assert_array_equal(sample["right"], expected["right"])
    assert [s["key"] for s in ds] == [s["key"] for s in reference]
    np.testing.assert_array_equal(ds.depth(1), reference.depth(1))  # the depth cache on S3

    # --overwrite empties the prefix first: a two-image trial leaves one shard and no other object.
    run(_manifest([{"path": str(photos)}], out, s3), limit=2, overwrite=True, progress=False)
    assert sorted(_tars(out, bucket)) == ["000000.tar"] and not bucket.exists(f"{out}/shards/000001_stats.json")
    assert len(open_dataset(out, storage_options=s3)) == 2


def test_inputs_listed_and_read_from_s3(s3, bucket, photos, local_run, tmp_path):
    for path in sorted(photos.iterdir()):
        bucket.put_bytes(f"s3://{BUCKET}/photos/{path.name}", path.read_bytes())
    bucket.put_bytes(f"s3://{BUCKET}/photos/notes.txt", b"not an image")
    bucket.put_bytes(f"s3://{BUCKET}/lists/some.txt", b"# two of them\nphotos/photo_01.jpg\nphotos/photo_03.jpg\n../out.jpg\n")
    listed = list_inputs([{"path": f"s3://{BUCKET}/lists/some.txt", "root": f"s3://{BUCKET}"}], store=bucket)
    assert [(i.source, i.error_code, i.error) for i in listed] == [
        ("photos/photo_01.jpg", None, None),
        ("photos/photo_03.jpg", None, None),
        ("../out.jpg", "list.escapes_root", f"path '../out.jpg' escapes its root s3://{BUCKET}"),
    ]
    with pytest.raises(SampleError) as missing:  # remote list entries are checked when read
        read_image_bytes(f"s3://{BUCKET}/photos/photo_09.jpg", bucket)
    assert missing.value.code == "read.missing"

    inputs = [{"path": f"s3://{BUCKET}/photos/", "storage_options": s3, "name": photos.name}]
    summary = run(_manifest(inputs, str(tmp_path / "out"), None), progress=False)
    assert summary["ok"] == 4
    rows = read_table(str(tmp_path / "out" / "index.parquet")).to_pylist()
    assert {r["root"] for r in rows} == {f"s3://{BUCKET}/photos"}
    assert [r["source"] for r in rows] == [f"photo_{i:02d}.jpg" for i in range(4)]
    # Same pixels as from the local folder; only the json's recorded root differs.
    remote = {k: v for k, v in _member_digests(_tars(str(tmp_path / "out"))).items() if not k.endswith(".json")}
    local = {k: v for k, v in _member_digests(_tars(local_run)).items() if not k.endswith(".json")}
    assert remote == local and len(remote) == 16


def _closed_endpoint() -> str:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{probe.getsockname()[1]}"


def test_two_datasets_in_one_process_keep_their_own_storage_options(s3, bucket, local_run):
    out = f"s3://{BUCKET}/copied"
    for path in sorted(Path(local_run).rglob("*")):
        if path.is_file():
            bucket.put_bytes(f"{out}/{path.relative_to(local_run).as_posix()}", path.read_bytes())
    reached = open_dataset(out, storage_options=s3)
    # Another dataset of the same URL with other options (a closed port, tried once) finds nothing
    # there, and the first one goes on reading with its own (a process-wide registry would have
    # replaced them).
    elsewhere = {**s3, "endpoint_url": _closed_endpoint(), "config_kwargs": {"retries": {"total_max_attempts": 1}}}
    with pytest.raises(OSError, match="copied/index.parquet"):  # s3fs: not found, or the store unreachable
        open_dataset(out, storage_options=elsewhere)
    local = open_dataset(local_run)
    assert reached.storage.options(f"{out}/index.parquet") == s3 and local.storage == storage.DEFAULT
    np.testing.assert_array_equal(reached[1]["right"], local[1]["right"])
    np.testing.assert_array_equal(reached.depth(1), local.depth(1))
    # the options travel with the dataset (to DataLoader workers, pickled), and with its subsets
    copy = pickle.loads(pickle.dumps(reached.subset([3])))
    assert copy.storage == reached.storage and copy[0]["key"] == local[3]["key"]


def test_steps_read_and_cache_through_the_storage_of_their_resources(s3, photos):
    inputs_url, cache_url = f"s3://{BUCKET}/step/photos", f"s3://{BUCKET}/step/depth"
    names = sorted(path.name for path in photos.iterdir())[:2]
    # The options reach the steps only in the resources: nothing else in this process holds them.
    store = storage.Storage.of([(inputs_url, s3), (cache_url, s3)])
    for name in names:
        store.put_bytes(f"{inputs_url}/{name}", (photos / name).read_bytes())
    inputs = tuple(InputImage(i, inputs_url, name, "photos") for i, name in enumerate(names))
    resources = StepResources(
        run_name="t", seed=0, threads=1, inputs=inputs, settings={}, cache_dirs={"depth": cache_url}, storage=store
    )
    settings = ImageSettings(min_size=(128, 80), max_long_side=200)
    samples = [Sample(i.index, f"{i.index:09d}", 0, i.root, i.source, i.dataset) for i in inputs]
    ImagesStep.build(settings, resources)(samples)
    DepthStep.build(DepthSettings(cache=True), resources)(samples)
    assert [s.failure for s in samples] == [None, None]
    for sample, name in zip(samples, names, strict=True):
        np.testing.assert_array_equal(sample.image, ImageLoader(settings).load(InputImage(0, str(photos), name, "p")).image)
        assert sample.depth_info.depth_cache.startswith(f"{cache_url}/")
    assert len(store.glob(cache_url, "*/*.exr")) == 2  # the depth cache on S3, written with the same storage
