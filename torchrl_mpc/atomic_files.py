"""Crash-safe file writes, on the bottom floor so that every part (a recording in ``envs``, a checkpoint in
``persistence``) writes the same way: a file is replaced all at once or not at all, and survives a power cut.

Examples:
    >>> import pathlib, tempfile
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "state.bin"
    >>> _ = write_bytes_atomic(path, b"v1"); _ = write_bytes_atomic(path, b"v2"); path.read_bytes()
    b'v2'
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["fsync_dir", "fsync_file", "write_bytes_atomic"]


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory, so a rename or a new file inside it survives a power cut (a no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    """Make what was written to ``path`` (through any handle) durable: fsync the file and its directory."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    fsync_dir(Path(path).parent)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Replace ``path`` by ``data`` all at once: a temporary sibling (same filesystem), fsynced, then
    ``os.replace``; the temporary file is removed if anything fails. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)
    return path
