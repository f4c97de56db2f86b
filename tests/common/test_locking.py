"""The exclusive lock of an output folder and of an export's DEST."""

from __future__ import annotations

import errno
import fcntl
import os

import pytest

from mfsgen.common.locking import lock_exclusively


def test_a_free_lock_is_taken_and_a_held_one_raises(tmp_path):
    first, second = (os.open(tmp_path / "lock", os.O_RDWR | os.O_CREAT) for _ in range(2))
    try:
        assert lock_exclusively(first) is None
        with pytest.raises(BlockingIOError):
            lock_exclusively(second)  # flock locks are per open file: as another process's
    finally:
        os.close(first)
        os.close(second)


@pytest.mark.parametrize("code", [errno.EBADF, errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP], ids=errno.errorcode.get)
def test_a_file_system_without_locks_gives_its_reason(tmp_path, monkeypatch, code):
    def unlockable(descriptor, operation):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(fcntl, "flock", unlockable)
    assert lock_exclusively(0) == os.strerror(code)


def test_other_lock_errors_are_raised(monkeypatch):
    def denied(descriptor, operation):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(fcntl, "flock", denied)
    with pytest.raises(OSError, match="Input/output error"):
        lock_exclusively(0)
