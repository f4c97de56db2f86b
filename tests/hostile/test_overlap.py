"""The input/output overlap check compares folders, not path strings (issue 31, item 11): an output
on a bind mount of an input folder, or reached through any other alias, is refused before a run
writes anything into the input."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from mfsgen.runner import safety
from tests.helpers.photos import write_photos


@pytest.fixture
def photos(tmp_path: Path) -> Path:
    folder = tmp_path / "photos"
    write_photos(folder, 2)
    return folder


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _unaliased(monkeypatch) -> None:
    """Path strings as given, absolute but unresolved: what a path-string comparison sees of an alias
    it cannot resolve (a bind mount, a case-insensitive name)."""
    monkeypatch.setattr(safety, "_real", lambda location: Path(os.path.abspath(os.path.expanduser(location))))


@pytest.mark.parametrize(
    ("out", "relation"),
    [("alias", "is"), ("alias/out", "is inside"), ("alias/deep/er/out", "is inside"), ("parent_alias", "contains")],
)
def test_folders_are_compared_by_device_and_inode(tmp_path, photos, monkeypatch, out, relation):
    (tmp_path / "alias").symlink_to(photos)
    (tmp_path / "parent_alias").symlink_to(tmp_path)
    _unaliased(monkeypatch)
    found = safety.output_problems([{"path": str(photos)}], str(tmp_path / out))
    assert len(found) == 1 and f" {relation} inputs[0].path " in found[0], found
    assert "outputs and inputs must not overlap" in found[0]


def test_a_list_files_root_and_the_list_itself_are_compared_by_identity(tmp_path, photos, monkeypatch):
    listing = tmp_path / "list.txt"
    listing.write_text("0000.jpg\n")
    (tmp_path / "alias").symlink_to(photos)
    (tmp_path / "lists").symlink_to(tmp_path)
    _unaliased(monkeypatch)
    inside_root = safety.output_problems([{"path": str(listing), "root": str(photos)}], str(tmp_path / "alias" / "out"))
    assert any(" is inside inputs[0].root " in problem for problem in inside_root), inside_root
    over_list = safety.output_problems([{"path": str(listing), "root": str(photos)}], str(tmp_path / "lists"))
    assert any(" contains inputs[0].path " in problem for problem in over_list), over_list


def test_the_home_folder_through_an_alias_is_refused(tmp_path, monkeypatch):
    home = tmp_path / "home"
    home.mkdir()
    (tmp_path / "alias").symlink_to(home)
    monkeypatch.setenv("HOME", str(home))
    _unaliased(monkeypatch)
    found = safety.output_problems([], str(tmp_path / "alias"))
    assert any("is the home folder" in problem for problem in found), found


def test_separate_folders_are_not_an_overlap(tmp_path, photos):
    (tmp_path / "alias").symlink_to(photos)
    assert safety.output_problems([{"path": str(tmp_path / "alias")}], str(tmp_path / "out")) == []
    assert safety.output_problems([{"path": str(photos)}], str(tmp_path / "photos_out")) == []


def _can_bind_mount(tmp_path: Path) -> bool:
    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return False
    (tmp_path / "probe_a").mkdir()
    (tmp_path / "probe_b").mkdir()
    probe = f"mount --bind {tmp_path / 'probe_a'} {tmp_path / 'probe_b'}"
    return (
        subprocess.run(["unshare", "--mount", "--propagation", "private", "sh", "-c", probe], capture_output=True).returncode == 0
    )


def test_an_output_on_a_bind_mount_of_the_input_writes_nothing_there(tmp_path, photos):
    """The mount lives in its own mount namespace (``unshare``): it ends with the command."""
    if not _can_bind_mount(tmp_path):
        pytest.skip("bind mounts are not permitted here (needs root and unshare)")
    mount = tmp_path / "mnt"
    mount.mkdir()
    manifest = tmp_path / "m.yaml"
    manifest.write_text(
        json.dumps(
            {
                "name": "t",
                "inputs": [{"path": str(photos)}],
                "output": {"dir": str(mount / "out")},
                "executor": {"backend": "sequential", "n_jobs": 1},
                "images": {"min_size": [64, 48], "max_long_side": 96},
                "depth": {"model": "builtin"},
            }
        )
    )
    before = _tree(photos)
    script = f'mount --bind "{photos}" "{mount}" && exec "{sys.executable}" -m mfsgen.cli run "{manifest}" --no-progress'
    result = subprocess.run(
        ["unshare", "--mount", "--propagation", "private", "sh", "-c", script], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"is inside inputs[0].path {photos}" in result.stderr and "Traceback" not in result.stderr
    assert _tree(photos) == before and not (photos / "out").exists()
