"""Nothing of the user's is ever at risk (issue 23): an output folder that overlaps an input, `/`,
home or the current folder is refused before anything is written; `--overwrite` deletes only what
a run writes; a run removes the temporaries of attempts killed mid-shard."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner import safety
from mfsgen.runner.run import RunError, run
from mfsgen.shards.layout import OutputLayout, is_written
from tests.helpers.photos import write_photos


def _manifest(inputs, out, **sections):
    raw = {
        "name": "t",
        "seed": 1,
        "inputs": inputs,
        "output": {"dir": str(out), "samples_per_shard": 2},
        "executor": {"backend": "sequential", "n_jobs": 1},
        "images": {"min_size": [64, 48], "max_long_side": 96},
        "depth": {"model": "builtin"},
    }
    return manifest_module.validate(raw | sections)


def _tree(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("where", ["same", "output_inside", "input_inside", "through_a_link"])
def test_an_output_overlapping_an_input_is_refused_before_anything_is_written(tmp_path, where):
    photos = tmp_path / "photos"
    write_photos(photos, 2)
    (tmp_path / "link").symlink_to(photos)
    out = {
        "same": photos,
        "output_inside": photos / "out",
        "input_inside": tmp_path,
        "through_a_link": tmp_path / "link",
    }[where]
    before = _tree(tmp_path)
    for overwrite in (False, True):
        with pytest.raises(RunError, match="outputs and inputs must not overlap"):
            run(_manifest([{"path": str(photos)}], out), overwrite=overwrite, progress=False)
    assert _tree(tmp_path) == before and not (photos / "out").exists()


def test_the_issue_case_overwrite_into_the_input_folder_keeps_every_photo(tmp_path, monkeypatch):
    """`inputs: [{path: inout}]`, `output: {dir: inout}`, run twice with --overwrite."""
    monkeypatch.chdir(tmp_path)
    write_photos(tmp_path / "inout", 2)
    before = _tree(tmp_path / "inout")
    path = tmp_path / "m.yaml"
    path.write_text(json.dumps({"name": "t", "inputs": [{"path": "inout"}], "output": {"dir": "inout"}}))
    for _ in range(2):
        result = CliRunner().invoke(main, ["run", str(path), "--overwrite", "--no-progress"])
        assert result.exit_code == 1 and "Traceback" not in result.output
        assert "inputs[0].path" in result.stderr and "must not overlap" in result.stderr
    assert _tree(tmp_path / "inout") == before
    validated = CliRunner().invoke(main, ["validate", str(path)])
    assert validated.exit_code == 1 and "output.dir: output folder" in validated.stderr


def test_a_list_files_root_counts_as_an_input(tmp_path):
    photos = tmp_path / "photos"
    write_photos(photos, 1)
    listing = tmp_path / "lists" / "images.txt"
    listing.parent.mkdir()
    listing.write_text("photo_00.jpg\n")
    manifest = _manifest([{"path": str(listing), "root": str(photos)}], photos)
    found = safety.output_problems(manifest.inputs, str(photos))
    assert len(found) == 1 and "inputs[0].root" in found[0]
    # an output beside the list (below the list's folder, not the images' root) is fine
    assert safety.output_problems(manifest.inputs, str(tmp_path / "lists" / "out")) == []
    assert safety.output_problems(manifest.inputs, str(tmp_path / "lists")) != []  # contains the list


@pytest.mark.parametrize("name", ["root", "home", "cwd", "above_cwd"])
def test_root_home_and_the_current_folder_are_refused(tmp_path, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    photos = tmp_path / "elsewhere"
    write_photos(photos, 1)
    out = {"root": Path("/"), "home": Path.home(), "cwd": Path("."), "above_cwd": Path("..")}[name]
    manifest = _manifest([{"path": str(photos)}], out)
    from mfsgen.runner import run as run_module

    def no_writing(layout):  # a regression must fail here, not write into / or home
        raise AssertionError(f"the run went on to lock (write into) {layout.root}")

    monkeypatch.setattr(run_module, "locked_output", no_writing)
    with pytest.raises(RunError, match="a run writes there and --overwrite deletes there"):
        run(manifest, overwrite=True, progress=False)
    assert not (tmp_path / "work" / "run.json").exists() and not (tmp_path / "run.json").exists()


def test_overwrite_removes_only_what_a_run_wrote(tmp_path):
    photos = tmp_path / "photos"
    write_photos(photos, 3)
    out = tmp_path / "out"
    manifest = _manifest([{"path": str(photos)}], out)
    run(manifest, progress=False)
    written = set(_tree(out))
    assert written and all(is_written(name) for name in written), sorted(n for n in written if not is_written(n))
    mine = {"notes.txt": b"mine", "shards/keep.tar": b"mine too", "shards/000000.tar.bak": b"a backup", "sub/x.jpg": b"x"}
    for name, data in mine.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.jpg").write_bytes(b"precious")
    (out / "shards" / "linked").symlink_to(outside)  # a link to a folder: never followed
    assert sorted(safety.clear_output(OutputLayout(str(out)))) == sorted([*mine, "shards/linked"])
    assert _tree(out) == {**mine, ".lock": b""}  # the lock stays: a run holds it while clearing
    assert (out / "shards" / "linked").is_symlink()
    assert (outside / "precious.jpg").read_bytes() == b"precious"
    assert not (out / "depth_cache").exists()
    (out / "shards" / "linked").unlink()  # a run refuses links where it writes (tests/hostile/test_links.py)
    assert run(manifest, progress=False)["ok"] == 3
    summary = run(manifest, overwrite=True, progress=False)  # the CLI's --overwrite: the same
    assert summary["ok"] == 3 and summary["shards_processed"] == 2
    assert all((out / name).read_bytes() == data for name, data in mine.items())


def test_temporaries_of_killed_attempts_are_removed_before_the_run_ends(tmp_path, monkeypatch):
    """A worker killed mid-shard leaves shards/.NNNNNN.tar.tmp-<its pid>; its retry writes under
    another pid. Simulated in-process: the first shard's attempt leaves one, as a killed one does."""
    from mfsgen.runner import run as run_module
    from mfsgen.shards.verify import verify_output

    photos = tmp_path / "photos"
    write_photos(photos, 4)
    out = tmp_path / "out"
    real = run_module.process_shard

    def killed_first(context, shard, *args, **kwargs):
        if shard == 0:
            (out / "shards" / f".{shard:06d}.tar.tmp-{os.getpid() + 100000}").write_bytes(b"half a shard")
        return real(context, shard, *args, **kwargs)

    monkeypatch.setattr(run_module, "process_shard", killed_first)
    run(_manifest([{"path": str(photos)}], out), progress=False)
    assert [p.name for p in (out / "shards").iterdir() if ".tmp-" in p.name] == []
    report = verify_output(out)
    assert report.ok, [str(p) for p in report.problems]


def test_a_rerun_removes_the_depth_cache_temporary_of_a_killed_run(tmp_path):
    """A run killed while writing a map to its own depth cache (OUT/depth_cache/ab/) leaves the
    map's temporary; the rerun, under the output's lock, removes it and keeps the maps."""
    photos = tmp_path / "photos"
    write_photos(photos, 2)
    out = tmp_path / "out"
    manifest = _manifest([{"path": str(photos)}], out, depth={"model": "builtin", "cache": True})
    run(manifest, progress=False)
    maps = sorted((out / "depth_cache").glob("*/*.exr"))
    assert maps
    partial = maps[0].with_name(f".{maps[0].name}.tmp-{os.getpid() + 100000}")  # as a killed writer leaves it
    partial.write_bytes(maps[0].read_bytes()[:10])
    run(manifest, progress=False)
    assert sorted((out / "depth_cache").rglob("*")) == sorted({*maps, *(m.parent for m in maps)})
