"""Object storage leaves nothing behind and fails in words (issue 23): local temporaries of remote
shards that killed processes left are removed by the next writer; an unreachable store is an
``mfsgen: error:`` line naming the URL, not a botocore traceback."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.shards import writer as writer_module
from mfsgen.shards.writer import ShardWriter, remove_stale_remote_temporaries
from tests.helpers.photos import write_photos

pytest.importorskip("s3fs")


def _killed_writer(tmp_path) -> str:
    """A process killed with SIGKILL while writing a remote shard; returns its local temporary."""
    script = (
        "import sys, time\n"
        "from mfsgen.shards.writer import ShardWriter\n"
        "writer = ShardWriter('s3://bucket/out/shards/000000.tar')\n"
        "writer.add('000000000', {'json': b'{}'})\n"
        "print(writer._tmp, flush=True)\n"
        "time.sleep(120)\n"
    )
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
    temporary = process.stdout.readline().strip()
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    return temporary


def test_a_killed_writers_local_temporary_is_removed_by_the_next_one(tmp_path, monkeypatch):
    temporary = _killed_writer(tmp_path)
    assert os.path.exists(temporary) and os.path.dirname(temporary) == str(tmp_path)
    live = tmp_path / f"mfsgen-shard-{writer_module._host()}-{os.getpid()}-abcdefgh.tar"
    other_host = tmp_path / f"mfsgen-shard-elsewhere-{os.getpid() + 1}-abcdefgh.tar"
    foreign = [tmp_path / "mfsgen-shard-notes.tar", tmp_path / "photo.tar", live, other_host]
    for path in foreign:
        path.write_bytes(b"not mfsgen's to remove")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setattr(writer_module, "_swept", set())
    writer = ShardWriter("s3://bucket/out/shards/000001.tar")  # a remote shard: swept once per process
    writer.abort()
    assert not os.path.exists(temporary)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in foreign)
    assert remove_stale_remote_temporaries(tmp_path) == []


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_an_unreachable_store_is_one_error_line_naming_the_url(tmp_path):
    write_photos(tmp_path / "photos", 1)
    endpoint = f"http://127.0.0.1:{_closed_port()}"
    raw = {
        "name": "t",
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": "s3://bucket/out", "storage_options": {"endpoint_url": endpoint, "key": "k", "secret": "s"}},
        "executor": {"backend": "sequential", "n_jobs": 1},
    }
    path = tmp_path / "m.yaml"
    path.write_text(json.dumps(raw))
    result = CliRunner().invoke(main, ["run", str(path), "--no-progress"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit), result.output
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("mfsgen: error: s3://bucket/out") and "EndpointConnectionError" in last, result.stderr
