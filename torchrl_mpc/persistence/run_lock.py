"""One process per run directory: an advisory lock held for the run's lifetime.

Two trainers on one run directory interleave checkpoints and CSV rows and both exit 0; on a rig that is
two programs driving one hand. :class:`RunLock` takes an exclusive ``fcntl.flock`` on ``<dir>/run.lock``
(released by the kernel when the process dies, even by ``kill -9``, so a stale lock never blocks a
resume) and writes the holder's pid into it, so the second process fails at once and names the first.
"""
from __future__ import annotations

import fcntl
import os
import socket
import time
from pathlib import Path

__all__ = ["RunLock", "RunLockedError"]


class RunLockedError(RuntimeError):
    """Another live process holds the run's lock."""


class RunLock:
    """Exclusive lock on a run directory (a context manager; also :meth:`acquire` / :meth:`release`).

    Args:
        directory (path): the run directory (created if missing).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as d:
        ...     with RunLock(d):
        ...         try:
        ...             RunLock(d).acquire()
        ...         except RunLockedError as err:
        ...             print("refused:", "held by pid" in str(err))
        refused: True
    """

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.path = self.directory / "run.lock"
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise PermissionError(f"cannot create the run lock {self.path}: {err}; the run directory must be "
                                  "writable") from err
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 256, 0).decode(errors="replace").strip() or "an unknown process"
            os.close(fd)
            raise RunLockedError(f"{self.directory} is in use: {self.path} is held by {holder}. Wait for that "
                                 "run to finish or stop it; two processes must not write one run") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                  .encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
