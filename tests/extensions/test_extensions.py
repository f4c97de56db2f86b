"""docs/ARCHITECTURE.md, "What a change touches": an optional member with its own sample field and
a synthesis method, added from a module outside mfsgen/ (my_extensions.py), run and read back."""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np
import pytest
import yaml

from mfsgen.common.failures import SampleError
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from mfsgen.shards import members
from mfsgen.shards.members import decode_member
from mfsgen.shards.read import MemberReader
from mfsgen.shards.verify import verify_output
from mfsgen.synthesis.methods import get_method
from tests.helpers.photos import write_photos

REPO = Path(__file__).resolve().parents[2]
SHIFT = "tests.extensions.my_extensions:SHIFT"


@pytest.fixture(scope="module", autouse=True)
def my_extensions():
    """The user's module, imported for this module's tests only: its member is registered in this
    process while they run, and the rest of the suite's runs never see it."""
    import importlib

    module_name = "tests.extensions.my_extensions"
    saved = list(members._REGISTERED)
    sys.modules.pop(module_name, None)
    yield importlib.import_module(module_name)
    sys.modules.pop(module_name, None)
    members._REGISTERED[:] = saved


def _manifest(tmp_path: Path, steps: list) -> Path:
    write_photos(tmp_path / "photos", 3)
    pipeline = tmp_path / "pipeline.yaml"
    pipeline.write_text(yaml.safe_dump({"description": "a user's own", "steps": steps}))
    manifest = tmp_path / "m.yaml"
    raw = {
        "name": "ext",
        "pipeline": str(pipeline),
        "inputs": [{"path": str(tmp_path / "photos")}],
        "output": {"dir": str(tmp_path / "out"), "samples_per_shard": 2},
        "images": {"min_size": [96, 64], "max_long_side": 128},
        "allow_import": ["tests.extensions"],  # its steps and methods are code: the user allows them
    }
    manifest.write_text(yaml.safe_dump(raw))
    return manifest


def test_a_users_member_with_its_own_sample_field_is_written_verified_and_read(tmp_path):
    steps = [
        "images",
        {"tests.extensions.my_extensions:EdgeStep": {"threshold": 6.0}},
        "depth",
        {"synthesis": {"max_disparity": [2.0, 8.0]}},
        {"encode": {"optional_members": ["edges.png"]}},
    ]
    command = [sys.executable, "-m", "mfsgen.cli", "run", str(_manifest(tmp_path, steps)), "--no-progress", "--n-jobs", "2"]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    dataset = open_dataset(tmp_path / "out")  # this process imported my_extensions: it knows edges.png
    assert len(dataset) == 3 and dataset.fields[-1] == "edges.png"
    for sample in dataset:
        rows, columns = np.gradient(sample["left"].mean(axis=2))
        np.testing.assert_array_equal(sample["edges"], np.hypot(rows, columns) > 6.0)
        assert sample["edges"].any() and sample["provenance"]["edges"] == {"threshold": 6.0}
    report = verify_output(tmp_path / "out")
    assert report.ok and report.members == 3 * 6, [str(p) for p in report.problems]
    # a process that did not import the module is told so: an output never imports code
    read = [sys.executable, "-c", f"from mfsgen.loaders.reader import open_dataset; open_dataset({str(tmp_path / 'out')!r})"]
    refused = subprocess.run(read, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert refused.returncode != 0 and "members edges, which no module of this process registered" in refused.stderr
    # from the command line: the user names the module (`mfsgen --import`), as a manifest's allow_import does
    cli = [sys.executable, "-m", "mfsgen.cli"]
    environment = {**os.environ, "PYTHONPATH": str(REPO)}
    unknown = subprocess.run([*cli, "verify", str(tmp_path / "out")], capture_output=True, text=True, env=environment)
    assert unknown.returncode == 1 and "(a command: `mfsgen --import MODULE verify ...`)" in unknown.stderr
    imported = [*cli, "--import", "tests.extensions.my_extensions"]
    verified = subprocess.run([*imported, "verify", str(tmp_path / "out")], capture_output=True, text=True, env=environment)
    assert verified.returncode == 0 and "18 members" in verified.stdout, verified.stderr
    wrong = subprocess.run([*cli, "--import", "no_such_module", "verify", "x"], capture_output=True, text=True, env=environment)
    assert wrong.returncode == 2 and "--import 'no_such_module' cannot be imported: ModuleNotFoundError" in wrong.stderr


def test_a_users_synthesis_method_runs_in_a_run_and_online(tmp_path):
    torch_loader = pytest.importorskip("mfsgen.loaders.torch")
    from mfsgen.loaders.augment import AugmentSettings

    manifest = _manifest(tmp_path, ["images", {"synthesis": {"method": SHIFT, "shift": [3.0, 5.0]}}, "encode"])
    assert run(manifest_module.load(manifest), progress=False)["ok"] == 3
    stored = open_dataset(tmp_path / "out")
    assert set(stored.index["method"].to_pylist()) == {SHIFT}
    online = torch_loader.MfsDataset(stored, online=True, augment=AugmentSettings(crop=None, normalise=False), flip_probability=0)
    for i, sample in enumerate(stored):
        shifts = set()
        for epoch in range(3):
            online.set_epoch(epoch)
            disparity = online[i]["disparity"].numpy()
            assert disparity.shape == sample["disparity"].shape and np.ptp(disparity) == 0 and 3.0 <= disparity[0, 0] <= 5.0
            shifts.add(float(disparity[0, 0]))
        assert len(shifts) == 3  # a fresh draw each epoch, by the method's own rule
        assert sample["provenance"]["settings"] == {"method": SHIFT, "shift": [3.0, 5.0], "depth_kind": "inverse_depth"}
    assert json.dumps(sample["provenance"]["images"]) and "depth" not in sample["provenance"]


def test_online_loading_never_imports_a_method_an_output_names(my_extensions):
    with pytest.raises(ValueError, match="import no_such_module first"):
        get_method("no_such_module:METHOD", load=False)
    assert get_method(SHIFT, load=False) is my_extensions.SHIFT  # imported by this module


def test_online_loading_never_calls_an_imported_modules_getattr(monkeypatch):
    lazy = type(sys)("lazy_methods")  # as scipy's __init__: a name it lacks imports a submodule
    asked: list[str] = []
    lazy.__getattr__ = asked.append  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "lazy_methods", lazy)
    with pytest.raises(ValueError, match="synthesis method 'lazy_methods:stats' is not a mfsgen.synthesis.methods.Method"):
        get_method("lazy_methods:stats", load=False)
    assert asked == []


