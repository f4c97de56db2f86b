"""An S3 server on 127.0.0.1 for tests (moto's standalone server): no other network is used."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from mfsgen.common.storage import Storage
from mfsgen.shards.verify import verify_output


@contextmanager
def s3_bucket(bucket: str) -> Iterator[dict[str, Any]]:
    """Start a fresh server with an empty ``bucket``; yields the fsspec storage options reaching it
    (`bucket_storage` makes the `Storage` that uses them; nothing is registered process-wide)."""
    moto_server = pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        # Explicit credentials: nothing from the environment (a real AWS account) is used.
        options = {"endpoint_url": f"http://{host}:{port}", "key": "testing", "secret": "testing"}
        fs, _ = bucket_storage(bucket, options).filesystem(f"s3://{bucket}")
        fs.mkdir(bucket)
        yield options
    finally:
        server.stop()


def bucket_storage(bucket: str, options: dict[str, Any]) -> Storage:
    """The storage reaching ``s3://bucket`` with the server's ``options`` (from `s3_bucket`)."""
    return Storage.of([(f"s3://{bucket}", options)])


def run_objects(prefix: str, store: Storage) -> dict[str, bytes]:
    """Every object under ``prefix`` that a run's bytes are compared by: shards, indexes, depth maps."""
    fs, _ = store.filesystem(prefix)
    fs.invalidate_cache()  # listings cached while the run was writing
    found = {}
    for path in fs.find(prefix.removeprefix("s3://")):
        name = path.removeprefix(prefix.removeprefix("s3://")).lstrip("/")
        # stats JSONs record timings; everything else is the same bytes
        if name.startswith(("shards/", "depth_cache/")) and not name.endswith("_stats.json") or name.endswith(".parquet"):
            found[name] = fs.cat_file(path)
    return found


def assert_same_run(out: str, reference: str, store: Storage, samples: int, local: Path) -> None:
    """The run at ``out`` wrote the bytes of the one at ``reference``, one tar a sample, and its
    copy in the local folder ``local`` verifies (verify reads local folders)."""
    produced, expected = run_objects(out, store), run_objects(reference, store)
    assert sorted(produced) == sorted(expected) and len([n for n in produced if n.endswith(".tar")]) == samples
    assert [n for n in produced if produced[n] != expected[n]] == []
    fs, _ = store.filesystem(out)
    fs.get(out.removeprefix("s3://") + "/", str(local), recursive=True)
    report = verify_output(local)
    assert report.ok and report.samples == samples, [str(p) for p in report.problems]
