"""The model zoo: registry entries, and the downloader against a local HTTP server on 127.0.0.1
(a good file, a wrong checksum, a connection cut halfway then retried, a 404; pooch does the HTTP)."""

from __future__ import annotations

import hashlib
import json
import re
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from mfsgen.depth import zoo
from mfsgen.depth.onnx_model import load_depth_model
from mfsgen.depth.spec import ModelSpec, ModelSpecError, bind_spec
from mfsgen.onnx.runtime import create_session
from mfsgen.onnx.tensors import signature
from tests.helpers import onnx_models as om

PAYLOAD = np.random.default_rng(0).bytes(300_000)
DIGEST = hashlib.sha256(PAYLOAD).hexdigest()


class Server(ThreadingHTTPServer):
    """Serves /good, /cut (its first answer stops halfway), /busy (first a 503), /model.onnx; 404 otherwise."""

    def __init__(self, files: dict[str, bytes]) -> None:
        super().__init__(("127.0.0.1", 0), Handler)
        self.files = files
        self.requests: list[tuple[str, str | None]] = []
        self.cuts_left = 1

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"


class Handler(BaseHTTPRequestHandler):
    server: Server

    def log_message(self, format: str, *args: object) -> None:  # keep test output quiet
        pass

    def do_GET(self) -> None:
        self.server.requests.append((self.path, self.headers.get("Range")))
        body = self.server.files.get(self.path)
        if body is None:
            self.send_error(404, "Not Found")
            return
        if self.path == "/busy" and self.server.cuts_left:
            self.server.cuts_left -= 1
            self.send_error(503, "Service Unavailable")
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.path == "/cut" and self.server.cuts_left:
            self.server.cuts_left -= 1
            body = body[: len(body) // 2]  # promise everything, send half, hang up
        self.wfile.write(body)


@pytest.fixture
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    model = om.make_midas_small_like(tmp_path_factory.mktemp("served") / "model.onnx").read_bytes()
    httpd = Server({"/good": PAYLOAD, "/cut": PAYLOAD, "/busy": PAYLOAD, "/model.onnx": model})
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    yield httpd
    httpd.shutdown()
    httpd.server_close()


def fetch(server: Server, path: str, dest: Path, **kwargs) -> str:
    return zoo.download(server.url + path, dest, progress=False, backoff=0, timeout=10, **kwargs)


# --- downloader -----------------------------------------------------------------------------------


def test_good_file(server: Server, tmp_path: Path) -> None:
    dest = tmp_path / "models" / "good.onnx"
    assert fetch(server, "/good", dest, sha256=DIGEST.upper()) == DIGEST
    assert dest.read_bytes() == PAYLOAD
    assert list((tmp_path / "models").iterdir()) == [dest]  # pooch's temporary file is gone


def test_wrong_checksum_is_deleted_never_used(server: Server, tmp_path: Path) -> None:
    dest = tmp_path / "bad.onnx"
    with pytest.raises(zoo.ModelDigestError, match=f"expected sha256 {'0' * 64}, got {DIGEST}"):
        fetch(server, "/good", dest, sha256="0" * 64)
    assert list(tmp_path.iterdir()) == []


def test_connection_cut_halfway_is_retried(server: Server, tmp_path: Path) -> None:
    dest = tmp_path / "cut.onnx"
    assert fetch(server, "/cut", dest, sha256=DIGEST) == DIGEST
    assert dest.read_bytes() == PAYLOAD and list(tmp_path.iterdir()) == [dest]
    assert server.requests == [("/cut", None), ("/cut", None)]  # pooch starts again: it does not resume


def test_a_busy_server_is_asked_again(server: Server, tmp_path: Path) -> None:
    assert fetch(server, "/busy", tmp_path / "busy.onnx", sha256=DIGEST) == DIGEST
    assert server.requests == [("/busy", None), ("/busy", None)]


def test_a_file_url_is_copied_and_checked(tmp_path: Path) -> None:
    (tmp_path / "mirror").mkdir()
    (tmp_path / "mirror" / "m.onnx").write_bytes(PAYLOAD)
    url = (tmp_path / "mirror" / "m.onnx").as_uri()
    assert zoo.download(url, tmp_path / "cache" / "m.onnx", sha256=DIGEST, progress=False) == DIGEST
    with pytest.raises(zoo.DownloadError, match="failed after 1 attempt: .*No such file"):
        zoo.download(url + ".missing", tmp_path / "cache" / "n.onnx", progress=False)
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["m.onnx"]


def test_404_is_not_retried(server: Server, tmp_path: Path) -> None:
    with pytest.raises(zoo.DownloadError, match="HTTP 404 Not Found for http://127.0.0.1:\\d+/missing"):
        fetch(server, "/missing", tmp_path / "missing.onnx")
    assert server.requests == [("/missing", None)]


def test_unreachable_server_fails_after_retries(tmp_path: Path) -> None:
    with pytest.raises(zoo.DownloadError, match="failed after 2 attempts"):
        zoo.download("http://127.0.0.1:9/none", tmp_path / "x.onnx", progress=False, retries=1, backoff=0, timeout=2)


# --- pull, recorded checksum, cache ---------------------------------------------------------------


def entry(server: Server, sha256: str | None, name: str = "test_midas") -> zoo.ZooEntry:
    return zoo.ZooEntry(
        name=name,
        description="MiDaS-small-like test model",
        url=server.url + "/model.onnx",
        sha256=sha256,
        licence="MIT",
        non_commercial=False,
        homepage="https://example.invalid",
        spec={"normalisation": "none", "output_kind": "inverse_depth"},
    )


def test_pull_records_and_checks_every_later_use(server: Server, tmp_path: Path) -> None:
    model_bytes = server.files["/model.onnx"]
    digest = hashlib.sha256(model_bytes).hexdigest()
    item = entry(server, digest)
    path = zoo.pull(item, cache_dir=tmp_path, progress=False)
    assert path == tmp_path / "models" / "test_midas.onnx" and path.read_bytes() == model_bytes
    assert (tmp_path / "models" / "test_midas.onnx.sha256").read_text() == f"{digest}  test_midas.onnx\n"
    assert zoo.verified_model_path(item, tmp_path) == (path, digest)
    assert zoo.pull(item, cache_dir=tmp_path, progress=False) == path and len(server.requests) == 1  # kept

    path.write_bytes(model_bytes[:-1] + b"\0")  # silently corrupted on disk
    with pytest.raises(zoo.ModelDigestError, match="corrupted or was modified.*mfsgen models pull test_midas"):
        zoo.verified_model_path(item, tmp_path)
    zoo.pull(item, cache_dir=tmp_path, progress=False)  # published: the file is wrong, removed and downloaded again
    assert zoo.verified_model_path(item, tmp_path) == (path, digest) and len(server.requests) == 2


def test_pull_with_wrong_published_checksum_leaves_nothing(server: Server, tmp_path: Path) -> None:
    with pytest.raises(zoo.ModelDigestError):
        zoo.pull(entry(server, "f" * 64), cache_dir=tmp_path, progress=False)
    with pytest.raises(zoo.ModelNotPulledError, match="run `mfsgen models pull test_midas`"):
        zoo.verified_model_path(entry(server, "f" * 64), tmp_path)


def test_unpublished_checksum_is_recorded_on_first_download(
    server: Server, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    item = entry(server, None)
    path = zoo.pull(item, cache_dir=tmp_path, progress=False)
    assert "no published checksum; recorded sha256" in caplog.text
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert zoo.verified_model_path(item, tmp_path)[1] == digest
    path.write_bytes(b"swapped")
    with pytest.raises(zoo.ModelDigestError):
        zoo.verified_model_path(item, tmp_path)


def first_pull_placed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[zoo.ZooEntry, Path, bytes]:
    """A zoo entry without a published digest, offline, its model file's path and a model's bytes."""
    monkeypatch.setenv("MFSGEN_OFFLINE", "1")
    item = zoo.ZooEntry("test_first", "test", "https://127.0.0.1:9/none.onnx", None, "MIT", False, "h", {})
    path = zoo.model_file(item.name, tmp_path)
    path.parent.mkdir(parents=True)
    return item, path, om.make_midas_small_like(tmp_path / "made.onnx").read_bytes()


def test_a_first_pull_records_only_an_onnx_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    item, path, model = first_pull_placed(tmp_path, monkeypatch)
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(zoo.DownloadError, match=r"is not an ONNX model.*: removed it; .*downloads are off"):
        zoo.pull(item, tmp_path, progress=False)
    assert not path.exists() and not zoo._record_file(path).exists()
    path.write_bytes(model)
    assert zoo.pull(item, tmp_path, progress=False) == path
    assert zoo.verified_model_path(item, tmp_path) == (path, hashlib.sha256(model).hexdigest())


def test_a_file_unlike_the_first_pull_is_kept_and_its_record_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    item, path, model = first_pull_placed(tmp_path, monkeypatch)
    path.write_bytes(om.make_midas_large_like(tmp_path / "other.onnx").read_bytes())
    zoo.pull(item, tmp_path, progress=False)  # the first pull: another model
    path.write_bytes(model)
    record, digest = zoo._record_file(path), hashlib.sha256(model).hexdigest()
    for _ in range(2):  # never removed: the same answer every time
        with pytest.raises(zoo.ModelDigestError, match=f"differs from the file first pulled: sha256 {digest}") as error:
            zoo.pull(item, tmp_path, progress=False)
        assert f"remove {record}" in str(error.value) and path.read_bytes() == model
    record.unlink()
    assert zoo.pull(item, tmp_path, progress=False) == path
    assert zoo.verified_model_path(item, tmp_path) == (path, digest)


def test_a_first_pull_from_a_mirror_that_is_no_model_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    item, path, _ = first_pull_placed(tmp_path, monkeypatch)
    monkeypatch.delenv("MFSGEN_OFFLINE")
    (tmp_path / "test_first.onnx").write_bytes(b"<html>Not found</html>")
    monkeypatch.setenv("MFSGEN_MODEL_MIRROR", tmp_path.as_uri())
    with pytest.raises(zoo.DownloadError, match="is not an ONNX model"):
        zoo.pull(item, tmp_path, progress=False)
    assert not path.exists() and not zoo._record_file(path).exists()


def test_models_pull_warns_as_log_lines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from click.testing import CliRunner

    from mfsgen.cli import main

    item, path, model = first_pull_placed(tmp_path, monkeypatch)
    monkeypatch.setitem(zoo.ZOO, item.name, item)
    path.write_bytes(model)
    result = CliRunner().invoke(main, ["models", "pull", item.name, "--cache-dir", str(tmp_path)])
    assert result.exit_code == 0, result.stderr
    assert result.stderr.startswith("mfsgen: WARNING: test_first has no published checksum; recorded sha256")
    assert "UserWarning" not in result.stderr


def test_manifest_names_a_pulled_zoo_model(server: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path))
    item = entry(server, None)
    monkeypatch.setitem(zoo.ZOO, item.name, item)
    with pytest.raises(zoo.ModelNotPulledError):
        load_depth_model({"model": item.name})
    zoo.pull(item.name, progress=False)
    model = load_depth_model({"model": item.name, "batch_size": 2}, threads=1)
    assert model.name == "test_midas" and model.spec.size.size == (256, 256)
    assert model.sha256 == hashlib.sha256(server.files["/model.onnx"]).hexdigest()
    assert model.predict([np.tile(np.arange(64, dtype=np.uint8)[:, None, None], (1, 80, 3))])[0].error is None


def test_cache_dir_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("MFSGEN_CACHE", str(tmp_path / "c"))
    assert zoo.cache_dir() == tmp_path / "c"
    assert zoo.model_file("midas_v21_small") == tmp_path / "c" / "models" / "midas_v21_small.onnx"
    assert zoo.cache_dir(tmp_path / "o") == tmp_path / "o"
    monkeypatch.delenv("MFSGEN_CACHE")
    assert zoo.cache_dir() == Path.home() / ".cache" / "mfsgen"


# --- registry -------------------------------------------------------------------------------------


def test_registry_entries() -> None:
    names = [e.name for e in zoo.list_models()]
    for required in [
        "midas_v21_small",
        "midas_v21_large",
        "depth_anything_v2_small",
        "depth_anything_v2_small_static",
        "dpt_hybrid",
        "metric3d_v2_small",
    ]:
        assert required in names
    for item in zoo.list_models():
        assert item.url.startswith("https://") and item.licence
        assert item.sha256 is None or re.fullmatch(r"[0-9a-f]{64}", item.sha256)
        if item.task == "depth":  # the inpainting entries' specs: tests/synthesis/test_inpaint_model.py
            ModelSpec.from_dict(item.spec)
    non_commercial = {e.name for e in zoo.list_models() if e.non_commercial}
    assert non_commercial == {"depth_anything_v2_base", "depth_anything_v2_large", "depth_anything_v2_base_hf"}
    with pytest.raises(ValueError, match="unknown zoo model 'midas'; known: midas_v21_small"):
        zoo.get_entry("midas")
    with pytest.raises(KeyError):
        zoo.pull("midas", progress=False)


def test_describe_lines(tmp_path: Path) -> None:
    line = zoo.describe(zoo.ZOO["depth_anything_v2_large"], tmp_path)
    assert "shorter side 518, sides x14" in line and "NON-COMMERCIAL CC-BY-NC-4.0" in line and "not pulled" in line
    assert " first pull " in line and " ? " in line  # no verified digest, size unknown
    metric = zoo.model_file("metric3d_v2_small", tmp_path)
    metric.parent.mkdir(parents=True)
    metric.write_bytes(b"")
    line = zoo.describe(zoo.ZOO["metric3d_v2_small"], tmp_path)
    assert "padded into 1064x616" in line and " metric_depth " in line and " pulled " in line
    assert " 76 MB " in line and " pinned " in line and "NON-COMMERCIAL" not in line
    assert line.endswith(zoo.ZOO["metric3d_v2_small"].licence)
    header = zoo.describe_header()
    assert [header.index(t) for t in ("name", "output", "sha256", "licence")] == [
        line.index(v) for v in ("metric3d_v2_small", "metric_depth", "pinned", "code BSD-2-Clause")
    ]


def test_entries_fixed_by_checking_the_exporters() -> None:
    static = zoo.ZOO["depth_anything_v2_small_static"]
    assert static.spec["input"] == "l_x_" and "output" not in static.spec
    assert static.sha256 == "d2b11a11c1d4a12b47608fa65a17ee9a4c605b55ee1730c8e3b526304f2562be"
    metric3d = zoo.ZOO["metric3d_v2_small"]
    assert "/resolve/ee63b95d92d2f629b3e019e88f57eea7c1e97d4b/onnx/" in metric3d.url
    assert metric3d.licence == (
        "code BSD-2-Clause; the Hugging Face repository declares cc0-1.0; upstream states no licence for the weights"
    )


# How each exporter writes its graph: names, dtypes and shapes (docs/depth.md, "Zoo").
_DA2_DYNAMIC = (["batch_size", 3, "height", "width"], ["batch_size", "height", "width"])
_HF = ("pixel_values", "predicted_depth", ["batch_size", 3, "height", "width"], ["batch_size", "height", "width"])
EXPORTS = {
    "midas_v21_small": om.make_midas_small_like,
    "midas_v21_large": om.make_midas_large_like,
    "midas_v31_swin2_large": lambda p: om.make_midas_v31_like(p, 384),
    "midas_v31_swin2_tiny": lambda p: om.make_midas_v31_like(p, 256),
    "dpt_large": lambda p: om.make_midas_v31_like(p, 384),
    "dpt_hybrid": om.make_torch_default_names_like,
    # V1: batch fixed at 1 (only height and width were dynamic axes), output [1, 1, H, W].
    "depth_anything_v1_small": lambda p: om.make_patch14_like(
        p, "image", "depth", [1, 3, "height", "width"], [1, 1, "height", "width"]
    ),
    "depth_anything_v2_small": lambda p: om.make_patch14_like(p, "image", "depth", *_DA2_DYNAMIC),
    # TorchDynamo export: input `l_x_`, fixed 1x3x518x518, an output not called `depth`.
    "depth_anything_v2_small_static": lambda p: om.make_patch14_like(p, "l_x_", "relu_1", [1, 3, 518, 518], [1, 518, 518]),
    "depth_anything_v2_base": lambda p: om.make_patch14_like(p, "image", "depth", *_DA2_DYNAMIC),
    "depth_anything_v2_large": lambda p: om.make_patch14_like(p, "image", "depth", *_DA2_DYNAMIC),
    "depth_anything_v2_small_indoor": lambda p: om.make_patch14_like(p, "image", "depth", *_DA2_DYNAMIC),
    "depth_anything_v2_small_outdoor": lambda p: om.make_patch14_like(p, "image", "depth", *_DA2_DYNAMIC),
    "depth_anything_v2_small_hf": lambda p: om.make_patch14_like(p, *_HF),
    "depth_anything_v2_base_hf": lambda p: om.make_patch14_like(p, *_HF),
    "metric3d_v2_small": lambda p: om.make_metric_like(p, fp16=True),
    "metric3d_v2_large": lambda p: om.make_metric_like(p, fp16=True),
    # Two inputs (`image`, int64 scalar `num_tokens`), four outputs, the point map first.
    "moge2_vits": om.make_moge2_like,
}


def test_every_zoo_entry_has_an_export_signature() -> None:
    assert set(EXPORTS) == set(zoo.ZOO)


@pytest.mark.parametrize("name", sorted(EXPORTS))
def test_zoo_specs_bind_to_their_exports_and_run(name: str, tmp_path: Path) -> None:
    path = EXPORTS[name](tmp_path / f"{name}.onnx")
    session = create_session(path, ["CPUExecutionProvider"], 1)
    inputs, outputs = signature(session.get_inputs()), signature(session.get_outputs())
    bound = bind_spec(ModelSpec.from_dict(zoo.ZOO[name].spec), inputs, outputs)
    assert bound.spec.input == inputs[0].name and bound.spec.output == outputs[0].name
    model = load_depth_model({"model": str(path), "spec": zoo.ZOO[name].spec}, threads=1)
    image = np.tile(np.arange(0, 240, 3, dtype=np.uint8)[None, :, None], (60, 1, 3))  # 80x60 gradient
    (prediction,) = model.predict([image])
    assert prediction.error is None and prediction.depth.shape == (60, 80)
    assert prediction.kind == ("metric_depth" if zoo.ZOO[name].spec["output_kind"] == "metric_depth" else "inverse_depth")


def test_moge2_depth_and_focal_come_from_its_point_map(tmp_path: Path) -> None:
    spec = zoo.ZOO["moge2_vits"].spec
    model = load_depth_model({"model": str(om.make_moge2_like(tmp_path / "moge.onnx")), "spec": spec}, threads=1)
    assert model.bound.extra_feeds["num_tokens"].dtype == np.int64 and model.bound.extra_feeds["num_tokens"].shape == ()
    rng = np.random.default_rng(5)
    image = cv2.resize(rng.integers(0, 200, (12, 16, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC)
    image[:20, :40] = 250  # brighter than the graph's "sky" threshold: masked, no point there
    (prediction,) = model.predict([image])
    assert prediction.error is None and prediction.kind == "metric_depth"
    canvas_w, canvas_h = prediction.inference_size
    assert (canvas_w, canvas_h) == (686, 518)  # shorter side 518, both sides x14
    # The graph's depth is 1 + grey (0-1) times its metric scale, num_tokens / 1000 = 1.8: the
    # z the point map leaves out is found again.
    expected = 1.8 * (1 + image.astype(np.float32).mean(axis=2) / 255)
    inner = np.s_[25:-2, 2:-2]
    np.testing.assert_allclose(prediction.depth[inner], expected[inner], rtol=0.01)
    assert np.isinf(prediction.depth[2:18, 2:38]).all()  # masked: infinitely far
    # The focal length, 1.2 half diagonals of the canvas, in pixels of the 160 px wide image.
    focal_canvas = om.MOGE_FOCAL * np.hypot(canvas_w, canvas_h) / 2
    assert prediction.focal_px == pytest.approx(focal_canvas * 160 / canvas_w, rel=1e-4)
    # The depth cache keeps the focal length the point map gave.
    cached = load_depth_model(
        {"model": str(model.path), "spec": spec, "cache": True, "cache_dir": str(tmp_path / "cache")}, threads=1
    )
    stored = cached.predict([image])[0]
    again = cached.lookup([image], cached.cache_dir)[0][0]
    assert again is not None and again.focal_px == stored.focal_px == prediction.focal_px
    np.testing.assert_array_equal(again.depth, prediction.depth)


def test_a_point_map_without_a_scale_is_relative_depth(tmp_path: Path) -> None:
    spec = {**zoo.ZOO["moge2_vits"].spec, "points": {"mask": "mask"}, "output_kind": "depth"}
    model = load_depth_model({"model": str(om.make_moge2_like(tmp_path / "moge.onnx")), "spec": spec}, threads=1)
    image = np.tile(np.arange(40, 200, 2, dtype=np.uint8)[None, :, None], (60, 1, 3))  # 80x60, below the "sky"
    (prediction,) = model.predict([image])
    assert prediction.error is None and prediction.kind == "inverse_depth" and model.kind == "inverse_depth"
    expected = 1 / (1 + image.astype(np.float32).mean(axis=2) / 255)  # 1 / Z, no metric scale
    np.testing.assert_allclose(prediction.depth[:, 2:-2], expected[:, 2:-2], rtol=0.01)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"extra_inputs": {}}, "exactly one image input; this graph has 2.*spec.extra_inputs"),
        ({"extra_inputs": {"tokens": 1800}}, "spec.extra_inputs names 'tokens', which is not an input"),
        ({"extra_inputs": {"num_tokens": 1800.5}}, "takes an integer"),
        ({"points": {"mask": "mask", "scale": "scale"}}, "spec.points.scale 'scale' is not an output"),
        ({"points": {"mask": "normal", "scale": "metric_scale"}}, "mask output 'normal'.*not one floating-point map"),
        ({"output": "mask"}, "not a point map"),
        ({"points": None, "output_kind": "depth"}, "several channels.*needs spec.points"),
    ],
)
def test_a_moge2_spec_that_does_not_fit_its_graph(change, message, tmp_path: Path) -> None:
    path = om.make_moge2_like(tmp_path / "moge.onnx")
    session = create_session(path, ["CPUExecutionProvider"], 1)
    spec = {**zoo.ZOO["moge2_vits"].spec, **change}
    with pytest.raises(ModelSpecError, match=message):
        bind_spec(ModelSpec.from_dict(spec), signature(session.get_inputs()), signature(session.get_outputs()))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"output_kind": "depth"}, "with a scale output is metric_depth"),
        ({"points": {"mask": "mask"}}, "without a scale output is depth"),
        ({"focal_px": 500}, "gives the focal length itself"),
        ({"size": {"policy": "pad", "size": [518, 518]}}, "padding would move it"),
        ({"points": {"depth": "points"}}, "spec.points: unknown key 'depth'"),
        ({"extra_inputs": {"num_tokens": True}}, "spec.extra_inputs.num_tokens: True is not of type 'number'"),
    ],
)
def test_malformed_point_map_specs(change, message) -> None:
    with pytest.raises(ModelSpecError, match=message):
        ModelSpec.from_dict({**zoo.ZOO["moge2_vits"].spec, **change})