def test_the_needs_and_gives_check_covers_extension_fields(tmp_path):
    asked = _manifest(tmp_path, ["images", "depth", "synthesis", {"encode": {"optional_members": ["edges.png"]}}])
    with pytest.raises(ValueError, match="encode: needs edge_map, which no step before it gives"):
        manifest_module.load(asked)
    unused = _manifest(tmp_path, ["images", "tests.extensions.my_extensions:EdgeStep", "depth", "synthesis", "encode"])
    with pytest.raises(ValueError, match="edges: gives edge_map, which no later step uses"):
        manifest_module.load(unused)


def _features_member(field: str, **bound: int) -> members.Member:
    def encode(value: np.ndarray, options: members.EncodeOptions) -> bytes:
        buffer = io.BytesIO()
        np.save(buffer, value)
        return buffer.getvalue()

    return members.Member(
        field, field.split(".")[0], field.split(".")[0], encode, lambda data: np.load(io.BytesIO(data)),
        "(H, W, 8) float32 features", "left", "linear", produce=lambda views: views.fields["features"], **bound,
    )  # fmt: skip


def test_a_users_member_above_16_bytes_a_pixel_declares_its_bound_and_is_read(tmp_path):
    """An (H, W, 8) float32 member of one's own (32 bytes a pixel) was refused by every reader, as
    a row stating more than 16 bytes a pixel: it declares its own bound now, and one that does not
    is refused when encoded, at any size (a small test run found nothing), not after the run."""
    declared = members.register_member(_features_member("features.npy", bytes_per_pixel=33))
    members.register_member(_features_member("features16.npy"))

    def encoded(height: int, width: int, field: str) -> tuple[np.ndarray, dict[str, bytes]]:
        features = np.random.default_rng(0).random((height, width, 8), np.float32)
        image, disparity, covered = (
            np.zeros((height, width, 3), np.uint8),
            np.ones((height, width), np.float32),
            np.ones((height, width), bool),
        )
        return features, members.encode_sample(image, image, disparity, covered, {}, optional={field: features})

    with pytest.raises(SampleError, match=r"features16.npy encodes to 98432 bytes, more than 16 bytes a pixel \(53248 here\)"):
        encoded(48, 64, "features16.npy")
    image, disparity, covered = np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32), np.ones((48, 64), bool)
    with pytest.raises(
        SampleError, match=r"member json encodes to \d+ bytes, more than the 1048576 .* settings or fields too large"
    ):
        members.encode_sample(image, image, disparity, covered, {"note": "x" * (1 << 20)})  # its size is no pixel's
    height, width = 256, 320  # 32 bytes a pixel exceed 16 and the 1 MiB readers allow for headers
    features, written = encoded(height, width, declared.field)
    (tmp_path / "shards").mkdir()
    with tarfile.open(tmp_path / "shards" / "000000.tar", "w", format=tarfile.USTAR_FORMAT) as tar:
        info = tarfile.TarInfo("000000000.features.npy")
        info.size = len(data := written[declared.field])
        tar.addfile(info, io.BytesIO(data))
    row = {"key": "000000000", "tar": "shards/000000.tar", "height": height, "width": width}
    row |= {"features_offset": tarfile.BLOCKSIZE, "features_size": len(data), "features_sha256": hashlib.sha256(data).hexdigest()}
    with MemberReader(str(tmp_path)) as reader:
        np.testing.assert_array_equal(decode_member(declared.field, reader.read_member(row, declared.field)), features)
