"""Links planted where mfsgen writes (issue 31, items 1 and 2): a lock, a temporary, a run folder or
a file in OUT, a folder or a sample file in an export's DEST, a model download. None of them is
written through, truncated or counted as mfsgen's own: the user's file keeps its bytes, and a run
or an export refuses, naming the link, before writing anything."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.common.atomic import atomic_write_bytes, temporary_path
from mfsgen.depth.zoo import download
from mfsgen.loaders.export import ExportError, export
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import RunError, locked_output, run
from mfsgen.runner.safety import UnsafeOutputError
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.writer import ShardWriter
from tests.helpers.onnx_models import make_stereo_like
from tests.helpers.photos import write_photos
from tests.helpers.shards import build_output

USERS = b"export PATH=$HOME/bin:$PATH\n"


@pytest.fixture
def user_file(tmp_path: Path) -> Path:
    """A file of the user's, outside every folder mfsgen writes (a stand-in for ~/.bashrc)."""
    path = tmp_path / "home" / ".bashrc"
    path.parent.mkdir()
    path.write_bytes(USERS)
    return path


@pytest.fixture
def user_folder(tmp_path: Path) -> Path:
    """A folder of the user's holding files with the names mfsgen writes."""
    folder = tmp_path / "home" / "work"
    folder.mkdir(parents=True)
    for name in ("000000.tar", "000000.parquet", "000000_stats.json", "ab", "round1"):
        (folder / name).write_bytes(USERS)
    return folder


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _raw(tmp_path: Path, out: Path) -> dict:
    """A two-photo manifest writing ``out`` (the photos in ``tmp_path/photos``)."""
    photos = tmp_path / "photos"
    if not photos.exists():
        write_photos(photos, 2)
    return {
        "name": "t",
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(out), "samples_per_shard": 2},
        "executor": {"backend": "sequential", "n_jobs": 1},
        "images": {"min_size": [64, 48], "max_long_side": 96},
        "depth": {"model": "builtin"},
    }


def _manifest(tmp_path: Path, out: Path) -> manifest_module.ResolvedManifest:
    return manifest_module.validate(_raw(tmp_path, out))


# --- item 1: the lock and the temporaries ---------------------------------------------------------


@pytest.mark.parametrize("kind", ["symlink", "hard link", "dangling symlink", "folder", "fifo"])
def test_a_lock_that_is_not_a_file_of_its_own_is_refused_and_never_truncated(tmp_path, user_file, kind):
    out = tmp_path / "out"
    out.mkdir()
    lock = out / ".lock"
    if kind == "symlink":
        lock.symlink_to(user_file)
    elif kind == "hard link":
        os.link(user_file, lock)
    elif kind == "dangling symlink":
        lock.symlink_to(tmp_path / "home" / "created_by_mfsgen")
    elif kind == "folder":
        lock.mkdir()
    else:
        os.mkfifo(lock)  # opening it for writing must neither block nor succeed
    refused = r"the output's lock .*\.lock (is a symbolic link|has 2 hard links|is a folder|is not a regular file)"
    with pytest.raises(RunError, match=refused), locked_output(OutputLayout(str(out))):
        pass
    assert user_file.read_bytes() == USERS
    assert not (tmp_path / "home" / "created_by_mfsgen").exists()