@pytest.mark.parametrize("name", sorted(zoo.ZOO))
def test_zoo_specs_round_trip_unchanged(name: str) -> None:
    """A spec's to_dict feeds the depth cache key: every zoo entry's comes back as written."""
    spec = ModelSpec.from_dict(zoo.ZOO[name].spec)
    assert spec.to_dict() == zoo.ZOO[name].spec
    assert ModelSpec.from_dict(spec.to_dict()) == spec


def test_spec_dicts_keep_their_bytes() -> None:
    """The exact JSON of two rich specs (cache keys hash it): a change here invalidates caches."""
    metric = ModelSpec.from_dict(zoo.ZOO["metric3d_v2_small"].spec).to_dict()
    assert json.dumps(metric) == (
        '{"normalisation": "raw255", "output_kind": "metric_depth", "size": {"policy": "pad", "size": [1064, 616], '
        '"pad_value": [124, 116, 104]}, "input": "pixel_values", "output": "predicted_depth", "focal_px": 1000.0}'
    )
    moge = ModelSpec.from_dict(zoo.ZOO["moge2_vits"].spec | {"layout": "nchw"}).to_dict()
    assert json.dumps(moge) == (
        '{"normalisation": "none", "output_kind": "metric_depth", "size": {"policy": "multiple", "short_side": 518, '
        '"multiple": 14}, "layout": "nchw", "input": "image", "output": "points", "extra_inputs": {"num_tokens": 1800}, '
        '"points": {"mask": "mask", "scale": "metric_scale"}}'
    )


