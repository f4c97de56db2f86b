"""executor.inpaint: pass: the model fill's one session in the run's process serves the workers.

Forced on the CPU it must write the bytes of an inline run whatever the executor; the workers
never load the network; a request that raises fails its samples as inline; a server that is gone
stops the run with a message, never a hang, and nothing is left listening.
"""

from __future__ import annotations

import hashlib
import json
import socket
import tarfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pyarrow.parquet as pq
import pytest

from mfsgen.common.failures import SampleError
from mfsgen.common.steps import ServiceSetup
from mfsgen.onnx.runtime import ACCELERATOR_PROVIDERS
from mfsgen.runner.run import RunError, TooManyFailures, run
from mfsgen.shards.verify import verify_output
from mfsgen.synthesis import inpaint_model as im
from mfsgen.synthesis import inpaint_pass
from mfsgen.synthesis import step as synthesis_step
from mfsgen.synthesis.inpaint_pass import InpaintClient, InpaintPassError, InpaintServer, resolve_mode
from tests.helpers import onnx_models as om
from tests.helpers.photos import write_photos
from tests.runner.test_runner import make_manifest, tar_bytes

CONV_SPEC = {"normalisation": "none", "output_range": "0-1", "size": {"policy": "multiple", "multiple": 8}}


@pytest.fixture(scope="module")
def conv(tmp_path_factory) -> Path:
    """A small random-weight inpainter of any size (4 channels: quick on a CPU)."""
    return om.make_conv_inpaint_like(tmp_path_factory.mktemp("inpaint") / "conv.onnx", width=4)


