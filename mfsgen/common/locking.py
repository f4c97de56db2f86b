"""The exclusive lock that refuses two writers at once: the output's lock file (run, curate,
merge) and an export's DEST folder."""

from __future__ import annotations

import errno
import fcntl

# flock errors of file systems that cannot lock: NFS emulates flock with a byte-range lock, which an
# exclusive lock takes only on a file open for writing (a folder's: EBADF); NFS without its lock
# daemon, Lustre without -o flock and some FUSE file systems have none at all.
_NO_LOCKS = frozenset({errno.EBADF, errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP})


def lock_exclusively(descriptor: int) -> str | None:
    """Take an exclusive flock on ``descriptor`` without waiting: None once taken, or the file
    system's reason (``Function not implemented``) where it cannot lock at all, for the caller's
    warning (the work goes on there, unguarded). Raises BlockingIOError while another process
    holds the lock, OSError for any other failure."""
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise
    except OSError as error:
        if error.errno not in _NO_LOCKS:
            raise
        return error.strerror or errno.errorcode.get(error.errno or 0, "no flock")
    return None