def test_depth_anything_batch_comes_from_the_graph(tmp_path: Path) -> None:
    spec = ModelSpec.from_dict(zoo.ZOO["depth_anything_v2_small"].spec)
    for batch, expected in (("batch_size", None), (1, 1)):
        path = om.make_patch14_like(tmp_path / f"{batch}.onnx", "image", "depth", [batch, 3, "h", "w"], [batch, "h", "w"])
        session = create_session(path, ["CPUExecutionProvider"], 1)
        bound = bind_spec(spec, signature(session.get_inputs()), signature(session.get_outputs()))
        assert bound.max_batch == expected


class CountingSession:
    """Wraps an ONNX Runtime session and records the batch size of every run."""

    def __init__(self, session) -> None:
        self.session = session
        self.batches: list[int] = []

    def run(self, names, feeds):
        self.batches.append(len(next(iter(feeds.values()))))
        return self.session.run(names, feeds)


@pytest.mark.parametrize(("batch", "calls"), [(1, [1, 1, 1]), ("batch_size", [3])])
def test_a_model_without_a_dynamic_batch_runs_one_image_per_call(batch, calls, tmp_path: Path) -> None:
    path = om.make_patch14_like(tmp_path / "m.onnx", "image", "depth", [batch, 3, "h", "w"], [batch, 1, "h", "w"])
    model = load_depth_model({"model": str(path), "spec": zoo.ZOO["depth_anything_v1_small"].spec, "batch_size": 4}, threads=1)
    counting = CountingSession(model.session)
    model._session = counting
    ramp = np.tile(np.arange(56, dtype=np.uint8)[None, :, None], (42, 1, 3))
    images = [ramp * (i + 1) for i in range(3)]
    predictions = model.predict(images)
    assert counting.batches == calls
    assert all(p.error is None for p in predictions)
    # Batched or not, each image gets the map it would get alone.
    np.testing.assert_allclose(predictions[2].depth, model.predict([images[2]])[0].depth, rtol=1e-5)


