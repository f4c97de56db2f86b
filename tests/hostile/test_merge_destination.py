"""`mfsgen merge` only reads its parts: a MERGED folder that lies inside one is refused however it
is spelled, through a symbolic link to the part or with ``..`` (compared resolved, as a run
compares its output with its inputs), and nothing is written into the part; a part's edited json
member is one error naming the sample."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.shards import with_json_members
from tests.hostile.test_links import _raw


@pytest.fixture(scope="module")
def parts(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("merge_parts")
    for name in ("a", "b"):
        run(manifest_module.validate(_raw(root / name, root / name / "out")), progress=False)
    return root / "a" / "out", root / "b" / "out"


def _tree(folder: Path) -> list[str]:
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*"))


@pytest.mark.parametrize("spelling", ["link", "link-to-a-folder-above", "dot-dot"])
def test_a_merged_folder_inside_a_part_is_refused_however_it_is_named(parts, tmp_path, spelling):
    part, other = parts
    before = _tree(part)
    if spelling == "link":
        (tmp_path / "scratch").symlink_to(part)
        merged = tmp_path / "scratch" / "merged"
    elif spelling == "link-to-a-folder-above":
        (tmp_path / "scratch").symlink_to(part.parent)
        merged = tmp_path / "scratch" / "out" / "merged"
    else:
        merged = other / ".." / ".." / part.parent.name / "out" / "merged"
    result = CliRunner().invoke(main, ["merge", str(part), str(other), "--out", str(merged), "--no-progress"])
    assert result.exit_code == 1 and isinstance(result.exception, SystemExit | None), result.output
    assert f"{merged} lies inside {part}: a merge writes only into a new folder beside its parts" in result.stderr
    assert _tree(part) == before


def test_a_merged_folder_beside_its_parts_is_written(parts, tmp_path):
    (tmp_path / "scratch").symlink_to(tmp_path / "disk", target_is_directory=True)
    (tmp_path / "disk").mkdir()
    result = CliRunner().invoke(main, ["merge", *map(str, parts), "--out", str(tmp_path / "scratch" / "m"), "--no-progress"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "disk" / "m" / "index.parquet").is_file()


@pytest.mark.parametrize(
    "data, problem",
    [
        (b"[1, 2]", "json member does not decode \\(a JSON list, not an object\\)"),
        (b'{"key": "000000007"}', "json member is the provenance of sample '000000007'"),
    ],
)
def test_a_parts_edited_json_member_is_one_error_naming_the_sample(parts, tmp_path, data, problem):
    """Merging re-keys each json member: one that is no provenance of its sample is refused by
    name (a bare 'a JSON list, not an object'; another sample's was re-keyed, hiding whose it was)."""
    with_json_members(parts[0], tmp_path / "edited", lambda _: data)
    result = CliRunner().invoke(
        main, ["merge", str(tmp_path / "edited"), str(parts[1]), "--out", str(tmp_path / "m"), "--no-progress"]
    )
    assert result.exit_code == 1, result.output
    expected = f"{tmp_path / 'edited'}: sample 000000000's {problem}: run `mfsgen verify {tmp_path / 'edited'}`"
    assert re.search(expected, result.stderr), result.stderr
