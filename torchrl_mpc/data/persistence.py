"""Crash-safe saving of replay buffers and learner state.

A run on a real robot is long and interruptible; a checkpoint that is half written when the process dies
must never replace a good one. Every save here writes to a temporary sibling first (same directory, so
same filesystem), fsyncs it, then renames it over the destination:

- files (:func:`atomic_torch_save`, :func:`save_learner_state`): ``os.replace`` is atomic, so the path
  holds either the old or the new checkpoint, never a mix.
- directories (:func:`save_replay_buffer`): a non-empty directory cannot be renamed over atomically, so
  the old one is first renamed to ``<name>.old`` and deleted only after the new one is in place;
  :func:`load_replay_buffer` falls back to ``<name>.old`` if a crash struck between the two renames.

Learner state is loaded with ``torch.load(weights_only=True)``: state dicts of modules, optimisers and
target updaters, plus plain Python values, load without unpickling arbitrary objects.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "atomic_torch_save",
    "load_learner_state",
    "load_replay_buffer",
    "save_learner_state",
    "save_replay_buffer",
]


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # not supported on this platform/filesystem
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_tree(root: Path) -> None:
    for dirpath, _, filenames in os.walk(root):
        for name in filenames:
            with open(os.path.join(dirpath, name), "rb+") as f:
                os.fsync(f.fileno())
        _fsync_dir(Path(dirpath))


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` via a temp file in the same directory, fsync and ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def _state_of(value: Any) -> Any:
    return value.state_dict() if hasattr(value, "state_dict") else value


def save_learner_state(path: str | os.PathLike, **components: Any) -> Path:
    """Save named learner components atomically.

    Each keyword is stored as ``component.state_dict()`` if it has one (loss modules, optimisers,
    ``SoftUpdate``, schedulers), otherwise as is (ints, floats, strings, tensors, nested dicts/lists
    of those; ``weights_only`` loading accepts nothing else).

    Examples:
        >>> import tempfile, os, torch
        >>> net = torch.nn.Linear(2, 2)
        >>> opt = torch.optim.Adam(net.parameters())
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = save_learner_state(os.path.join(d, "learner.pt"), net=net, optim=opt, updates=7)
        ...     net2 = torch.nn.Linear(2, 2)
        ...     rest = load_learner_state(os.path.join(d, "learner.pt"), net=net2)
        >>> torch.equal(net.weight, net2.weight), rest["updates"]
        (True, 7)
    """
    if not components:
        raise ValueError("save_learner_state needs at least one named component")
    return atomic_torch_save({name: _state_of(value) for name, value in components.items()}, path)


def load_learner_state(path: str | os.PathLike, **components: Any) -> dict[str, Any]:
    """Load a :func:`save_learner_state` checkpoint into ``components`` (by name).

    Every keyword component gets ``load_state_dict`` with its saved state; a name missing from the
    checkpoint raises ``KeyError``. Returns the saved entries that were not loaded into a component
    (counters and other plain values).
    """
    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(state, Mapping):
        raise ValueError(f"{path} is not a learner checkpoint (expected a dict, got {type(state).__name__})")
    missing = [name for name in components if name not in state]
    if missing:
        raise KeyError(f"{path} has no entries {missing}; saved entries: {sorted(state)}")
    for name, component in components.items():
        component.load_state_dict(state[name])
    return {name: value for name, value in state.items() if name not in components}


def _backup_path(path: Path) -> Path:
    return path.with_name(path.name + ".old")


def save_replay_buffer(buffer: Any, path: str | os.PathLike) -> Path:
    """``buffer.dumps()`` into ``path`` (a directory), crash-safe.

    Works for anything with ``dumps(dir)`` / ``loads(dir)``: TorchRL replay buffers and
    :class:`~torchrl_mpc.data.MixedReplayBuffer`. The dump goes to a temporary sibling directory, is
    fsynced, and only then takes the place of the previous dump.
    """
    path = Path(path).absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        buffer.dumps(tmp)
        _fsync_tree(tmp)
        backup = _backup_path(path)
        if backup.exists():
            shutil.rmtree(backup)
        if path.exists():
            os.replace(path, backup)
        os.replace(tmp, path)
        _fsync_dir(path.parent)
        if backup.exists():
            shutil.rmtree(backup)
    except BaseException:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load_replay_buffer(buffer: Any, path: str | os.PathLike) -> Any:
    """``buffer.loads(path)``, falling back to ``<path>.old`` after a save interrupted mid-swap."""
    path = Path(path).absolute()
    if not path.exists():
        backup = _backup_path(path)
        if not backup.exists():
            raise FileNotFoundError(f"no replay buffer dump at {path}")
        path = backup
    buffer.loads(path)
    return buffer