def test_run_refuses_a_linked_lock_with_one_error_line(tmp_path, user_file):
    manifest = tmp_path / "m.yaml"
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").symlink_to(user_file)
    manifest.write_text(json.dumps(_raw(tmp_path, out)))  # JSON is YAML
    result = CliRunner().invoke(main, ["run", str(manifest), "--no-progress"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "mfsgen: error: the output's lock" in result.output and "is a symbolic link" in result.output
    assert user_file.read_bytes() == USERS
    assert sorted(p.name for p in out.iterdir()) == [".lock"]


def test_a_plain_lock_is_kept_and_not_truncated(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / ".lock").write_bytes(b"left by an earlier run")
    with locked_output(OutputLayout(str(out))):
        pass
    assert (out / ".lock").read_bytes() == b"left by an earlier run"


def test_atomic_writes_replace_a_planted_temporary_link_instead_of_writing_through_it(tmp_path, user_file):
    target = tmp_path / "out" / "index.parquet"
    target.parent.mkdir()
    temporary_path(target).symlink_to(user_file)
    (tmp_path / "out" / "summary.json").symlink_to(user_file)  # a link at the final name
    atomic_write_bytes(target, b"new")
    atomic_write_bytes(tmp_path / "out" / "summary.json", b"{}")
    assert user_file.read_bytes() == USERS
    assert target.read_bytes() == b"new" and not temporary_path(target).exists()
    assert not (tmp_path / "out" / "summary.json").is_symlink()


def test_the_shard_writer_never_writes_through_a_planted_temporary(tmp_path, user_file):
    tar = tmp_path / "shards" / "000000.tar"
    tar.parent.mkdir()
    temporary_path(tar).symlink_to(user_file)
    with ShardWriter(tar) as writer:
        writer.add("000000000", {"left.png": b"x"})
    assert user_file.read_bytes() == USERS and tar.stat().st_size > 0


@pytest.mark.parametrize("kind", ["symlink", "hard link"])
def test_a_link_planted_where_a_download_goes_is_replaced_never_written_through(tmp_path, user_file, kind):
    destination = tmp_path / "models" / "model.onnx"
    destination.parent.mkdir()
    destination.symlink_to(user_file) if kind == "symlink" else os.link(user_file, destination)
    mirror = tmp_path / "mirror" / "model.onnx"
    mirror.parent.mkdir()
    mirror.write_bytes(b"onnx bytes")
    # pooch writes a new temporary file beside it and renames it into place
    download(mirror.as_uri(), destination, sha256=hashlib.sha256(b"onnx bytes").hexdigest(), progress=False)
    assert user_file.read_bytes() == USERS and not destination.is_symlink() and destination.read_bytes() == b"onnx bytes"


# --- item 2: links inside OUT ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "planted",
    [
        "shards",
        "depth_cache",
        "curate",
        "depth_pass",
        "inpaint_cache",
        "depth_cache/ab",
        "curate/round1",
        "depth_pass/000000",
        "shards/000000.tar",
        "shards/000000_stats.json",
        "README.md",
        "index.parquet",
    ],
)
def test_a_run_refuses_a_link_where_it_writes(tmp_path, user_folder, planted):
    out = tmp_path / "out"
    link = out / planted
    link.parent.mkdir(parents=True)
    source = user_folder / Path(planted).name if (user_folder / Path(planted).name).exists() else user_folder
    link.symlink_to(source)
    before = _tree(tmp_path / "home")
    with pytest.raises(RunError, match=f"symbolic links where mfsgen writes: {planted} -> "):
        run(_manifest(tmp_path, out), progress=False)
    assert _tree(tmp_path / "home") == before
    assert not (out / "run.json").exists()


def test_validate_reports_a_link_where_a_run_writes(tmp_path, user_folder):
    out = tmp_path / "out"
    out.mkdir()
    (out / "shards").symlink_to(user_folder)
    manifest = tmp_path / "m.yaml"
    manifest.write_text(json.dumps(_raw(tmp_path, out)))
    result = CliRunner().invoke(main, ["validate", str(manifest)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"output.dir: {out} holds symbolic links where mfsgen writes: shards -> {user_folder}" in result.output


def test_a_dangling_link_in_a_run_folder_is_refused_and_nothing_is_created_through_it(tmp_path):
    out = tmp_path / "out"
    (out / "shards").mkdir(parents=True)
    (out / "shards" / "000000_stats.json").symlink_to(tmp_path / "elsewhere" / "x.json")
    for overwrite in (False, True):
        with pytest.raises(RunError, match="shards/000000_stats.json -> "):
            run(_manifest(tmp_path, out), overwrite=overwrite, progress=False)
    assert not (tmp_path / "elsewhere").exists()


def test_a_link_anywhere_below_a_run_folder_is_found(tmp_path, user_folder):
    out = tmp_path / "out"
    deep = out / "depth_cache" / "ab" / "cd" / "ef"
    deep.mkdir(parents=True)
    (deep / "x.exr").symlink_to(user_folder / "ab")
    with pytest.raises(RunError, match="depth_cache/ab/cd/ef/x.exr"):
        run(_manifest(tmp_path, out), progress=False)


def test_hard_links_at_the_names_a_run_writes_are_replaced_never_written_through(tmp_path, user_file):
    out = tmp_path / "out"
    (out / "shards").mkdir(parents=True)
    names = ("index.parquet", "summary.json", "shards/000000.tar", "shards/000000_stats.json")
    for name in names:
        os.link(user_file, out / name)
    with pytest.raises(RunError, match="holds no mfsgen run .* index.parquet, summary.json, shards/000000.tar"):
        run(_manifest(tmp_path, out), progress=False)  # in a folder without a run: not replaced either
    for name in names:
        (out / name).unlink()
    assert run(_manifest(tmp_path, out), progress=False)["ok"] == 2
    for name in names:  # in a folder holding a run, as its files
        (out / name).unlink()
        os.link(user_file, out / name)
    assert run(_manifest(tmp_path, out), progress=False)["ok"] == 2
    assert user_file.read_bytes() == USERS and user_file.stat().st_nlink == 1
    os.link(out / "shards" / "000000.tar", tmp_path / "home" / "my_copy.tar")  # the user keeps a shard
    kept = (tmp_path / "home" / "my_copy.tar").read_bytes()
    run(_manifest(tmp_path, out), overwrite=True, progress=False)
    assert (tmp_path / "home" / "my_copy.tar").read_bytes() == kept


def test_links_elsewhere_in_out_and_out_itself_through_a_link_are_the_users_business(tmp_path, user_file):
    real = tmp_path / "real_out"
    real.mkdir()
    (tmp_path / "out").symlink_to(real)  # the user's own choice of path
    (real / "notes.txt").symlink_to(user_file)  # nothing mfsgen writes
    with locked_output(OutputLayout(str(tmp_path / "out"))):
        pass
    assert user_file.read_bytes() == USERS


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished two-photo run, copied by each test that plants links in it."""
    folder = tmp_path_factory.mktemp("finished")
    assert run(_manifest(folder, folder / "out"), progress=False)["ok"] == 2
    return folder / "out"


@pytest.mark.parametrize("planted", [".lock", "curate", "curate/round1", "shards/000000.parquet"])
def test_curate_refuses_links_where_it_writes(tmp_path, finished, user_folder, planted):
    out = Path(shutil.copytree(finished, tmp_path / "out"))
    target = user_folder / "000000.parquet" if planted.endswith(".parquet") else user_folder
    if planted == ".lock":
        target = user_folder / "000000_stats.json"
    (out / planted).parent.mkdir(parents=True, exist_ok=True)
    (out / planted).unlink(missing_ok=True)
    (out / planted).symlink_to(target)
    before = _tree(tmp_path / "home")
    model = make_stereo_like(tmp_path / "stereo.onnx")
    result = CliRunner().invoke(main, ["curate", str(out), "--model", str(model), "--rounds", "1", "--max", "0"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f"{planted} -> {target}" in result.output or f"{planted} is a symbolic link" in result.output, result.output
    assert _tree(tmp_path / "home") == before


# --- item 2: links inside an export's DEST ---------------------------------------------------------


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_output(tmp_path_factory.mktemp("links") / "out", n=3)


def test_export_resume_refuses_a_folder_link_inside_dest(built, tmp_path, user_folder):
    dest = tmp_path / "dest"
    export(built.root, dest, "kitti", progress=False)
    folder = dest / "training" / "disp_occ_0"
    for path in folder.iterdir():
        path.unlink()
    folder.rmdir()
    folder.symlink_to(user_folder)
    before = _tree(user_folder)
    with pytest.raises(ExportError, match="training/disp_occ_0 -> "):
        export(built.root, dest, "kitti", progress=False)
    assert _tree(user_folder) == before


@pytest.mark.parametrize("fmt", ["kitti", "sceneflow", "middlebury"])
def test_export_never_counts_a_file_link_as_a_finished_sample(built, tmp_path, user_file, fmt):
    dest = tmp_path / "dest"
    export(built.root, dest, fmt, progress=False)
    sample = sorted(p for p in dest.rglob("*.png") if "000000001" in p.as_posix())[0]
    sample.unlink()
    sample.symlink_to(user_file)
    with pytest.raises(ExportError, match="symbolic links where mfsgen writes: .*000000001"):
        export(built.root, dest, fmt, progress=False)
    assert user_file.read_bytes() == USERS


def test_export_refuses_a_linked_record(built, tmp_path, user_file):
    dest = tmp_path / "dest"
    export(built.root, dest, "kitti", progress=False)
    (dest / "mfsgen_export.json").unlink()
    (dest / "mfsgen_export.json").symlink_to(user_file)
    result = CliRunner().invoke(main, ["export", str(built.root), str(dest), "--format", "kitti", "--no-progress"])
    assert result.exit_code != 0 and "Traceback" not in result.output
    assert "mfsgen_export.json -> " in result.output
    assert user_file.read_bytes() == USERS


def test_a_folder_at_a_file_name_a_run_writes_is_refused_never_emptied(tmp_path):
    out = tmp_path / "out"
    manifest = tmp_path / "m.yaml"
    manifest.write_text(json.dumps(_raw(tmp_path, out)))  # JSON is YAML
    assert CliRunner().invoke(main, ["run", str(manifest), "--no-progress"]).exit_code == 0
    folder = out / "shards" / "000000_stats.json"  # a resume removes a shard's earlier marker first
    folder.unlink()
    folder.mkdir()
    (folder / "notes.txt").write_bytes(USERS)
    result = CliRunner().invoke(main, ["run", str(manifest), "--no-progress"])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert f"{folder} is a folder, not a file: mfsgen deletes only the file it wrote there" in result.stderr
    assert (folder / "notes.txt").read_bytes() == USERS


def test_a_depth_cache_inside_out_through_a_link_is_refused_before_any_image(tmp_path):
    """Every image failed as depth.unexpected (a LinkedFileError traceback each): the run writes
    into its output folder through no link, so it says so once, first."""
    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "cachelink").symlink_to(elsewhere)
    raw = _raw(tmp_path, out)
    raw["depth"] |= {"cache": True, "cache_dir": str(out / "cachelink")}
    with pytest.raises(
        UnsafeOutputError, match=f"the depth cache {out / 'cachelink'} lies in the output folder through the symbolic link"
    ):
        run(manifest_module.validate(raw), progress=False)
    assert not list(elsewhere.iterdir())
