"""One process per run directory: an exclusive OS lock held for the whole run.

A process that only reads a finished run and must keep writers out while it does (a
prior refit reads the source's ``best/``) holds it shared: writers are refused, other
readers are not, and ``is_locked`` (a "someone is writing this run" probe) stays False,
so a run being read still counts as finished rather than training.

The lock is ``fcntl.flock`` on ``<run_dir>/run.lock``, held open for as long as the run
lasts. The kernel releases it when the holder exits for any reason (return, exception,
SIGKILL, power loss of the process), so a stale lock cannot exist and nothing has to
trust a pid that the system may since have given to another process. The lock file
itself stays behind (empty); removing it while another process waits on it would let two
processes hold "the" lock on two different files.

POSIX only (``fcntl``); on NFS, flock is only as good as the server's lock support.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

LOCK_FILE = "run.lock"


class RunLocked(RuntimeError):
    """Another live process holds the run directory."""


def _open(run_dir: Path) -> int:
    return os.open(run_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)


@contextlib.contextmanager
def run_lock(run_dir: str | os.PathLike, *, shared: bool = False) -> Iterator[Path]:
    """Hold ``run_dir`` exclusively (``shared``: as one of its readers); raises
    ``RunLocked`` at once if another process holds it in a way that excludes this."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    fd = _open(run_dir)
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise
            how = "being written" if shared else "in use"
            raise RunLocked(
                f"{run_dir} is {how} by another running process (it holds {LOCK_FILE}); "
                "wait for it to finish or choose another --out"
            ) from None
        if not shared:  # for a person looking: who writes it (informational, never trusted)
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        yield run_dir
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def is_locked(run_dir: str | os.PathLike) -> bool:
    """Whether a live process holds ``run_dir``'s lock exclusively now, i.e. writes it
    (False when there is none, or only readers hold it)."""
    path = Path(run_dir) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except FileNotFoundError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as e:
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return True
        raise
    finally:
        os.close(fd)
    return False
