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
hash, every file's size and sha256, and falls back to the newest older complete generation that
verifies, with a warning that says why, when the current one is damaged.

Every generation holds its own copy of every file, even of bytes equal to the previous generation's
(a replay chunk that did not change): generations that share an inode share its damage, and one
sector flipped in a hard-linked chunk would make the current generation and its fallback unusable
together. (A reflink would share the damaged extent the same way.) Pruning keeps, besides the new
generation, the newest older ones that still verify, so a damaged generation never displaces the last
good one. A ``CURRENT`` without its manifest's hash (edited by hand, e.g. rewound) is not trusted: it
is treated as damaged. Leftovers of killed writes (``.tmp-*``, generations newer than ``CURRENT``) are
removed by :meth:`CheckpointStore.clean`. Payloads are serialised with ``torch.save`` and read back with
``weights_only=True``: nothing is unpickled.

Large payloads (a replay's chunks) can be given as :class:`DeferredPayload`: each is made, serialised,
hashed, written and dropped in turn, so a checkpoint holds one chunk's copy at a time beside the replay
instead of a copy and a serialised copy of all of it. (Held all at once, those copies raised the process's
memory high-water mark with the replay's size at every checkpoint, and with
:func:`~torchrl_mpc.runtime.configure_cpu_learner`'s malloc settings, which keep freed memory in the heap,
the resident memory stayed there: ``experiments/reliability/rss_growth.py`` measures it.) After each
commit the freed copies are handed back to the OS (:func:`~torchrl_mpc.runtime.release_free_memory`).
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

from torchrl_mpc.persistence.safe_io import CheckpointError, check_finite, fsync_dir, load_tensors
from torchrl_mpc.runtime import release_free_memory

__all__ = ["CheckpointStore", "DeferredPayload", "Generation", "InsufficientDiskSpace"]

FORMAT = "torchrl_mpc.generations/1"
_GEN = re.compile(r"^gen-(\d{8})$")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
#: Free space kept on the disk beyond the new files, so a checkpoint never fills it to the last byte: the
#: larger of this floor and :data:`DISK_MARGIN_FRACTION` of the new generation's bytes (the CSV rows and
#: logs written until the next checkpoint grow with the run, as the checkpoint does).
DISK_MARGIN_MIN_BYTES = 8 * 1024 * 1024
DISK_MARGIN_FRACTION = 0.25


class InsufficientDiskSpace(CheckpointError, OSError):
    """Not enough free disk for the next generation; nothing was written (an older checkpoint stays as it was)."""


def _write_file(path: Path, data: bytes | memoryview) -> None:
    """Write and fsync one file (a seam for the fault-injection tests)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


class DeferredPayload:
    """A generation file's payload made only when :meth:`CheckpointStore.save` writes it (one at a time).

    Args:
        make: returns the payload (an object for ``torch.save``, or ``bytes``) when called, once.
        nbytes (int): its size, near enough, for the free-space check made before anything is written
            (the margin absorbs ``torch.save``'s few hundred bytes of framing).

    Examples:
        >>> import tempfile, torch
        >>> rows = torch.arange(6.0)
        >>> chunk = DeferredPayload(lambda: {"x": rows[:3].clone()}, nbytes=12)
        >>> gen = CheckpointStore(tempfile.mkdtemp()).save({"chunk.pt": chunk})
        >>> gen.load("chunk.pt")["x"].tolist()
        [0.0, 1.0, 2.0]
    """

    __slots__ = ("make", "nbytes")

    def __init__(self, make, nbytes: int):
        if not callable(make):
            raise TypeError(f"DeferredPayload needs a callable that makes the payload, got {type(make).__name__}")
        self.make, self.nbytes = make, int(nbytes)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def serialize(obj: Any) -> memoryview:
    """``torch.save`` into memory (tensors are saved as their own storage: callers pass contiguous copies).

    A view of the buffer it was written to, not a ``bytes`` copy of it: one copy less of every chunk a
    checkpoint writes."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getbuffer()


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
            one and a fallback if it turns out damaged). The older ones kept are the newest that still
            verify when a new one is committed: a damaged generation is removed, never kept in place of
            a good one.
        disk_margin_bytes (int, optional): free space required beyond the new files. Defaults to ``None``:
            the larger of 8 MiB and a quarter of the new generation's bytes.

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

    def __init__(self, root: str | os.PathLike, *, keep: int = 2, disk_margin_bytes: int | None = None):
        if keep < 1:
            raise ValueError(f"keep must be >= 1 (the current generation), got {keep}")
        if disk_margin_bytes is not None and disk_margin_bytes < 0:
            raise ValueError(f"disk_margin_bytes must be >= 0 or None (scaled with the checkpoint), got {disk_margin_bytes}")
        self.root = Path(root)
        self.keep = int(keep)
        self.disk_margin_bytes = disk_margin_bytes

    def disk_margin(self, new_bytes: int) -> int:
        """Free bytes required beyond a new generation of ``new_bytes`` (see ``disk_margin_bytes``)."""
        if self.disk_margin_bytes is not None:
            return int(self.disk_margin_bytes)
        return max(DISK_MARGIN_MIN_BYTES, int(DISK_MARGIN_FRACTION * new_bytes))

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
        except (ValueError, UnicodeDecodeError) as err:
            raise CheckpointError(f"{path} is damaged ({err}); the generations in {self.root} are "
                                  f"{self.generations()}") from err
        # Every pointer CheckpointStore writes carries its manifest's hash; one without it was edited by
        # hand (e.g. rewound to an older generation) and would otherwise be followed unchecked, and
        # ``clean`` would delete the newer generations as leftovers.
        if not _SHA256.match(str(pointer.get("manifest_sha256"))):
            raise CheckpointError(
                f"{path} names {pointer['generation']} without the sha256 of its manifest, which every pointer "
                "CheckpointStore writes carries: it was edited or written by hand (rewound?), so it is not "
                f"followed; the generations in {self.root} are {self.generations()}. To resume from an older "
                "generation on purpose, delete the newer generation directories instead"
            )
        return pointer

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
        if manifest.get("generation") != name:  # a directory renamed or copied over another one
            raise CheckpointError(f"{path} is the manifest of {manifest.get('generation')!r}, not of {name}")
        files, meta = manifest.get("files"), manifest.get("meta")
        if not isinstance(files, dict) or not isinstance(meta, dict) or not all(
                _safe_name(f) and isinstance(e, dict) and isinstance(e.get("bytes"), int)
                and _SHA256.match(str(e.get("sha256"))) for f, e in files.items()):
            raise CheckpointError(f"{path} does not list its files as {{name: {{bytes, sha256}}}} with names "
                                  "inside the generation, or has no meta dict: it was edited or damaged")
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
                return self._open(current, pointer["manifest_sha256"])
            except CheckpointError as err:
                errors.append(str(err))
        limit = _number(current) if current else None
        for name in reversed(self.generations()):
            if name == current or (limit is not None and _number(name) > limit):
                continue  # a generation newer than CURRENT was never committed
            try:
                gen = self._open(name)
            except CheckpointError as err:
                errors.append(str(err))
                continue
            gen.fell_back_from = current or "CURRENT"
            why = "; ".join(errors) or f"{self.root / 'CURRENT'} is missing (a write stopped before its commit)"
            which = "the previous generation" if current else "generation"
            warnings.warn(f"{self.root}: using {which} {name} because {why}", RuntimeWarning, stacklevel=2)
            return gen
        raise CheckpointError(f"no usable checkpoint generation in {self.root}: " + "; ".join(errors))

    # -- writing --------------------------------------------------------------------------------
    def clean(self) -> list[str]:
        """Remove what killed writes left behind: ``.tmp-*`` and generations newer than ``CURRENT``.

        Generations are removed only behind a ``CURRENT`` that carries its manifest's hash (one that
        :meth:`save` wrote). Call it only while holding the run's lock
        (:class:`~torchrl_mpc.persistence.RunLock`): another live writer's temp directory looks the same.
        Returns the names removed.
        """
        if not self.root.is_dir():
            return []
        removed = []
        try:
            pointer = self._pointer()
        except CheckpointError:
            pointer = None
        limit = _number(pointer["generation"]) if pointer else None
        for p in self.root.iterdir():
            orphan = limit is not None and _GEN.match(p.name) and _number(p.name) > limit
            if p.name.startswith(".tmp-") or orphan:
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
                removed.append(p.name)
        return removed

    def _next_name(self) -> str:
        names = [p.name for p in self.root.iterdir() if _GEN.match(p.name)] if self.root.is_dir() else []
        return f"gen-{max((_number(n) for n in names), default=0) + 1:08d}"

    def save(self, payloads: Mapping[str, Any], *, meta: dict | None = None, check: bool = True) -> Generation:
        """Write ``payloads`` (file name -> object for ``torch.save``, or ``bytes``) as the next generation.

        ``payloads`` may be empty: a generation of ``meta`` alone (e.g. a collection's progress before its
        first kept episode).

        Every floating tensor is checked for NaN/inf first (``check``; a :class:`DeferredPayload` when it is
        made): a diverged learner raises :class:`~torchrl_mpc.persistence.NonFiniteError` and the previous
        checkpoint stays current. Free disk
        space is checked before anything is written. ``meta`` (JSON-serialisable) goes into the manifest.
        Every file is written afresh (none is shared with an older generation; see the module docstring).
        After the commit, older generations are pruned down to the newest ``keep - 1`` that verify.
        """
        meta = dict(meta or {})
        json.dumps(meta)  # fail before writing anything if it is not JSON
        blobs: dict[str, bytes | memoryview | DeferredPayload] = {}
        for name, obj in payloads.items():
            if not _safe_name(name):
                raise ValueError(f"invalid file name {name!r} in a generation: a relative path without '..', "
                                 "other than manifest.json")
            if not isinstance(obj, (bytes, memoryview, DeferredPayload)):
                if check:
                    check_finite(obj, where=f"{name} (about to be saved)")
                obj = serialize(obj)
            blobs[name] = obj
        self.root.mkdir(parents=True, exist_ok=True)
        new_bytes = sum(data.nbytes if isinstance(data, DeferredPayload) else len(data) for data in blobs.values())
        margin = self.disk_margin(new_bytes)
        free = shutil.disk_usage(self.root).free
        if free < new_bytes + margin:
            older = self.generations()
            kept = (f"the checkpoint {older[-1]} is as it was" if older else
                    "no checkpoint exists yet (this was the first)")
            raise InsufficientDiskSpace(
                f"{self.root}: {free / 2**20:.1f} MiB free, the next checkpoint needs "
                f"{(new_bytes + margin) / 2**20:.1f} MiB ({new_bytes / 2**20:.1f} MiB of files and a "
                f"{margin / 2**20:.1f} MiB margin); nothing was written and {kept}: free some disk and resume"
            )
        name = self._next_name()
        tmp = self.root / f".tmp-{name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            tmp.mkdir()
            entries = {}
            for fname in list(blobs):
                data = blobs.pop(fname)  # dropped once written: one deferred payload's copy at a time
                if isinstance(data, DeferredPayload):
                    data = _made(data, fname, check)
                entries[fname] = dict(bytes=len(data), sha256=_sha256(data))
                target = tmp / fname
                target.parent.mkdir(parents=True, exist_ok=True)
                _write_file(target, data)
                del data
            manifest = dict(format=FORMAT, generation=name, created_unix=time.time(), files=entries, meta=meta)
            raw = (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()
            _write_file(tmp / "manifest.json", raw)
            for dirpath, _, _ in os.walk(tmp):
                fsync_dir(Path(dirpath))
            os.rename(tmp, self.root / name)
            fsync_dir(self.root)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        pointer = self.root / f".tmp-CURRENT-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            _write_file(pointer, json.dumps(dict(generation=name, manifest_sha256=_sha256(raw))).encode())
            os.replace(pointer, self.root / "CURRENT")  # the commit point
        except BaseException:
            # Not committed (a disk that filled since the check, an I/O error): CURRENT still names the old
            # generation, so the new one and the half-written pointer are leftovers; remove them now.
            pointer.unlink(missing_ok=True)
            shutil.rmtree(self.root / name, ignore_errors=True)
            raise
        fsync_dir(self.root)
        self._prune(name)
        del blobs
        release_free_memory()  # the copies made for the files are freed: keep them from staying resident
        return Generation(self.root / name, manifest, _sha256(raw))

    def _verifies(self, name: str) -> bool | None:
        """Whether every file of generation ``name`` still matches its manifest (``None``: could not read).

        Sizes and sha256 only, without loading: what pruning needs to know that a generation it keeps
        in place of the others is a good one.
        """
        try:
            manifest, _ = self._read_manifest(name)
        except CheckpointError:
            return False
        for fname, entry in manifest["files"].items():
            try:
                data = (self.root / name / fname).read_bytes()
            except FileNotFoundError:
                return False
            except OSError:
                return None
            if len(data) != entry["bytes"] or _sha256(data) != entry["sha256"]:
                return False
        return True

    def _prune(self, current: str) -> None:
        # Keep the newest `keep - 1` older generations that verify now: after a fallback (gen-2 damaged,
        # gen-1 loaded, gen-3 written) gen-1 is the fallback to keep, not gen-2. A generation that could
        # not be read (an I/O error, not a mismatch) is left alone: it may be good.
        older = [n for n in reversed(self.generations()) if n < current]
        kept = 0
        for name in older:
            verdict = self._verifies(name) if kept < self.keep - 1 else False
            if verdict:
                kept += 1
            elif verdict is False:
                shutil.rmtree(self.root / name, ignore_errors=True)


def _made(deferred: DeferredPayload, name: str, check: bool) -> bytes | memoryview:
    obj = deferred.make()
    if isinstance(obj, (bytes, memoryview)):
        return obj
    if check:
        check_finite(obj, where=f"{name} (about to be saved)")
    return serialize(obj)


def _safe_name(name: str) -> bool:
    """A file name a generation may hold: relative, inside it, not its manifest."""
    return (isinstance(name, str) and bool(name) and name != "manifest.json" and not name.startswith("/")
            and ".." not in Path(name).parts)


def _number(name: str) -> int:
    return int(_GEN.match(name).group(1))
