"""A folder of the output swapped for a link while a command runs is never written through: the
link checks run once, before any work, and a second process that replaced ``OUT/shards`` with a
link to another folder once shard 0 was written had shards 1-3 (and a user's file of a shard's
name, replaced) written there. Every file below the output folder (and an export's DEST) is now
created and renamed in folders opened one by one without following a link
(`mfsgen.common.atomic.open_folder`), so a swap before a file is opened is refused, and one after
it leaves the file in the folder it was opened in."""

from __future__ import annotations

import os

import pytest

from mfsgen.common.atomic import LinkedFileError, atomic_write_bytes
from mfsgen.common.storage import Storage
from mfsgen.shards.layout import OutputLayout
from mfsgen.shards.writer import ShardWriter


def _swap_for_link(folder, victim, moved):
    """What the attacker did: the folder moved away, a link to ``victim`` in its place."""
    os.rename(folder, moved)
    os.symlink(victim, folder)


def _swapped_shards(tmp_path, users_file: str):
    """An output whose shards/ was swapped for a link to a folder holding a file of the user's
    named ``users_file``: (its layout, that folder)."""
    out, victim = tmp_path / "out", tmp_path / "victim"
    (out / "shards").mkdir(parents=True)
    victim.mkdir()
    (victim / users_file).write_text("a file of the user's")
    _swap_for_link(out / "shards", victim, tmp_path / "moved")
    return OutputLayout(str(out)), victim


def test_a_folder_swapped_for_a_link_before_a_write_is_refused(tmp_path):
    layout, victim = _swapped_shards(tmp_path, "000003.tar")
    with pytest.raises(LinkedFileError, match="shards is not a folder of .* but a symbolic link"):
        layout.storage.put_bytes(layout.shard_index(3), b"index")
    with pytest.raises(LinkedFileError):
        ShardWriter(layout.shard_tar(3), layout.storage)
    assert sorted(p.name for p in victim.iterdir()) == ["000003.tar"]
    assert (victim / "000003.tar").read_text() == "a file of the user's"


def test_a_folder_swapped_for_a_link_while_a_shard_is_written_keeps_the_shard_where_it_was_opened(tmp_path):
    out, victim, moved = tmp_path / "out", tmp_path / "victim", tmp_path / "moved"
    (out / "shards").mkdir(parents=True)
    victim.mkdir()
    layout = OutputLayout(str(out))
    with ShardWriter(layout.shard_tar(0), layout.storage) as writer:
        writer.add("000000000", {"json": b"{}"})
        _swap_for_link(out / "shards", victim, moved)
    assert list(victim.iterdir()) == [] and [p.name for p in moved.iterdir()] == ["000000.tar"]


def test_an_export_destination_folder_swapped_for_a_link_is_refused(tmp_path):
    dest, victim = tmp_path / "dest", tmp_path / "victim"
    (dest / "training").mkdir(parents=True)
    victim.mkdir()
    _swap_for_link(dest / "training", victim, tmp_path / "moved")
    with pytest.raises(LinkedFileError):
        atomic_write_bytes(dest / "training" / "image_2" / "000000000_10.png", b"png", dest)
    assert list(victim.iterdir()) == []


def test_writes_outside_the_confined_folder_and_into_its_own_link_go_on(tmp_path):
    """A cache beside the output (depth.cache_dir elsewhere) is no part of it; the output folder
    itself may be a link the user made (out -> /big/disk/out)."""
    real, out = tmp_path / "big" / "out", tmp_path / "out"
    real.mkdir(parents=True)
    os.symlink(real, out)
    store = Storage().confined(out)
    store.put_bytes(str(out / "shards" / "x.json"), b"{}")
    store.put_bytes(str(tmp_path / "cache" / "ab" / "entry"), b"map")
    assert (real / "shards" / "x.json").read_bytes() == b"{}" and (tmp_path / "cache" / "ab" / "entry").exists()


def test_a_removal_through_a_folder_swapped_for_a_link_is_refused(tmp_path):
    """A shard made again removes its old files first: through a swapped link those would be
    files of the user's, of the same names, elsewhere."""
    layout, victim = _swapped_shards(tmp_path, "000003.parquet")
    with pytest.raises(LinkedFileError):
        layout.storage.remove(layout.shard_index(3))
    assert (victim / "000003.parquet").read_text() == "a file of the user's"
