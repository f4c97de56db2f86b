"""Several output folders read as one (open_dataset, MfsDataset, MfsIterableDataset with a list
or a glob) and `mfsgen merge`: keys unique, the same samples either way, the merged folder passes
`mfsgen verify`, the parts are never modified and nothing is written outside MERGED."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from mfsgen.cli import main
from mfsgen.loaders.reader import FOLDER, FOLDER_KEY, open_dataset
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.errors import RunError
from mfsgen.runner.merge import MergeError, merge
from mfsgen.runner.run import run
from mfsgen.shards.card import write_merged_card
from mfsgen.shards.verify import verify_output
from tests.helpers.photos import write_photos


def part(folder: Path, count: int, start_seed: int, broken: bool = False) -> Path:
    """A real run of `count` small photos (and a file that is no image, failing, with `broken`)."""
    photos = folder / "photos"
    write_photos(photos, count, start_seed=start_seed)
    if broken:
        (photos / "zz_broken.jpg").write_bytes(b"not an image")
    raw = {
        "name": folder.name,
        "inputs": [{"path": str(photos)}],
        "output": {"dir": str(folder / "out"), "samples_per_shard": 2},
        "executor": {"backend": "sequential"},
    }
    run(manifest_module.validate(raw, assignments=["images.min_size=[64, 48]"]), progress=False)
    return folder / "out"


def snapshot(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    root = tmp_path_factory.mktemp("parts")
    return [part(root / "a", 3, 0), part(root / "b", 2, 10, broken=True)]


def test_a_list_or_a_glob_reads_the_folders_as_one_with_unique_keys(parts):
    first, second = (open_dataset(folder) for folder in parts)
    joined = open_dataset(parts)
    assert len(joined) == len(first) + len(second) == 5
    keys = [joined.key(i) for i in range(len(joined))]
    assert len(set(keys)) == len(keys)
    # the second folder's inputs come after the first's three (its failed input counts too)
    assert [joined.input_index(i) for i in range(len(joined))] == [0, 1, 2, 3, 4]
    assert joined.index[FOLDER].to_pylist() == [str(parts[0])] * 3 + [str(parts[1])] * 2
    assert joined.index[FOLDER_KEY].to_pylist() == [first.key(i) for i in range(3)] + [second.key(i) for i in range(2)]
    for i, (own, j) in enumerate([(first, 0), (first, 1), (first, 2), (second, 0), (second, 1)]):
        sample, original = joined[i], own[j]
        assert sample["key"] == keys[i] and sample["provenance"]["key"] == original["key"]
        np.testing.assert_array_equal(sample["disparity"], original["disparity"])
        np.testing.assert_array_equal(sample["right"], original["right"])
    assert len(joined.shards()) == len(first.shards()) + len(second.shards())  # same tar names, two folders
    iterated = list(joined)  # sequential reading switches tars between the folders
    assert [s["key"] for s in iterated] == keys
    globbed = open_dataset(str(parts[0].parent.parent / "*" / "out"))
    assert [globbed.key(i) for i in range(len(globbed))] == keys
    assert len(open_dataset(parts, status=None)) == 6  # the failed input too


def test_torch_datasets_read_several_folders(parts):
    torch_module = pytest.importorskip("mfsgen.loaders.torch")
    from mfsgen.loaders.augment import AugmentSettings

    augment = AugmentSettings(crop=(32, 48))
    mapped = torch_module.MfsDataset(parts, augment=augment)
    assert len(mapped) == 5 and len({mapped[i]["key"] for i in range(5)}) == 5
    iterable = torch_module.MfsIterableDataset(parts, augment=augment, rank=0, world_size=1)
    assert sorted(item["key"] for item in iterable) == sorted(mapped[i]["key"] for i in range(5))


def test_bad_lists_of_folders_are_refused(parts, tmp_path):
    with pytest.raises(ValueError, match="named more than once"):
        open_dataset([parts[0], parts[0]])
    (tmp_path / "alias").symlink_to(parts[0])  # mfsgen merge A ALIAS merged every sample twice
    for alias in (tmp_path / "alias", Path(parts[0]).parent / ".." / Path(parts[0]).parent.name / Path(parts[0]).name):
        with pytest.raises(ValueError, match=f"{parts[0]} and {alias}: one folder named more than once"):
            open_dataset([parts[0], alias])
    with pytest.raises(ValueError, match="matches no output folder"):
        open_dataset(str(tmp_path / "nothing-*"))
    with pytest.raises(FileNotFoundError, match="not an mfsgen output folder"):
        open_dataset([parts[0], tmp_path])


def test_merge_joins_the_parts_as_open_dataset_reads_them_and_passes_verify(parts, tmp_path):
    before = [snapshot(folder.parent) for folder in parts]
    merged = tmp_path / "merged"
    summary = merge(parts, merged)
    assert summary["samples"] == 6 and summary["parts"] == 2
    assert [snapshot(folder.parent) for folder in parts] == before  # the parts are only read
    report = verify_output(merged)
    assert report.ok, [str(problem) for problem in report.problems]
    joined, result = open_dataset(parts), open_dataset(merged)
    assert [result.key(i) for i in range(len(result))] == [joined.key(i) for i in range(len(joined))]
    for i in range(len(result)):
        mine, theirs = result[i], joined[i]
        assert mine["provenance"]["key"] == mine["key"]  # the json records its new key
        for name in ("left", "right", "disparity", "covered"):
            np.testing.assert_array_equal(mine[name], theirs[name])
    failed = open_dataset(merged, status="failed")
    assert len(failed) == 1 and failed.row(0)["error_code"] == "decode.not_an_image"


def test_a_merged_folder_has_a_card_and_a_wids_index_of_its_own_tars(parts, tmp_path):
    """The stock readers (wids, `load_dataset(MERGED)`) read a merged folder as a run's; a part's
    non-commercial card makes the merged card non-commercial."""
    import yaml

    copies = [shutil.copytree(folder, tmp_path / f"part{i}" / "out") for i, folder in enumerate(parts)]
    card = copies[1] / "README.md"
    card.write_text(card.read_text().replace("- mfsgen\n", "- mfsgen\n- non-commercial\n", 1))
    merged = tmp_path / "merged"
    merge(copies, merged)
    ok = [row["tar"] for row in open_dataset(merged).index.select(["tar"]).to_pylist()]
    counts = {tar: ok.count(tar) for tar in sorted(set(ok))}
    wids = json.loads((merged / "shards" / "wids.json").read_text())
    assert {f"shards/{entry['url']}": entry["nsamples"] for entry in wids["shardlist"]} == counts
    front = yaml.safe_load((merged / "README.md").read_text().split("---\n")[1])
    assert front["configs"][0]["data_files"][0]["path"] in ("shards/*.tar", sorted(counts))
    assert "non-commercial" in front["tags"] and "Non-commercial" in (merged / "README.md").read_text()
    assert all(str(copy) in (merged / "README.md").read_text() for copy in copies)
    assert verify_output(merged).ok


@pytest.mark.parametrize(
    ("edit", "tagged"),
    [("crlf", True), ("bom", True), ("blank-line", True), ("cp1252", True), ("no-front-matter", False),
     ("bad-yaml", False), ("tags-a-number", False), ("tags-a-text", False)],
)  # fmt: skip
def test_a_part_s_edited_card_merges(parts, tmp_path, edit, tagged):
    """A part's card checked out with CRLF line ends, saved with a byte-order mark or in cp1252, or
    edited into one without front matter, with broken YAML or tags that are no list, stopped the
    merge (`not enough values to unpack`, UnicodeDecodeError, TypeError) or lost its tag."""
    copies = [shutil.copytree(folder, tmp_path / f"part{i}" / "out") for i, folder in enumerate(parts)]
    card = copies[0] / "README.md"
    text = card.read_text().replace("- mfsgen\n", "- mfsgen\n- non-commercial\n", 1)
    edited = {
        "crlf": text.replace("\n", "\r\n").encode(),
        "bom": b"\xef\xbb\xbf" + text.encode(),
        "blank-line": b"\n" + text.encode(),
        "cp1252": (text + "caf\u00e9\n").encode("cp1252", errors="replace"),
        "no-front-matter": b"# my notes on this run\n",
        "bad-yaml": b"---\ntags: [unclosed\n---\n# notes\n",
        "tags-a-number": b"---\ntags: 3\n---\n# notes\n",
        "tags-a-text": b"---\ntags: not non-commercial\n---\n# notes\n",
    }[edit]
    card.write_bytes(edited)
    merged = tmp_path / "merged"
    merge(copies, merged)
    assert ("Non-commercial" in (merged / "README.md").read_text()) == tagged
    assert verify_output(merged).ok


def test_a_part_s_renamed_non_commercial_recipe_makes_the_merged_card_so(parts, tmp_path):
    """A recipe input renamed by its manifest (`recipe: kitti_raw_left, name: photos`): the rows
    name the dataset, not the recipe; the part's resolved manifest says which it is."""
    copies = [shutil.copytree(folder, tmp_path / f"part{i}" / "out") for i, folder in enumerate(parts)]
    resolved = copies[1] / "manifest.resolved.yaml"
    manifest = yaml.safe_load(resolved.read_text())
    manifest["inputs"][0] |= {"recipe": "kitti_raw_left", "name": "photos"}
    resolved.write_text(yaml.safe_dump(manifest))
    (copies[1] / "README.md").write_text("# the card, rewritten by hand\n")
    merge(copies, tmp_path / "merged")
    assert "The source images of `photos` are licensed **CC BY-NC-SA 3.0**" in (tmp_path / "merged" / "README.md").read_text()


