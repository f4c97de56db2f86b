"""A tar header stating a negative size is a problem `mfsgen verify` names (red-team round three):
GNU base-256 size fields can be negative, and the walk from header to header stepped back by that
much, to the same header forever (verify of such a shard never ended)."""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

SECONDS = 60


def _negative_size(tar: Path, size: int) -> str:
    """Set the second member's size field of ``tar`` to ``size`` (< 0, base-256) with a valid
    checksum; returns that member's name."""
    data = bytearray(tar.read_bytes())
    first = tarfile.TarInfo.frombuf(bytes(data[:512]), "utf-8", "surrogateescape")
    start = 512 + first.size + -first.size % 512
    header = data[start : start + 512]
    header[124:136] = b"\xff" + (256**11 + size).to_bytes(11, "big")
    header[148:156] = b" " * 8
    header[148:156] = b"%06o\0 " % sum(header)
    data[start : start + 512] = header
    tar.write_bytes(bytes(data))
    return tarfile.TarInfo.frombuf(bytes(header), "utf-8", "surrogateescape").name


@pytest.mark.parametrize("size", [-512, -4096])
def test_a_member_of_negative_size_ends_the_walk_with_a_problem(out, size):
    name = _negative_size(out / "shards" / "000000.tar", size)
    environment = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    result = subprocess.run(
        [sys.executable, "-m", "mfsgen.cli", "verify", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=SECONDS,
        env=environment,
    )
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    assert f"member {name} states a negative size ({size}); members after it are not checked" in result.stdout, result.stdout


def _retyped(tar: Path, kind: bytes, link: bytes) -> str:
    """Make the second member of ``tar`` of tar type ``kind`` with link name ``link`` (a valid
    checksum, the data left in place); returns its name."""
    data = bytearray(tar.read_bytes())
    first = tarfile.TarInfo.frombuf(bytes(data[:512]), "utf-8", "surrogateescape")
    start = 512 + first.size + -first.size % 512
    header = data[start : start + 512]
    header[156:157] = kind
    header[157:257] = link.ljust(100, b"\0")
    header[148:156] = b" " * 8
    header[148:156] = b"%06o\0 " % sum(header)
    data[start : start + 512] = header
    tar.write_bytes(bytes(data))
    return tarfile.TarInfo.frombuf(bytes(header), "utf-8", "surrogateescape").name


@pytest.mark.parametrize(("kind", "link"), [(b"2", b"/etc/passwd"), (b"1", b"000000000.json"), (b"5", b"")])
def test_a_member_made_a_link_or_a_folder_is_a_problem_though_its_bytes_still_match(out, kind, link):
    """Its data is still where the index says (a reader by offset gets the right bytes), but tar
    and webdataset see a link (or a folder) and skip the member: verify said "no problems"."""
    from mfsgen.shards.verify import verify_output

    name = _retyped(out / "shards" / "000000.tar", kind, link)
    report = verify_output(out)
    found = [problem for problem in report.problems if problem.kind == "bad_tar"]
    assert not report.ok and [problem.detail.split(" (")[0] for problem in found] == [f"member {name} is no regular file"]
