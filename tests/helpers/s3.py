"""An S3 server on 127.0.0.1 for tests (moto's standalone server): no other network is used."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from mfsgen.common.storage import Storage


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