def test_a_merged_card_is_non_commercial_where_its_rows_models_are(tmp_path):
    """The parts' cards may be edited or lost: the rows' models and source collections say it too."""
    (tmp_path / "shards").mkdir()
    (tmp_path / "shards" / "000000.tar").write_bytes(b"")
    row = {"status": "ok", "tar": "shards/000000.tar", "dataset": "photos", "model_sha256": None}
    write_merged_card(str(tmp_path), [row | {"model": "depth_anything_v2_large"}], ["a"], [])
    assert "The depth model `depth_anything_v2_large` is licensed **CC-BY-NC-4.0**" in (tmp_path / "README.md").read_text()
    write_merged_card(str(tmp_path), [row | {"model": "builtin", "dataset": "kitti_raw_left"}], ["a"], [])
    assert "The source images of `kitti_raw_left` are licensed **CC BY-NC-SA 3.0**" in (tmp_path / "README.md").read_text()
    write_merged_card(str(tmp_path), [row | {"model": "builtin"}], ["a"], [])
    assert "Non-commercial" not in (tmp_path / "README.md").read_text()


def test_merge_cli_refuses_a_used_folder_and_one_inside_a_part(parts, tmp_path):
    merged = tmp_path / "m"
    done = CliRunner().invoke(main, ["merge", *map(str, parts), "--out", str(merged), "--no-progress"])
    assert done.exit_code == 0, done.output
    assert "merged 2 outputs, 6 samples" in done.output
    assert CliRunner().invoke(main, ["verify", str(merged), "--no-progress"]).exit_code == 0
    again = CliRunner().invoke(main, ["merge", *map(str, parts), "--out", str(merged)])
    assert again.exit_code == 1 and "is not empty" in again.output
    with pytest.raises(MergeError, match="lies inside"):
        merge(parts, parts[0] / "merged")
    with pytest.raises(MergeError, match="at least two"):
        merge([parts[0]], tmp_path / "one")