@pytest.fixture(scope="module")
def photos(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("photos")
    write_photos(folder, 5)
    return folder


def model_fill_manifest(photos, out, model, executor, cache=False):
    synthesis = {"fill": "inpaint_model", "inpaint_model": {"model": str(model), "spec": CONV_SPEC, "cache": cache}}
    return make_manifest([{"path": str(photos)}], out, synthesis=synthesis, executor=executor)


def index_rows(out):
    return pq.read_table(out / "index.parquet")


def provenance(out):
    records = {}
    for path in sorted((out / "shards").glob("*.tar")):
        with tarfile.open(path) as tar:
            for member in tar.getmembers():
                if member.name.endswith(".json"):
                    records[member.name] = json.loads(tar.extractfile(member).read())
    return records


def no_pass_left(servers):
    """No server thread is alive, no server's port accepts a connection, and this thread (the
    sequential executor's client) holds no connection."""
    assert not [t.name for t in threading.enumerate() if t.name.startswith("mfsgen-inpaint")]
    assert getattr(inpaint_pass._thread, "connection", None) is None
    for server in servers:
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(server.address, timeout=2).close()


@pytest.fixture
def servers(monkeypatch):
    """The InpaintServers the runs of a test start."""
    started = []
    original = InpaintServer.__init__

    def recording(self, model):
        original(self, model)
        started.append(self)

    monkeypatch.setattr(InpaintServer, "__init__", recording)
    return started


@pytest.fixture(scope="module")
def inline_run(conv, photos, tmp_path_factory):
    out = tmp_path_factory.mktemp("inline") / "out"
    summary = run(model_fill_manifest(photos, out, conv, {"backend": "sequential"}, cache=True), progress=False)
    return out, summary


@pytest.fixture
def moved_after_start_up(monkeypatch):
    """Moves the model file away once start-up has loaded it (back after the test): a shard task
    that loads the network fails."""
    moved = []
    original = synthesis_step.check_inpaint_model

    def load_then_move(synthesis, resources):
        original(synthesis, resources)
        path = Path(synthesis.inpaint_model.model)
        moved.append((path.rename(path.with_suffix(".gone")), path))

    monkeypatch.setattr(synthesis_step, "check_inpaint_model", load_then_move)
    yield
    for gone, path in moved:
        gone.rename(path)


@pytest.mark.parametrize(
    "executor",
    [
        {"backend": "sequential"},
        {"backend": "sequential", "depth": "pass"},
        {"backend": "loky", "n_jobs": 1},
        {"backend": "loky", "n_jobs": 2},
    ],
    ids=["sequential", "sequential_depth_pass", "loky_n_jobs_1", "loky_n_jobs_2"],  # n_jobs 1 runs in this process
)
def test_pass_writes_the_bytes_of_an_inline_run(executor, conv, photos, inline_run, tmp_path, servers, moved_after_start_up):
    """Without the model file once start-up has loaded it: no shard task loads the network."""
    reference, inline = inline_run
    digest = hashlib.sha256(conv.read_bytes()).hexdigest()
    out = tmp_path / "pass"
    summary = run(model_fill_manifest(photos, out, conv, {**executor, "inpaint": "pass"}, cache=True), progress=False)
    assert not conv.exists()  # moved away during the run
    assert inline["inpaint"] == {"mode": "inline", "model": str(conv), "model_sha256": digest}
    assert summary["inpaint"]["mode"] == "pass" and summary["inpaint"]["model_sha256"] == digest
    # the workers' synthesis batches (3 and 2 inputs per shard), one request each
    assert summary["inpaint"]["requests"] == 2 and summary["inpaint"]["views"] == 5 == summary["ok"]
    assert tar_bytes(out) == tar_bytes(reference)  # every member's bytes
    assert index_rows(out).equals(index_rows(reference))  # their SHA-256 columns included
    assert sorted(p.name for p in (out / "inpaint_cache").rglob("*.png")) == sorted(
        p.name for p in (reference / "inpaint_cache").rglob("*.png")
    )
    assert {r["inpaint_model_sha256"] for r in provenance(out).values()} == {digest}
    assert verify_output(out).problems == []  # the summary's new section and the new key included
    card = (out / "README.md").read_text()
    assert "## Inpainting model" in card and f"SHA-256 `{digest}`" in card and "user-supplied" in card
    no_pass_left(servers)


def test_inline_workers_load_the_network(conv, photos, tmp_path, moved_after_start_up):
    """The control of the test above: inline, the workers open the model file, which is gone."""
    executor = {"backend": "loky", "n_jobs": 2, "inpaint": "inline"}
    with pytest.raises(im.ModelSpecError, match="synthesis.inpaint_model.model: file not found: "):
        run(model_fill_manifest(photos, tmp_path / "inline", conv, executor), progress=False)


def test_a_request_that_raises_fails_its_samples_as_inline(conv, photos, tmp_path, monkeypatch, servers):
    original = im.InpaintModel.fill
    calls = []

    def second_call_fails(self, images, holes):
        calls.append(len(images))
        if len(calls) % 2 == 0:  # the second shard's batch, in each run
            raise RuntimeError("out of device memory")
        return original(self, images, holes)

    monkeypatch.setattr(im.InpaintModel, "fill", second_call_fails)  # this process: the server's model, inline's too
    outs = {}
    for mode in ("inline", "pass"):
        outs[mode] = tmp_path / mode
        summary = run(model_fill_manifest(photos, outs[mode], conv, {"backend": "sequential", "inpaint": mode}), progress=False)
        assert summary["ok"] == 3 and summary["failed"] == 2  # the run went on
    rows = index_rows(outs["pass"])
    assert rows.equals(index_rows(outs["inline"])) and tar_bytes(outs["pass"]) == tar_bytes(outs["inline"])
    failed = [r for r in rows.to_pylist() if r["status"] == "failed"]
    assert {r["error_code"] for r in failed} == {"synthesis.unexpected"}
    assert failed[0]["error"] == "synthesis: unexpected RuntimeError: out of device memory"
    no_pass_left(servers)


def test_an_output_of_another_size_fails_with_the_inline_code(photos, tmp_path):
    half = om._save(
        tmp_path / "half.onnx",
        [om.helper.make_node("AveragePool", ["image"], ["result"], kernel_shape=[2, 2], strides=[2, 2])],
        [om._image("image", ["b", 3, "h", "w"]), om._image("mask", ["b", 1, "h", "w"])],
        [om._image("result", ["b", 3, "oh", "ow"])],
        [],
    )
    for mode in ("inline", "pass"):
        with pytest.raises(TooManyFailures) as every_input_failed:
            run(model_fill_manifest(photos, tmp_path / mode, half, {"backend": "sequential", "inpaint": mode}), progress=False)
        assert every_input_failed.value.summary["failures_by_code"] == {"synthesis.inpaint_output": 5}
    assert index_rows(tmp_path / "pass").equals(index_rows(tmp_path / "inline"))


def test_a_server_gone_mid_run_stops_the_run(conv, photos, tmp_path, monkeypatch, servers):
    def gone(self, images, holes):
        raise EOFError  # as if the server's end of the connection had closed

    monkeypatch.setattr(InpaintServer, "_answer", gone)
    started = time.monotonic()
    with pytest.raises(RunError, match=r"the inpaint pass at 127\.0\.0\.1:\d+ closed the connection .* stopped serving"):
        run(
            model_fill_manifest(photos, tmp_path / "out", conv, {"backend": "loky", "n_jobs": 2, "inpaint": "pass"}),
            progress=False,
        )
    assert time.monotonic() - started < 60
    no_pass_left(servers)


def test_an_interrupt_stops_the_server(conv, photos, tmp_path, monkeypatch, servers):
    original = InpaintClient.fill

    def interrupted(self, images, holes):
        original(self, images, holes)  # a connection, and its server thread waiting for the next request
        raise KeyboardInterrupt

    monkeypatch.setattr(InpaintClient, "fill", interrupted)  # the sequential executor's client runs in this thread
    with pytest.raises(KeyboardInterrupt):
        run(model_fill_manifest(photos, tmp_path / "out", conv, {"backend": "sequential", "inpaint": "pass"}), progress=False)
    assert len(servers) == 1
    no_pass_left(servers)


def test_a_client_fails_fast_on_a_server_that_is_gone_stuck_or_not_the_run_s(conv, monkeypatch):
    model = im.load_inpaint_model(im.InpaintModelSettings(model=str(conv), spec=CONV_SPEC), threads=1)
    image, holes = np.full((40, 48, 3), 90, np.uint8), np.zeros((40, 48), bool)
    holes[:, :6] = True
    server = InpaintServer(model)
    client = server.client()
    with pytest.raises(InpaintPassError, match="did not complete its key handshake .*not this run's key: AuthenticationError"):
        InpaintClient(server.address, b"not the run's key", client.name, client.sha256).fill([image], [holes])
    np.testing.assert_array_equal(client.fill([image], [holes])[0], model.fill([image], [holes])[0])
    server.stop()
    with pytest.raises(InpaintPassError, match="closed the connection"):
        client.fill([image], [holes])
    with pytest.raises(InpaintPassError, match="cannot reach the inpaint pass at 127.0.0.1:.*refused"):
        client.fill([image], [holes])
    with socket.create_server(("127.0.0.1", 0)) as silent:  # accepts, then never speaks
        monkeypatch.setattr(inpaint_pass, "CONNECT_SECONDS", 0.3)
        started = time.monotonic()
        with pytest.raises(InpaintPassError, match=r"did not complete its key handshake \(no answer within 0.3 s"):
            InpaintClient(silent.getsockname(), b"key", "m", "0").fill([image], [holes])
        assert time.monotonic() - started < 5


def test_what_a_fill_raised_reaches_the_worker_as_itself():
    class Unpicklable(Exception):
        def __init__(self, a, b):
            super().__init__(f"{a} {b}")

    error = inpaint_pass.portable(SampleError("synthesis.inpaint_output", "bad size"))
    assert type(error) is SampleError and (error.code, error.detail) == ("synthesis.inpaint_output", "bad size")
    assert type(inpaint_pass.portable(im.ModelSpecError("x"))) is im.ModelSpecError
    fallback = inpaint_pass.portable(Unpicklable(1, 2))
    assert type(fallback) is RuntimeError and str(fallback) == "Unpicklable: 1 2"


def test_modes_auto_and_the_refusals(conv, photos, tmp_path):
    on = lambda provider: SimpleNamespace(providers=[provider, "CPUExecutionProvider"])  # noqa: E731
    local, remote = ServiceSetup(2, remote=False), ServiceSetup(2, remote=True)
    assert resolve_mode(local, on("CPUExecutionProvider")) == "inline"
    assert all(resolve_mode(local, on(p)) == "pass" for p in ACCELERATOR_PROVIDERS)
    assert resolve_mode(remote, on("CUDAExecutionProvider")) == "inline"  # its workers cannot reach this process
    assert resolve_mode(ServiceSetup(2, False, modes={"inpaint": "pass"}), on("CPUExecutionProvider")) == "pass"
    assert resolve_mode(local, None) == "inline"
    with pytest.raises(RunError, match="executor.inpaint: 'pass' needs a model fill"):
        run(make_manifest([{"path": str(photos)}], tmp_path / "plain", executor={"inpaint": "pass"}), progress=False)
    executor = {"backend": "dask", "address": "tcp://10.0.0.2:8786", "inpaint": "pass"}
    with pytest.raises(
        RunError, match="workers of the Dask cluster at tcp://10.0.0.2:8786 cannot reach.*use executor.inpaint: inline"
    ):
        run(model_fill_manifest(photos, tmp_path / "dask", conv, executor), progress=False)
    assert not (tmp_path / "dask" / "shards").exists()  # refused at start-up


def test_a_run_without_a_model_fill_records_no_inpainting_model(photos, tmp_path):
    summary = run(make_manifest([{"path": str(photos)}], tmp_path / "out", executor={"backend": "sequential"}), progress=False)
    assert "inpaint" not in summary and "Inpainting model" not in (tmp_path / "out" / "README.md").read_text()
    assert not any("inpaint_model_sha256" in record for record in provenance(tmp_path / "out").values())


@pytest.mark.slow
def test_pass_serves_a_local_dask_cluster(conv, photos, inline_run, tmp_path):
    pytest.importorskip("dask.distributed")
    executor = {"backend": "dask", "n_jobs": 2, "inpaint": "pass"}
    summary = run(model_fill_manifest(photos, tmp_path / "dask", conv, executor, cache=True), progress=False)
    assert summary["inpaint"]["requests"] == 2 and summary["ok"] == 5
    assert tar_bytes(tmp_path / "dask") == tar_bytes(inline_run[0])
