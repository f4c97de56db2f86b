"""Precomputed depth maps with hostile ``.npy``/``.npz``/``.pfm`` headers (issue 31, item 9's attack on the
other reader of ``.npy`` files): a failure row saying what is wrong, nothing allocated that the
file cannot back, and the run goes on."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from numpy.lib import format as npy_format

from mfsgen.common import npy
from mfsgen.depth.precomputed import read_depth_file
from mfsgen.runner import manifest as manifest_module
from mfsgen.runner.run import run
from tests.helpers.manifests import folder_run
from tests.helpers.photos import write_photos


def _header(shape: tuple[int, ...], descr: str = "<f4") -> bytes:
    buffer = io.BytesIO()
    npy_format.write_array_header_1_0(buffer, {"descr": descr, "fortran_order": False, "shape": shape})
    return buffer.getvalue()


def _npz(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(f"{name}.npy", data)
    return path


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("huge.npy", _header((90000, 90000)) + b"\0" * 64, "declares 90000x90000 pixels, above the 268435456"),
        ("short.npy", _header((400, 640)) + b"\0" * 64, "truncated: the header declares (400, 640) float32 (1024000 bytes)"),
        ("complex.npy", _header((4, 4), "<c8") + b"\0" * 128, "a map is real-valued, got complex complex64"),
        ("strings.npy", _header((4, 4), "<U2") + b"\0" * 128, "expected a 2-D real-valued array, got <U2"),
    ],
)
def test_npy_depth_headers_are_checked_before_anything_is_allocated(tmp_path, name, content, message):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_depth_file(tmp_path / name)


def test_npz_members_are_checked_too(tmp_path):
    huge = _npz(tmp_path / "huge.npz", {"depth": _header((1, 90000, 90000)) + b"\0" * 64})
    with pytest.raises(ValueError, match="declares 90000x90000 pixels"):
        read_depth_file(huge)
    several = _npz(tmp_path / "several.npz", {"x": _header((2, 2)) + b"\0" * 16, "y": _header((2, 2)) + b"\0" * 16})
    with pytest.raises(ValueError, match=r"holds arrays \['x', 'y'\]"):
        read_depth_file(several)
    (tmp_path / "broken.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="broken.npz is not an .npz archive"):
        read_depth_file(tmp_path / "broken.npz")
    buffer = io.BytesIO()
    np.savez_compressed(buffer, disparity=np.full((3, 5), 7, np.float64), other=np.zeros(2))
    (tmp_path / "good.npz").write_bytes(buffer.getvalue())
    np.testing.assert_array_equal(read_depth_file(tmp_path / "good.npz"), np.full((3, 5), 7, np.float32))


@pytest.mark.parametrize(("save", "damage"), [(np.savez, "Bad CRC-32"), (np.savez_compressed, "decompressing data")])
def test_a_damaged_npz_is_unreadable_not_an_unexpected_error(tmp_path, save, damage):
    """A bad CRC or deflate stream raised zipfile.BadZipFile or zlib.error: a traceback in
    `validate`, an unexpected step error in a run instead of depth.unreadable."""
    save(tmp_path / "map.npz", depth=np.random.default_rng(0).random((64, 64), np.float32))
    data = bytearray((tmp_path / "map.npz").read_bytes())
    data[60 if save is np.savez_compressed else 1000] ^= 0xFF  # inside the member's data
    (tmp_path / "map.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"map.npz is a damaged .npz archive: .*{damage}"):
        read_depth_file(tmp_path / "map.npz")


@pytest.mark.parametrize(
    ("damage", "message"),
    [("encrypted", "password required"), ("method", "compression method is not supported"), ("lzma", "")],
)
def test_a_npz_flagged_encrypted_or_of_an_unknown_method_is_damaged(tmp_path, damage, message):
    """A flag or method field flipped in the central directory raised RuntimeError or
    NotImplementedError (an encrypted member, method 99), a damaged LZMA member lzma.LZMAError."""
    array = io.BytesIO()
    np.save(array, np.random.default_rng(0).random((64, 64), np.float32))
    with zipfile.ZipFile(tmp_path / "map.npz", "w", zipfile.ZIP_LZMA if damage == "lzma" else zipfile.ZIP_STORED) as archive:
        archive.writestr("depth.npy", array.getvalue())
    data = bytearray((tmp_path / "map.npz").read_bytes())
    entry = data.index(b"PK\x01\x02")  # the member's central directory entry
    if damage == "encrypted":
        data[entry + 8] |= 1  # general purpose flag bit 0
    elif damage == "method":
        data[entry + 10] = 99  # compression method
    else:
        data[200] ^= 0xFF  # inside the LZMA stream
    (tmp_path / "map.npz").write_bytes(bytes(data))
    with pytest.raises(ValueError, match=f"map.npz is a damaged .npz archive: .*{message}"):
        read_depth_file(tmp_path / "map.npz")


@pytest.mark.parametrize(
    ("header", "size", "message"),
    [
        (b"Pf\n90000 90000\n-1\n", 64, "declares 90000x90000 pixels, above the 268435456"),
        (b"Pf\n640 400\n-1\n", 64, "PFM is truncated: the header declares 640x400 (1024014 bytes), the file holds 64"),
    ],
)
def test_pfm_depth_headers_are_checked_before_anything_is_allocated(tmp_path, header, size, message):
    with (tmp_path / "map.pfm").open("wb") as handle:
        handle.write(header)
        handle.truncate(size)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_depth_file(tmp_path / "map.pfm")


def test_a_sparse_pfm_is_read_no_further_than_its_header_says(tmp_path, monkeypatch):
    """A 128x80 header in front of a file grown sparse to 1.5 GB was read whole."""
    values = np.arange(80 * 128, dtype="<f4").reshape(80, 128)
    with (tmp_path / "map.pfm").open("wb") as handle:
        handle.write(b"Pf\n128 80\n-1\n" + values[::-1].tobytes())
        handle.truncate(3 * 2**29)
    read = []
    real_open = npy.open_regular

    def counting_open(path):
        handle = real_open(path)
        original = handle.read
        handle.read = lambda n=-1: read.append(n) or original(n)  # type: ignore[method-assign]
        return handle

    monkeypatch.setattr(npy, "open_regular", counting_open)
    np.testing.assert_array_equal(read_depth_file(tmp_path / "map.pfm"), values)
    assert read and all(0 <= n <= 4096 + values.nbytes for n in read)


def test_in_a_run_each_becomes_a_failure_row_and_the_run_goes_on(tmp_path):
    photos = tmp_path / "photos"
    write_photos(photos, 3)
    maps = tmp_path / "maps"
    maps.mkdir()
    np.save(maps / "photo_00.npy", np.full((400, 640), 30.0, np.float32))
    (maps / "photo_01.npy").write_bytes(_header((90000, 90000)) + b"\0" * 64)
    (maps / "photo_02.npy").write_bytes(_header((400, 640), "<c16") + b"\0" * 64)
    precomputed = {"pattern": str(maps / "{stem}.npy"), "kind": "disparity"}
    raw = folder_run(
        photos,
        tmp_path / "out",
        4,
        images={"min_size": [64, 48], "max_long_side": 96},
        depth={"model": "precomputed", "precomputed": precomputed},
    )
    assert run(manifest_module.validate(raw), progress=False)["ok"] == 1
    rows = {Path(r["source"]).stem: r for r in pq.read_table(tmp_path / "out" / "index.parquet").to_pylist()}
    assert rows["photo_00"]["status"] == "ok"
    assert rows["photo_01"]["error_code"] == "depth.unreadable" and "declares 90000x90000 pixels" in rows["photo_01"]["error"]
    assert rows["photo_02"]["error_code"] == "depth.unreadable" and "complex complex128" in rows["photo_02"]["error"]
