"""Bad-input corpus of issue 11, listing (#6): symlink loops, folders in lists, GIFs, byte-order marks."""

from __future__ import annotations

import cv2
import numpy as np
from PIL import Image

from mfsgen.images.decode import decode_image
from mfsgen.sources.listing import list_inputs

RED = (255, 0, 0)


def _loop_and_photo(folder):
    folder.mkdir()
    cv2.imwrite(str(folder / "good.jpg"), np.zeros((40, 40, 3), np.uint8))
    (folder / "loop.jpg").symlink_to("loop.jpg")
    (folder / "dangling.jpg").symlink_to("nowhere.jpg")


def test_symlink_loop_in_a_list_is_a_failure_row(tmp_path):
    _loop_and_photo(tmp_path / "img")
    (tmp_path / "img" / "list.txt").write_text("good.jpg\nloop.jpg\n")
    good, loop = list_inputs([{"path": str(tmp_path / "img" / "list.txt")}])
    assert good.error is None and good.error_code is None
    assert loop.source == "loop.jpg" and loop.error_code == "list.symlink_loop"
    assert "symbolic link" in loop.error


def test_symlink_loop_and_dangling_link_in_a_folder_are_failure_rows(tmp_path):
    _loop_and_photo(tmp_path / "img")
    rows = {i.source: i for i in list_inputs([{"path": str(tmp_path / "img")}])}
    assert sorted(rows) == ["dangling.jpg", "good.jpg", "loop.jpg"]
    assert rows["good.jpg"].error_code is None
    assert rows["loop.jpg"].error_code == "list.symlink_loop"
    assert rows["dangling.jpg"].error_code == "list.missing"


def test_a_folder_link_that_leads_outside_is_named_by_itself_and_where_it_leads(tmp_path):
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "outside.jpg"), np.zeros((40, 40, 3), np.uint8))
    (tmp_path / "img" / "out.jpg").symlink_to(tmp_path / "outside.jpg")
    (tmp_path / "img" / "gone.jpg").symlink_to(tmp_path / "nowhere.jpg")  # a link to nothing, outside
    rows = {i.source: i for i in list_inputs([{"path": str(tmp_path / "img")}])}
    assert sorted(rows) == ["gone.jpg", "out.jpg"]
    assert (rows["gone.jpg"].error_code, rows["gone.jpg"].error) == ("list.missing", "file not found")
    assert rows["out.jpg"].error_code == "list.escapes_root"
    assert rows["out.jpg"].error == (
        f"link 'out.jpg' leads to {tmp_path / 'outside.jpg'}, outside its root {tmp_path / 'img'}"
        " (list absolute paths in a .txt to follow it)"
    )
    (tmp_path / "list.txt").write_text(f"{tmp_path / 'img' / 'out.jpg'}\n")
    [followed] = list_inputs([{"path": str(tmp_path / "list.txt")}])
    assert (followed.source, followed.error_code) == ("outside.jpg", None)


def test_list_entries_get_codes(tmp_path):
    (tmp_path / "img" / "sub").mkdir(parents=True)
    (tmp_path / "outside.jpg").write_bytes(b"x")
    listing = tmp_path / "img" / "list.txt"
    listing.write_text("sub\nmissing.jpg\n../outside.jpg\n")
    folder, missing, outside = list_inputs([{"path": str(listing)}])
    assert (folder.error_code, folder.error) == ("list.is_folder", "is a folder, not an image file")
    assert (missing.error_code, missing.error) == (
        "list.missing",
        f"file not found at {missing.root}/missing.jpg (a list's relative entries start at its root)",
    )
    assert outside.error_code == "list.escapes_root" and "escapes its root" in outside.error


def test_animated_gif_is_an_input_from_a_folder_and_a_list_alike(tmp_path):
    (tmp_path / "img").mkdir()
    frames = [Image.new("RGB", (40, 30), colour) for colour in (RED, (0, 255, 0))]
    frames[0].save(tmp_path / "img" / "anim.gif", save_all=True, append_images=frames[1:])
    (tmp_path / "img" / "list.txt").write_text("anim.gif\n")
    from_folder = list_inputs([{"path": str(tmp_path / "img")}])
    from_list = list_inputs([{"path": str(tmp_path / "img" / "list.txt")}])
    assert [i.source for i in from_folder] == [i.source for i in from_list] == ["anim.gif"]
    first_frame = decode_image((tmp_path / "img" / "anim.gif").read_bytes())
    assert first_frame.shape == (30, 40, 3) and tuple(first_frame[0, 0]) == RED


def test_csv_list_with_a_byte_order_mark(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"x")
    (tmp_path / "list.csv").write_bytes("\ufeffpath,label\na.jpg,1\n".encode())
    [image] = list_inputs([{"path": str(tmp_path / "list.csv")}])
    assert image.source == "a.jpg" and image.error is None


def test_a_name_that_is_not_utf8_is_a_failure_row_shown_escaped(tmp_path):
    import os

    folder = tmp_path / "img"
    folder.mkdir()
    cv2.imwrite(str(folder / "good.jpg"), np.zeros((40, 40, 3), np.uint8))
    with open(os.path.join(os.fsencode(folder), b"caf\xe9.jpg"), "wb") as handle:  # Latin-1, not UTF-8
        handle.write(b"x")
    (folder / "list.txt").write_bytes(b"good.jpg\nna\xefve.jpg\n")
    for source in ({"path": str(folder)}, {"path": str(folder / "list.txt")}):
        rows = list_inputs([source])
        bad = [r for r in rows if r.error_code == "list.bad_name"]
        assert len(bad) == 1 and [r.source for r in rows if r.error is None] == ["good.jpg"]
        assert bad[0].source in ("caf\\xe9.jpg", "na\\xefve.jpg") and "not valid UTF-8" in bad[0].error
        bad[0].source.encode("utf-8")  # what the index stores is UTF-8


def test_empty_paths_of_a_csv_or_parquet_list_are_failure_rows(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    cv2.imwrite(str(tmp_path / "good.jpg"), np.zeros((40, 40, 3), np.uint8))
    (tmp_path / "list.csv").write_text("path,label\ngood.jpg,a\n,b\n\n   ,c\nshort\n")
    pq.write_table(pa.table({"path": ["good.jpg", "", None]}), tmp_path / "list.parquet")
    for name, empties in (("list.csv", 2), ("list.parquet", 2)):
        rows = list_inputs([{"path": str(tmp_path / name)}])
        codes = [r.error_code for r in rows]
        assert codes.count("list.empty_path") == empties and rows[0].error is None, (name, rows)
