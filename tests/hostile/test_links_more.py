"""Links and non-files where the other commands write (issue 31, items 1, 2 and 9, round two):
`mfsgen eval --out` and its error maps, the `stats` and `preview` figures, a hard link planted
in an export's DEST, the model cache, a shared depth cache, and a FIFO where mfsgen reads a
file. Nothing is written through a link, nothing foreign counts as mfsgen's, and nothing blocks:
each gets one clear error line."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.codecs import encode_pfm
from mfsgen.common.confined import NotAFileError
from mfsgen.depth.zoo import list_models
from mfsgen.loaders.export import export
from mfsgen.loaders.reader import open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import RunError, run
from tests.evaluation.benchmark_folders import write_kitti
from tests.helpers.onnx_models import make_stereo_like
from tests.helpers.shards import build_output
from tests.hostile.test_links import USERS, _manifest, _raw, _tree

# a reader that blocked on a FIFO would never return: the CLI runs in a child with this limit
SECONDS = 120


@pytest.fixture
def user_folder(tmp_path: Path) -> Path:
    """A folder of the user's holding files with the names mfsgen writes there."""
    folder = tmp_path / "home" / "work"
    folder.mkdir(parents=True)
    for name in ("000001_10.png", "kitti2015_metrics.csv", "stats.png"):
        (folder / name).write_bytes(USERS)
    return folder


@pytest.fixture(scope="module")
def kitti(tmp_path_factory) -> tuple[Path, Path]:
    """A two-image KITTI 2015 folder and a folder of predictions for it."""
    base = tmp_path_factory.mktemp("kitti")
    truths = write_kitti(base / "kitti", 2015, [1, 3])
    (base / "pred").mkdir()
    for name, (truth, _) in truths.items():
        (base / "pred" / f"{name}.pfm").write_bytes(encode_pfm(np.nan_to_num(truth).astype(np.float32) + 1))
    return base / "kitti", base / "pred"


def _eval(kitti: tuple[Path, Path], out: Path, *extra: str):
    root, pred = kitti
    args = ["eval", "--benchmark", "kitti2015", "--root", str(root), "--pred", str(pred), "--split", "all", "--no-progress"]
    return CliRunner().invoke(main, [*args, "--out", str(out), *extra])


@pytest.mark.parametrize("planted", ["error_maps", "kitti2015_metrics.csv", "error_maps/000001_10.png"])
def test_eval_refuses_links_where_it_writes(tmp_path, kitti, user_folder, planted):
    out = tmp_path / "out"
    (out / "error_maps").mkdir(parents=True)
    target = user_folder if planted == "error_maps" else user_folder / Path(planted).name
    if planted == "error_maps":
        (out / "error_maps").rmdir()
    (out / planted).symlink_to(target)
    before = _tree(user_folder)
    result = _eval(kitti, out, "--error-maps")
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f"{out / planted} is a symbolic link (-> {target})" in result.output
    assert _tree(user_folder) == before
    assert not (out / "kitti2015_metrics.json").exists()  # refused before anything is written


def test_eval_refuses_a_folder_or_fifo_at_a_report_name(tmp_path, kitti):
    out = tmp_path / "out"
    (out / "kitti2015_metrics.csv").mkdir(parents=True)
    os.mkfifo(out / "kitti2015_metrics.json")
    result = _eval(kitti, out)
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "kitti2015_metrics.csv is a folder: mfsgen eval --out writes it as a file of its own" in result.output
    (out / "kitti2015_metrics.csv").rmdir()
    result = _eval(kitti, out)
    assert result.exit_code == 1 and "kitti2015_metrics.json is a FIFO (named pipe)" in result.output


def test_eval_writes_through_a_linked_out_folder_the_user_named(tmp_path, kitti):
    """The folder the user names may be reached through a link (a scratch disk): only what lies
    below it must not be one."""
    (tmp_path / "disk").mkdir()
    (tmp_path / "out").symlink_to(tmp_path / "disk")
    assert _eval(kitti, tmp_path / "out", "--error-maps").exit_code == 0
    names = ["error_maps", "kitti2015_metrics.csv", "kitti2015_metrics.json"]
    assert sorted(p.name for p in (tmp_path / "disk").iterdir()) == names


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("finished")
    assert run(_manifest(folder, folder / "out"), progress=False)["ok"] == 2
    return folder / "out"


