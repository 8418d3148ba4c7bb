"""Checkpoints as generations: one directory per checkpoint, a manifest with sha256, one atomic pointer.

A checkpoint of a long run (learner, optimisers, counters, RNG states, schedule, online replay) must be
one unit: after a ``kill -9`` or a power cut at any instant, a resume sees either the whole old
checkpoint or the whole new one. Files renamed one by one cannot give that (a buffer written before the
counters was seen with 120 rows against 100 steps), so :class:`CheckpointStore` writes each checkpoint
as a new generation directory::

    <root>/
      CURRENT                  {"generation": "gen-00000007", "manifest_sha256": "..."}  (the commit point)
      gen-00000006/            the previous generation, kept until the next one is complete
      gen-00000007/
        manifest.json          every file's size and sha256, and the caller's metadata (counters, ...)
        learner.pt ...

Writing goes to ``.tmp-gen-...`` (every file fsynced), is renamed to ``gen-N`` and only then does
``CURRENT`` switch to it (a temp file, fsync, ``os.replace``). Loading checks ``CURRENT``'s manifest
hash, every file's size and sha256, and falls back to the previous complete generation, with a
warning that says why, when the current one is damaged. Files whose bytes equal a file of the same
name in the previous generation are hard-linked instead of written again, so the full chunks of a
replay buffer cost nothing after their first checkpoint. Leftovers of killed writes (``.tmp-*``,
generations newer than ``CURRENT``) are removed by :meth:`CheckpointStore.clean`. Payloads are
serialised with ``torch.save`` and read back with ``weights_only=True``: nothing is unpickled.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import time
import uuid
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from torchrl_mpc.persistence.safe_io import CheckpointError, check_finite, load_tensors

__all__ = ["CheckpointStore", "Generation", "InsufficientDiskSpace"]

FORMAT = "torchrl_mpc.generations/1"
_GEN = re.compile(r"^gen-(\d{8})$")
#: Free space kept on the disk beyond the new files, so a checkpoint never fills it to the last byte.
DISK_MARGIN_BYTES = 64 * 1024 * 1024


class InsufficientDiskSpace(CheckpointError, OSError):
    """Not enough free disk for the next generation; nothing was written and the old checkpoint is intact."""


def _fsync_dir(path: Path) -> None:
    """fsync a directory, so a rename inside it survives a power cut (a no-op where unsupported)."""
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


def _write_file(path: Path, data: bytes) -> None:
    """Write and fsync one file (a seam for the fault-injection tests)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def serialize(obj: Any) -> bytes:
    """``torch.save`` into bytes (tensors are saved as their own storage: callers pass contiguous copies)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@dataclass
class Generation:
    """One verified checkpoint generation: its metadata and its files, read back without unpickling."""

    path: Path
    manifest: dict
    manifest_sha256: str = ""
    fell_back_from: str | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def meta(self) -> dict:
        """The caller's metadata (JSON) saved with this generation."""
        return self.manifest["meta"]

    @property
    def files(self) -> list[str]:
        return sorted(self.manifest["files"])

    def read_bytes(self, name: str) -> bytes:
        """A file's bytes, checked against its size and sha256 in the manifest."""
        entry = self.manifest["files"].get(name)
        if entry is None:
            raise CheckpointError(f"{self.path} has no file {name!r}; it holds {self.files}")
        path = self.path / name
        try:
            data = path.read_bytes()
        except OSError as err:
            raise CheckpointError(f"cannot read {path}: {err}") from err
        if len(data) != entry["bytes"] or _sha256(data) != entry["sha256"]:
            raise CheckpointError(
                f"{path} does not match its manifest ({len(data)} bytes, {entry['bytes']} expected, or another "
                "sha256): the file was damaged or changed after it was written"
            )
        return data

    def load(self, name: str, *, check: bool = True) -> Any:
        """A file's payload via ``torch.load(weights_only=True)``, verified and (``check``) finite."""
        if name not in self._cache:
            obj = load_tensors(self.read_bytes(name), name=str(self.path / name))
            if check:
                check_finite(obj, where=str(self.path / name))
            self._cache[name] = obj
        return self._cache[name]