def test_a_mirror_of_the_zoo_and_offline_mode(server: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model_bytes = server.files["/model.onnx"]
    item = entry(server, hashlib.sha256(model_bytes).hexdigest())
    mirror = tmp_path / "mirror"
    mirror.mkdir()
    (mirror / "test_midas.onnx").write_bytes(model_bytes)
    monkeypatch.setenv("MFSGEN_OFFLINE", "1")
    with pytest.raises(zoo.DownloadError, match="downloads are off"):
        zoo.pull(item, cache_dir=tmp_path / "cache", progress=False)
    monkeypatch.delenv("MFSGEN_OFFLINE")
    monkeypatch.setenv("MFSGEN_MODEL_MIRROR", mirror.as_uri())
    path = zoo.pull(item, cache_dir=tmp_path / "cache", progress=False)
    assert path.read_bytes() == model_bytes and server.requests == []  # nothing asked of the origin
    monkeypatch.setenv("MFSGEN_OFFLINE", "1")
    assert zoo.pull(item, cache_dir=tmp_path / "cache", progress=False) == path  # cached: no download needed


def test_hugging_face_urls_follow_hf_endpoint(monkeypatch: pytest.MonkeyPatch) -> None:
    metric3d = zoo.ZOO["metric3d_v2_small"]
    monkeypatch.setenv("HF_ENDPOINT", "https://hf-mirror.example/")
    assert zoo.source_url(metric3d) == metric3d.url.replace("https://huggingface.co", "https://hf-mirror.example")
    assert zoo.source_url(zoo.ZOO["midas_v21_small"]) == zoo.ZOO["midas_v21_small"].url  # a GitHub release
