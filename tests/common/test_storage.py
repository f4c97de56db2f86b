"""The storage layer on local paths and on an S3 server started on 127.0.0.1 (moto).

Whole runs to and from S3 are in tests/runner/test_object_storage.py.
"""

from __future__ import annotations

import pickle
import socket

import pytest

from mfsgen.common import storage
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.writer import ShardWriter
from tests.helpers.s3 import bucket_storage, s3_bucket

BUCKET = "mfsgen-storage"


@pytest.fixture(scope="module")
def s3():
    """The storage reaching the test bucket (its options are given only here)."""
    with s3_bucket(BUCKET) as options:
        yield bucket_storage(BUCKET, options)


def test_local_paths_keep_plain_file_calls(tmp_path):
    local = storage.DEFAULT
    target = tmp_path / "a" / "b.bin"
    local.put_bytes(str(target), b"data")
    assert target.read_bytes() == b"data" and list(target.parent.iterdir()) == [target]  # no temporary left
    assert local.put_bytes(f"file://{tmp_path}/c.bin", b"x") is None and (tmp_path / "c.bin").read_bytes() == b"x"
    assert local.size(str(target)) == 4 and local.is_file(str(target)) and local.is_dir(str(tmp_path / "a"))
    assert storage.join(str(tmp_path), "shards", "000000.tar") == str(tmp_path / "shards" / "000000.tar")
    assert storage.relative_to(str(target), str(tmp_path)) == "a/b.bin"
    assert storage.relative_to("/elsewhere/x", str(tmp_path)) is None
    assert local.glob(str(tmp_path), "*.bin") == [str(tmp_path / "c.bin")]
    local.remove(str(target))
    assert not target.exists() and local.list_dir(str(tmp_path / "a")) == [] and local.list_dir(str(tmp_path / "b")) == []


def test_options_by_longest_prefix_in_an_immutable_value():
    store = storage.Storage.of(
        [
            ("s3://bucket/", {"anon": True}),
            ("s3://bucket/out", {"key": "k1", "secret": "s1"}),
            ("/local/path", {"key": "ignored"}),  # local paths take no options
            ("gs://other", None),  # no options: nothing to register
        ]
    )
    assert store.options("s3://bucket/out/shards/000000.tar") == {"key": "k1", "secret": "s1"}
    assert store.options("s3://bucket/outside/x") == {"anon": True} and store.options("s3://bucket") == {"anon": True}
    assert store.options("s3://bucketful/x") == {} and store.options("gs://other/x") == {}
    assert [prefix for prefix, _ in store.prefixes] == ["s3://bucket", "s3://bucket/out"]
    # a new value, the old one unchanged: nothing is shared between the holders of a Storage
    changed = store.with_options("s3://bucket/out", {"key": "k2"})
    assert changed.options("s3://bucket/out/x") == {"key": "k2"} and store.options("s3://bucket/out/x")["key"] == "k1"
    store.options("s3://bucket/out/x")["key"] = "edited"  # a copy: the value cannot be edited through it
    assert store.options("s3://bucket/out/x")["key"] == "k1"
    with pytest.raises(AttributeError):
        store.prefixes = ()  # type: ignore[misc]
    assert storage.DEFAULT.options("s3://bucket/out/x") == {}
    # picklable (it travels to workers) and hashable (layouts holding it are); credentials are not shown
    assert pickle.loads(pickle.dumps(store)) == store and hash(store) == hash(pickle.loads(pickle.dumps(store)))
    assert "s1" not in repr(store) and "k1" not in repr(store) and "s3://bucket/out: [key, secret]" in repr(store)
    assert "s1" not in repr(OutputLayout("s3://bucket/out", store))


def test_object_store_operations(s3):
    root = f"s3://{BUCKET}/ops"
    s3.put_bytes(storage.join(root, "x", "one.json"), b"1")
    s3.put_bytes(storage.join(root, "x", "two.tar"), b"22")
    s3.put_bytes(storage.join(root, "top.tar"), b"333")
    assert storage.join(root, "x", "one.json") == f"{root}/x/one.json"
    assert s3.read_bytes(f"{root}/x/two.tar") == b"22" and s3.size(f"{root}/top.tar") == 3
    assert s3.exists(f"{root}/x") and s3.is_dir(f"{root}/x") and not s3.is_file(f"{root}/x")
    assert not s3.exists(f"{root}/missing.json")
    with pytest.raises(FileNotFoundError):
        s3.size(f"{root}/missing.json")
    assert s3.glob(root, "*.tar") == [f"{root}/top.tar"]
    assert s3.list_files(root) == [f"{root}/top.tar", f"{root}/x/one.json", f"{root}/x/two.tar"]
    assert s3.list_dir(root) == [f"{root}/top.tar", f"{root}/x"]
    assert storage.relative_to(f"{root}/x/two.tar", root) == "x/two.tar"
    with s3.open_file(f"{root}/x/two.tar", "rb", cache_type="none") as handle:
        handle.seek(1)
        assert handle.read(1) == b"2"
    for name in ("one.json", "two.tar", "two.tar"):  # the second time absent: nothing to do
        s3.remove(f"{root}/x/{name}")
    assert s3.list_files(root) == [f"{root}/top.tar"]


def test_remote_shard_is_uploaded_whole_and_identical_to_a_local_one(s3, tmp_path):
    members = {"left.png": b"\x89PNG" + bytes(range(200)), "json": b"{}"}
    with ShardWriter(tmp_path / "000000.tar") as local:
        local.add("000000000", members)
    url = f"s3://{BUCKET}/writer/000000.tar"
    with ShardWriter(url, s3) as remote:
        remote.add("000000000", members)
        temporary = remote._tmp
        assert not s3.exists(url)  # nothing visible before it is complete
    assert not temporary.exists()
    assert s3.read_bytes(url) == (tmp_path / "000000.tar").read_bytes()

    with pytest.raises(RuntimeError), ShardWriter(f"s3://{BUCKET}/writer/000001.tar", s3) as failed:
        failed.add("000000000", members)
        raise RuntimeError("killed")
    assert not s3.exists(f"s3://{BUCKET}/writer/000001.tar") and not failed._tmp.exists()


def test_options_are_those_of_the_storage_used_not_of_the_process(s3):
    """Two storages in one process, the same URL: one reaches the server, the other a closed port."""
    url = f"s3://{BUCKET}/own/x.bin"
    s3.put_bytes(url, b"x")
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        closed = f"http://127.0.0.1:{probe.getsockname()[1]}"
    one_try = {"config_kwargs": {"retries": {"total_max_attempts": 1}}}
    other = storage.Storage.of([(f"s3://{BUCKET}", {**s3.options(url), "endpoint_url": closed, **one_try})])
    with pytest.raises(storage.StorageError, match=closed.split("//")[1]):
        other.read_bytes(url)
    assert s3.read_bytes(url) == b"x"  # the other storage's use changed nothing for this one


@pytest.mark.parametrize("where", ["local", "memory"])
def test_read_bytes_refuses_a_file_above_its_limit(tmp_path, where):
    url = str(tmp_path / "f") if where == "local" else f"memory://{tmp_path.name}/f"
    store = storage.Storage()
    store.put_bytes(url, b"x" * 10)
    assert store.read_bytes(url, 10) == b"x" * 10 and store.read_bytes(url) == b"x" * 10
    with pytest.raises(storage.FileTooLargeError, match="holds more than 9 bytes"):
        store.read_bytes(url, 9)