@pytest.mark.parametrize("command", ["stats", "preview"])
@pytest.mark.parametrize("planted", ["symlink", "fifo"])
def test_stats_and_preview_refuse_a_linked_or_fifo_figure_before_reading(tmp_path, finished, user_folder, command, planted):
    figure = tmp_path / "figure.png"
    if planted == "symlink":
        figure.symlink_to(user_folder / "stats.png")
    else:
        os.mkfifo(figure)  # a folder there is click's refusal (exit 2)
    extra = ["--no-progress"] if command == "stats" else []
    result = CliRunner().invoke(main, [command, str(finished), "-o", str(figure), *extra])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f"mfsgen {command} --output" in result.output
    assert "is a symbolic link" in result.output if planted == "symlink" else "is a FIFO (named pipe)" in result.output
    assert (user_folder / "stats.png").read_bytes() == USERS


def test_stats_refuses_a_link_at_its_default_figure_in_the_output(tmp_path, finished, user_folder):
    out = tmp_path / "out"
    shutil.copytree(finished, out, symlinks=True)
    (out / "stats.png").symlink_to(user_folder / "stats.png")
    result = CliRunner().invoke(main, ["stats", str(out), "--no-progress"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert "is a symbolic link" in result.output and "mfsgen stats writes stats.png" in result.output
    assert (out / "stats.png").is_symlink() and (user_folder / "stats.png").read_bytes() == USERS


# --- an export's DEST: a hard link is not a finished sample ----------------------------------------


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("built") / "out", n=3)


@pytest.mark.parametrize("fmt", ["kitti", "sceneflow"])
def test_export_resume_never_counts_a_planted_hard_link_as_a_finished_sample(built, tmp_path, fmt):
    dest = tmp_path / "dest"
    export(built.root, dest, fmt, progress=False)
    made = {p: p.read_bytes() for p in dest.rglob("*.png") if "000000001" in p.name and "right" not in p.as_posix()}
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"the user's own file, not a sample")
    planted = sorted(made)[0]
    planted.unlink()
    os.link(secret, planted)  # same file system: a hard link, which no symlink check sees
    again = export(built.root, dest, fmt, progress=False)
    assert again["written"] == 1 and again["skipped"] == 2
    assert planted.read_bytes() == made[planted] and not planted.samefile(secret)
    assert secret.read_bytes() == b"the user's own file, not a sample"


def test_export_resume_rewrites_a_fifo_at_a_sample_file(built, tmp_path):
    dest = tmp_path / "dest"
    export(built.root, dest, "kitti", progress=False)
    sample = dest / "training/image_2/000000001_10.png"
    made = sample.read_bytes()
    sample.unlink()
    os.mkfifo(sample)  # resuming must neither hash it (blocking) nor count it
    assert export(built.root, dest, "kitti", progress=False)["written"] == 1
    assert sample.read_bytes() == made


# --- a FIFO where mfsgen reads a file --------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    environment = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    return subprocess.run(
        [sys.executable, "-m", "mfsgen.cli", *args], capture_output=True, text=True, timeout=SECONDS, env=environment
    )


@pytest.mark.parametrize(
    ("planted", "command"),
    [("index.parquet", "verify"), ("index.parquet", "stats"), ("shards/000000.tar", "preview"), ("shards/000000.tar", "export")],
)
def test_a_fifo_where_mfsgen_reads_a_file_is_named_not_waited_on(tmp_path, finished, planted, command):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    (out / planted).unlink()
    os.mkfifo(out / planted)
    args = {
        "verify": ["verify", str(out), "--no-progress"],
        "stats": ["stats", str(out), "-o", str(tmp_path / "s.png"), "--no-progress"],
        "preview": ["preview", str(out), "-o", str(tmp_path / "p.png")],
        "export": ["export", str(out), str(tmp_path / "dest"), "--format", "kitti", "--no-progress"],
    }[command]
    result = _cli(*args)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert f"{out / planted} is a FIFO (named pipe), not a file" in result.stderr


@pytest.mark.parametrize("planted", ["manifest.resolved.yaml", "shards/wids.json", "summary.json"])
def test_verify_reports_a_fifo_at_a_name_mfsgen_writes(tmp_path, finished, planted):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    (out / planted).unlink()
    os.mkfifo(out / planted)
    result = _cli("verify", str(out), "--no-progress")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert f"{planted} is a FIFO (named pipe), not the file mfsgen writes there" in result.stdout