class CheckpointStore:
    """A directory of checkpoint generations with one atomic ``CURRENT`` pointer.

    Args:
        root (path): the store's directory (created on the first :meth:`save`).

    Keyword Args:
        keep (int): complete generations kept, the current one included. Defaults to ``2`` (the current
            and the previous one, the fallback if the current one turns out damaged).
        disk_margin_bytes (int): free space required beyond the new files. Defaults to 64 MiB.

    Examples:
        >>> import tempfile, torch
        >>> with tempfile.TemporaryDirectory() as d:
        ...     store = CheckpointStore(d + "/ckpt")
        ...     _ = store.save({"learner.pt": {"w": torch.ones(2)}}, meta={"step": 100})
        ...     _ = store.save({"learner.pt": {"w": torch.zeros(2)}}, meta={"step": 200})
        ...     gen = store.load()
        ...     (gen.name, gen.meta["step"], gen.load("learner.pt")["w"].tolist(), store.generations())
        ('gen-00000002', 200, [0.0, 0.0], ['gen-00000001', 'gen-00000002'])
    """

    def __init__(self, root: str | os.PathLike, *, keep: int = 2, disk_margin_bytes: int = DISK_MARGIN_BYTES):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 (the current generation), got {keep}")
        self.root = Path(root)
        self.keep = int(keep)
        self.disk_margin_bytes = int(disk_margin_bytes)

    # -- inspection -----------------------------------------------------------------------------
    def generations(self) -> list[str]:
        """Names of the complete generation directories, oldest first."""
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if _GEN.match(p.name) and (p / "manifest.json").exists())

    def _pointer(self) -> dict | None:
        path = self.root / "CURRENT"
        if not path.exists():
            return None
        try:
            pointer = json.loads(path.read_text())
            if not isinstance(pointer, dict) or not _GEN.match(str(pointer.get("generation"))):
                raise ValueError("no generation name")
            return pointer
        except (ValueError, UnicodeDecodeError) as err:
            raise CheckpointError(f"{path} is damaged ({err}); the generations in {self.root} are "
                                  f"{self.generations()}") from err

    def exists(self) -> bool:
        """Whether the store has a committed generation (``CURRENT`` or, after a damaged pointer, any)."""
        return (self.root / "CURRENT").exists() or bool(self.generations())

    def _read_manifest(self, name: str, sha256: str | None = None) -> tuple[dict, str]:
        path = self.root / name / "manifest.json"
        try:
            raw = path.read_bytes()
        except OSError as err:
            raise CheckpointError(f"cannot read {path}: {err}") from err
        if sha256 is not None and _sha256(raw) != sha256:
            raise CheckpointError(f"{path} does not match the hash recorded in {self.root / 'CURRENT'}")
        try:
            manifest = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as err:
            raise CheckpointError(f"{path} is not valid JSON ({err})") from err
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise CheckpointError(f"{path} is not a {FORMAT} manifest")
        return manifest, _sha256(raw)

    def _open(self, name: str, sha256: str | None = None) -> Generation:
        gen = Generation(self.root / name, *self._read_manifest(name, sha256))
        # Every file must match the manifest, and every payload load (weights_only) and be finite, or the
        # generation is unusable. ``load`` checks the bytes itself, and caches what it loaded for the caller.
        for fname in gen.files:
            gen.load(fname) if fname.endswith(".pt") else gen.read_bytes(fname)
        return gen

    def load(self) -> Generation:
        """The current generation, verified; the newest older complete one (with a warning) if it is damaged.

        Raises:
            FileNotFoundError: the store holds no generation.
            CheckpointError: no generation passes verification (each one's reason is listed).
        """
        if not self.exists():
            raise FileNotFoundError(f"no checkpoint in {self.root}")
        errors = []
        current = None
        try:
            pointer = self._pointer()
        except CheckpointError as err:
            pointer, errors = None, [str(err)]
        if pointer is not None:
            current = pointer["generation"]
            try:
                return self._open(current, pointer.get("manifest_sha256"))
            except CheckpointError as err:
                errors.append(str(err))
        limit = int(_GEN.match(current).group(1)) if current else None
        for name in reversed(self.generations()):
            if name == current or (limit is not None and int(_GEN.match(name).group(1)) > limit):
                continue  # a generation newer than CURRENT was never committed
            try:
                gen = self._open(name)
            except CheckpointError as err:
                errors.append(str(err))
                continue
            gen.fell_back_from = current or "CURRENT"
            why = "; ".join(errors) or f"{self.root / 'CURRENT'} is missing (a write stopped before its commit)"
            warnings.warn(f"{self.root}: using the previous generation {name} because {why}", RuntimeWarning,
                          stacklevel=2)
            return gen
        raise CheckpointError(f"no usable checkpoint generation in {self.root}: " + "; ".join(errors))

    # -- writing --------------------------------------------------------------------------------
    def clean(self) -> list[str]:
        """Remove what killed writes left behind: ``.tmp-*`` and generations newer than ``CURRENT``.

        Call it only while holding the run's lock (:class:`~torchrl_mpc.persistence.RunLock`): another live
        writer's temp directory looks the same. Returns the names removed.
        """
        if not self.root.is_dir():
            return []
        removed = []
        try:
            pointer = self._pointer()
        except CheckpointError:
            pointer = None
        limit = int(_GEN.match(pointer["generation"]).group(1)) if pointer else None
        for p in self.root.iterdir():
            orphan = limit is not None and _GEN.match(p.name) and int(_GEN.match(p.name).group(1)) > limit
            if p.name.startswith(".tmp-") or orphan:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p.name)
        return removed

    def _committed(self) -> Generation | None:
        """The generation ``CURRENT`` points at, its manifest checked but not its files (None if unusable)."""
        try:
            pointer = self._pointer()
            if pointer is None:
                return None
            name = pointer["generation"]
            return Generation(self.root / name, *self._read_manifest(name, pointer.get("manifest_sha256")))
        except CheckpointError:
            return None

    @staticmethod
    def _intact(path: Path, entry: dict) -> bool:
        try:
            data = path.read_bytes()
        except OSError:
            return False
        return len(data) == entry["bytes"] and _sha256(data) == entry["sha256"]

    def _next_name(self) -> str:
        names = [p.name for p in self.root.iterdir() if _GEN.match(p.name)] if self.root.is_dir() else []
        last = max((int(_GEN.match(n).group(1)) for n in names), default=0)
        return f"gen-{last + 1:08d}"

    def save(self, payloads: Mapping[str, Any], *, meta: dict | None = None, check: bool = True) -> Generation:
        """Write ``payloads`` (file name -> object for ``torch.save``, or ``bytes``) as the next generation.

        ``payloads`` may be empty: a generation of ``meta`` alone (e.g. a collection's progress before its
        first kept episode).

        Every floating tensor is checked for NaN/inf first (``check``): a diverged learner raises
        :class:`~torchrl_mpc.persistence.NonFiniteError` and the previous checkpoint stays current. Free disk
        space is checked before anything is written. ``meta`` (JSON-serialisable) goes into the manifest.
        """
        meta = dict(meta or {})
        json.dumps(meta)  # fail before writing anything if it is not JSON
        blobs: dict[str, bytes] = {}
        for name, obj in payloads.items():
            if name == "manifest.json" or name.startswith("/") or ".." in Path(name).parts:
                raise ValueError(f"invalid file name {name!r} in a generation")
            if not isinstance(obj, bytes):
                if check:
                    check_finite(obj, where=f"{name} (about to be saved)")
                obj = serialize(obj)
            blobs[name] = obj
        self.root.mkdir(parents=True, exist_ok=True)
        previous = self._committed()
        prev_files = previous.manifest["files"] if previous is not None else {}
        entries = {name: dict(bytes=len(data), sha256=_sha256(data)) for name, data in blobs.items()}
        # Link a file only if the previous generation's copy still hashes right: one damaged inode must
        # not spread into the new generation (it is written afresh instead).
        reuse = {name for name, e in entries.items()
                 if prev_files.get(name) == e and self._intact(previous.path / name, e)}
        needed = sum(len(blobs[n]) for n in entries if n not in reuse) + self.disk_margin_bytes
        free = shutil.disk_usage(self.root).free
        if free < needed:
            raise InsufficientDiskSpace(
                f"{self.root}: {free / 2**20:.0f} MiB free, the next checkpoint needs {needed / 2**20:.0f} MiB "
                f"(with a {self.disk_margin_bytes / 2**20:.0f} MiB margin); nothing was written and the previous "
                "checkpoint is intact: free some disk and resume"
            )
        name = self._next_name()
        tmp = self.root / f".tmp-{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.mkdir()
            for fname, data in blobs.items():
                target = tmp / fname
                target.parent.mkdir(parents=True, exist_ok=True)
                if fname in reuse:
                    try:
                        os.link(previous.path / fname, target)
                        continue
                    except OSError:  # no hard links here (another filesystem, some network mounts): copy
                        pass
                _write_file(target, data)
            manifest = dict(format=FORMAT, generation=name, created_unix=time.time(), files=entries, meta=meta)
            raw = (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()
            _write_file(tmp / "manifest.json", raw)
            for dirpath, _, _ in os.walk(tmp):
                _fsync_dir(Path(dirpath))
            os.rename(tmp, self.root / name)
            _fsync_dir(self.root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        pointer = self.root / f".tmp-CURRENT-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        _write_file(pointer, json.dumps(dict(generation=name, manifest_sha256=_sha256(raw))).encode())
        os.replace(pointer, self.root / "CURRENT")  # the commit point
        _fsync_dir(self.root)
        self._prune(name)
        return Generation(self.root / name, manifest, _sha256(raw))

    def _prune(self, current: str) -> None:
        complete = [n for n in self.generations() if n <= current]
        for old in complete[: max(len(complete) - self.keep, 0)]:
            shutil.rmtree(self.root / old, ignore_errors=True)