def test_merge_never_writes_where_an_index_row_points(parts, tmp_path):
    """A part whose index names a depth-cache path outside the folder is refused, nothing written there."""
    import pyarrow as pa

    from mfsgen.shards.index import read_table, write_table

    forged = tmp_path / "forged"
    shutil.copytree(parts[0].parent, forged)
    for records in [forged / "out" / "index.parquet", *(forged / "out" / "shards").glob("*.parquet")]:  # they agree
        table = read_table(records)
        column = pa.array(["../../escaped.exr"] * len(table), pa.string())
        write_table(table.set_column(table.schema.get_field_index("depth_cache"), "depth_cache", column), str(records))
    with pytest.raises(MergeError, match="row 000000000: depth_cache .../../escaped.exr. is not an entry of the output"):
        merge([forged / "out", parts[1]], tmp_path / "deep" / "er" / "merged")
    assert not (tmp_path / "escaped.exr").exists() and not (tmp_path / "deep").exists()  # refused before writing


@pytest.mark.parametrize("stats", [{"ok": 3}, {"fingerprint": ["x"], "inputs_sha256": "y"}])
def test_merge_refuses_shard_stats_that_name_no_run_in_one_line(parts, tmp_path, stats):
    """Stats without their run's fingerprint (hand-edited, or not mfsgen's): a MergeError naming
    the folder, before anything is written (was a KeyError traceback)."""
    edited = tmp_path / "edited"
    shutil.copytree(parts[0].parent, edited)
    (edited / "out" / "shards" / "000000_stats.json").write_text(json.dumps(stats))
    with pytest.raises(MergeError, match="has a shard without its stats .or stats naming no run.: run `mfsgen verify"):
        merge([edited / "out", parts[1]], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()


def test_merge_refuses_a_part_whose_shard_records_disagree(parts, tmp_path):
    """A part that fails verify (its stats' range of 5 inputs for a shard of 2 rows) was merged,
    exit 0, and the merged folder failed verify too."""
    edited = tmp_path / "edited"
    shutil.copytree(parts[0].parent, edited)
    path = edited / "out" / "shards" / "000000_stats.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"range": [0, 5]}))
    with pytest.raises(MergeError, match="shard 0: its parquet does not hold one row per input of the range its stats record"):
        merge([edited / "out", parts[1]], tmp_path / "merged")
    assert not (tmp_path / "merged").exists()


def test_merging_again_into_a_merge_cut_short_writes_what_an_uninterrupted_merge_writes(parts, tmp_path):
    """A kill leaves MERGED with shards, the temporary of the shard it was writing and no index
    (planted here: the files a kill between two writes leaves); the same merge again removes them
    and writes the bytes of a merge never cut short. A kill while run.json, written first, was being
    written leaves only its temporary."""
    whole = tmp_path / "whole"
    merge(parts, whole)
    cut = tmp_path / "cut"
    shutil.copytree(whole, cut)
    (cut / "index.parquet").unlink()
    (cut / "summary.json").unlink()
    (cut / "README.md").unlink()  # a merge cut short before its index has no card either
    (cut / "shards" / "wids.json").unlink()
    (cut / "shards" / ".000002.tar.tmp-999999").write_bytes(b"half a tar")
    merge(parts, cut)
    assert same_merge(cut, whole)
    first = tmp_path / "first"
    first.mkdir()
    (first / ".run.json.tmp-999999").write_bytes(b"{")
    merge(parts, first)
    assert same_merge(first, whole)


def same_merge(merged: Path, other: Path) -> bool:
    """Whether two merges of the same parts wrote the same bytes, but for the folder's name in its
    card and wids index."""
    named = ("README.md", "shards/wids.json")
    unnamed = [{k: v for k, v in snapshot(folder).items() if k not in named} for folder in (merged, other)]
    texts = [[(folder / name).read_text() for name in named] for folder in (merged, other)]
    return unnamed[0] == unnamed[1] and texts[0] == [text.replace(other.name, merged.name) for text in texts[1]]


def test_a_merge_cut_short_of_other_parts_or_with_other_files_is_refused(parts, tmp_path):
    cut = tmp_path / "cut"
    merge(parts, cut)
    (cut / "index.parquet").unlink()
    with pytest.raises(MergeError, match="is not empty"):
        merge(list(reversed(parts)), cut)  # other parts (their order too): another fingerprint
    (cut / "notes.txt").write_text("mine")
    with pytest.raises(MergeError, match=r"holds files no merge writes \(notes.txt\)"):
        merge(parts, cut)
    assert (cut / "notes.txt").read_text() == "mine"


def test_a_second_merge_into_a_folder_being_merged_is_refused(parts, tmp_path):
    """Merging again empties a merge cut short: a second merge into the folder while the first
    writes it would empty that one's files, so it takes the output's lock first."""
    import fcntl
    import os

    merged = tmp_path / "m"
    merged.mkdir()
    descriptor = os.open(merged / ".lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running merge holds it
        with pytest.raises(RunError, match="another mfsgen run, curate or merge is writing"):
            merge(parts, merged)
    finally:
        os.close(descriptor)
    merge(parts, merged)
    assert verify_output(merged).ok