def test_verify_reports_a_file_at_shards_in_one_line(tmp_path, finished):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    shutil.rmtree(out / "shards")
    (out / "shards").write_text("not a folder")
    result = _cli("verify", str(out), "--no-progress")
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert "shards is a file, not the folder mfsgen writes there" in result.stdout


@pytest.mark.parametrize("name", ["summary.json", "index.parquet", "README.md", "shards/wids.json"])
def test_a_folder_at_a_record_a_run_writes_last_is_refused_before_any_shard(tmp_path, finished, name):
    """A run made every shard again, then stopped at the name with a bare 'Is a directory'."""
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    for marker in (out / "shards").glob("*_stats.json"):
        marker.unlink()  # every shard to make again
    (out / name).unlink()
    (out / name).mkdir()
    with pytest.raises(RunError, match=f"{out / name} is a folder: mfsgen writes it as a file of its own; remove it"):
        run(_manifest(finished.parent, out), progress=False)  # the finished run's manifest: it resumes
    assert not list((out / "shards").glob("*_stats.json"))


def test_verify_reports_a_fifo_at_a_name_curate_writes(tmp_path, finished):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    (out / "curate" / "round5").mkdir(parents=True)
    os.mkfifo(out / "curate" / "round5" / "bound.json")
    result = _cli("verify", str(out), "--no-progress")
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert "curate/round5/bound.json is a FIFO (named pipe), not the file mfsgen curate writes there" in result.stdout


# --- the model cache and a depth cache shared by runs ----------------------------------------------


@pytest.mark.parametrize("planted", ["models", "models/{name}.onnx", "models/{name}.onnx.sha256", "fifo"])
def test_models_pull_refuses_links_and_fifos_in_the_cache_before_downloading(tmp_path, user_folder, planted):
    name = list_models()[0].name
    cache = tmp_path / "cache"
    (cache / "models").mkdir(parents=True)
    if planted == "fifo":
        os.mkfifo(cache / "models" / f"{name}.onnx")  # hashing it would block
    else:
        link = cache / planted.format(name=name)
        if planted == "models":
            (cache / "models").rmdir()
        link.symlink_to(user_folder if planted == "models" else user_folder / "stats.png")
    before = _tree(user_folder)
    result = CliRunner().invoke(main, ["models", "pull", name, "--cache-dir", str(cache)])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert "is a FIFO (named pipe)" in result.output if planted == "fifo" else "is a symbolic link" in result.output
    assert _tree(user_folder) == before


def test_a_run_refuses_a_link_inside_a_shared_depth_cache(tmp_path, user_folder):
    cache = tmp_path / "shared_cache"
    cache.mkdir()
    (cache / "ab").symlink_to(user_folder)
    raw = _raw(tmp_path, tmp_path / "out")
    raw["depth"] |= {"cache": True, "cache_dir": str(cache)}
    before = _tree(user_folder)
    with pytest.raises(RunError, match=r"the depth cache: .* holds symbolic links where mfsgen writes: ab -> "):
        run(manifest_module.validate(raw), progress=False)
    assert _tree(user_folder) == before


def test_a_shared_depth_cache_under_a_file_is_refused_before_any_image(tmp_path):
    """validate passed it; the run made every image's depth and failed each as depth.unexpected
    (NotADirectoryError) where it wrote the map."""
    (tmp_path / "notes.txt").write_text("x")
    raw = _raw(tmp_path, tmp_path / "out")
    raw["depth"] |= {"cache": True, "cache_dir": str(tmp_path / "notes.txt" / "cache")}
    says = f"the depth cache {tmp_path / 'notes.txt' / 'cache'}: {tmp_path / 'notes.txt'} is a file, not a folder"
    with pytest.raises(RunError, match=re.escape(says)):
        run(manifest_module.validate(raw), progress=False)
    assert not (tmp_path / "out").exists()
    (tmp_path / "m.yaml").write_text(json.dumps(raw))
    result = CliRunner().invoke(main, ["validate", str(tmp_path / "m.yaml")])
    assert result.exit_code == 1 and f"depth.cache_dir: {says}: name a folder the run can write" in result.output


def test_a_read_only_shared_depth_cache_that_holds_every_map_is_read(tmp_path, monkeypatch):
    """A cache other runs filled, this user may not write: a run whose maps are all in it writes
    nothing there, and ran (bf7f55f); it was refused as 'a folder this user may not write'. One
    that must be made below a folder this user may not write is refused still."""
    raw = _raw(tmp_path, tmp_path / "first")
    raw["depth"] |= {"cache": True, "cache_dir": str(tmp_path / "shared")}
    run(manifest_module.validate(raw), progress=False)
    before = _tree(tmp_path / "shared")
    real_access = os.access

    def read_only(path, mode, *args, **kwargs):  # the tests run as root, whom os.access lets write anything
        return not mode & os.W_OK and real_access(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", read_only)
    raw["output"]["dir"] = str(tmp_path / "second")
    assert run(manifest_module.validate(raw), progress=False)["failed"] == 0
    assert _tree(tmp_path / "shared") == before
    raw["depth"]["cache_dir"], raw["output"]["dir"] = str(tmp_path / "shared" / "new"), str(tmp_path / "third")
    with pytest.raises(RunError, match=re.escape(f"{tmp_path / 'shared'} is a folder this user may not write")):
        run(manifest_module.validate(raw), progress=False)


@pytest.mark.parametrize("kind", ["socket", "device"])
def test_a_socket_or_device_where_mfsgen_reads_the_index_is_named(tmp_path, finished, kind):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    (out / "index.parquet").unlink()
    if kind == "socket":
        listener = socket.socket(socket.AF_UNIX)
        listener.bind(str(out / "index.parquet"))
        listener.close()
    else:
        (out / "index.parquet").symlink_to("/dev/zero")  # read to the end, it never ends
    with pytest.raises(NotAFileError, match="index.parquet is a (socket|character device), not a file"):
        open_dataset(out)


def test_curate_names_a_fifo_at_the_resolved_manifest(tmp_path, finished):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    (out / "manifest.resolved.yaml").unlink()
    os.mkfifo(out / "manifest.resolved.yaml")
    model = make_stereo_like(tmp_path / "stereo.onnx")
    result = _cli("curate", str(out), "--model", str(model), "--rounds", "1", "--max", "0")
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert "manifest.resolved.yaml is a FIFO (named pipe), not a file" in result.stderr


@pytest.mark.parametrize("kind", ["symlink", "fifo"])
def test_verify_does_not_read_a_linked_or_fifo_tar_as_the_shard(tmp_path, finished, kind):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    tar = out / "shards" / "000000.tar"
    if kind == "symlink":
        shutil.move(tar, tmp_path / "elsewhere.tar")  # the very bytes: only the link is wrong
        tar.symlink_to(tmp_path / "elsewhere.tar")
    else:
        tar.unlink()
        os.mkfifo(tar)
    result = _cli("verify", str(out), "--no-progress")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    what = "a symbolic link" if kind == "symlink" else "a FIFO (named pipe)"
    assert f"its tar shards/000000.tar is {what}" in result.stdout, result.stdout


def test_eval_names_a_fifo_among_the_predictions(tmp_path, kitti):
    base = Path(shutil.copytree(kitti[0].parent, tmp_path / "base"))
    (base / "pred" / "000001_10.pfm").unlink()
    (base / "pred" / "000001_10").mkdir()  # the Middlebury layout: <name>/disp0*.pfm
    os.mkfifo(base / "pred" / "000001_10" / "disp0.pfm")
    args = ["--root", str(base / "kitti"), "--pred", str(base / "pred"), "--split", "all", "--no-progress"]
    result = _cli("eval", "--benchmark", "kitti2015", *args)
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert "000001_10/disp0.pfm is a FIFO (named pipe), not a file" in result.stderr


@pytest.mark.parametrize("planted", ["kitti2015_metrics.json", "error_maps"])
def test_eval_refuses_a_dangling_relative_link_and_creates_nothing_where_it_leads(tmp_path, kitti, planted):
    out = tmp_path / "out"
    out.mkdir()
    (out / planted).symlink_to("../created_by_mfsgen")  # relative, leading nowhere yet
    result = _eval(kitti, out, "--error-maps")
    assert result.exit_code == 1 and f"{out / planted} is a symbolic link (-> ../created_by_mfsgen)" in result.output
    assert not (tmp_path / "created_by_mfsgen").exists()
