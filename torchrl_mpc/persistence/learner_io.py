"""Crash-safe single-file learner state (a pretrained learner, a snapshot, a PPO checkpoint).

A file that is half written when the process dies must never replace a good one: :func:`atomic_torch_save`
writes a temporary sibling (same directory, so same filesystem), fsyncs it and ``os.replace``s it over the
destination. A whole run's checkpoint (learner and replay together) is a generation of a
:class:`~torchrl_mpc.persistence.CheckpointStore` instead; :func:`load_learner_state` reads either.

State is loaded with ``torch.load(weights_only=True)``: state dicts of modules, optimisers and target
updaters, plus plain Python values, load without unpickling arbitrary objects. Every floating tensor is
checked for NaN/inf before saving and after loading.
"""
from __future__ import annotations

import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_mpc.atomic_files import write_bytes_atomic
from torchrl_mpc.persistence.generations import CheckpointStore
from torchrl_mpc.persistence.safe_io import CheckpointError, check_finite, load_tensors

__all__ = [
    "apply_learner_state",
    "atomic_torch_save",
    "learner_state",
    "load_learner_file",
    "load_learner_state",
    "save_learner_state",
]

#: The learner's file inside a checkpoint generation.
LEARNER_FILE = "learner.pt"


def atomic_torch_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)``, replacing ``path`` all at once (:func:`~torchrl_mpc.atomic_files.write_bytes_atomic`)."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return write_bytes_atomic(path, buffer.getvalue())


def learner_state(**components: Any) -> dict[str, Any]:
    """``{name: component.state_dict()}`` for components that have one, the value itself otherwise."""
    if not components:
        raise ValueError("a learner state needs at least one named component")
    return {name: value.state_dict() if hasattr(value, "state_dict") else value for name, value in components.items()}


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
    state = learner_state(**components)
    check_finite(state, where=f"learner state for {path}")
    return atomic_torch_save(state, path)


def load_learner_file(path: str | os.PathLike) -> dict[str, Any]:
    """The saved learner dict of ``path``: a :func:`save_learner_state` file or a checkpoint store directory.

    A directory is read as a :class:`~torchrl_mpc.persistence.CheckpointStore` (a training run's ``checkpoint/``):
    its current generation's learner, verified against the manifest. Errors name the file.
    """
    path = Path(path)
    if path.is_dir():
        state = CheckpointStore(path).load().load(LEARNER_FILE)
    else:
        if not path.exists():
            raise FileNotFoundError(f"no learner checkpoint at {path}")
        state = load_tensors(path, what="learner checkpoint")
        check_finite(state, where=str(path))
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path} is not a learner checkpoint (expected a dict, got {type(state).__name__})")
    return dict(state)


def apply_learner_state(state: Mapping[str, Any], *, source: str = "checkpoint", **components: Any) -> dict[str, Any]:
    """``load_state_dict`` each keyword component from ``state[name]``; returns the entries left over.

    A name missing from ``state`` raises ``KeyError`` listing what ``source`` holds.
    """
    missing = [name for name in components if name not in state]
    if missing:
        raise KeyError(f"{source} has no entries {missing}; saved entries: {sorted(state)}")
    for name, component in components.items():
        component.load_state_dict(state[name])
    return {name: value for name, value in state.items() if name not in components}


def load_learner_state(path: str | os.PathLike, **components: Any) -> dict[str, Any]:
    """Load a :func:`save_learner_state` file (or a checkpoint store's learner) into ``components`` (by name).

    Every keyword component gets ``load_state_dict`` with its saved state; a name missing from the
    checkpoint raises ``KeyError``. Returns the saved entries that were not loaded into a component
    (counters and other plain values).
    """
    return apply_learner_state(load_learner_file(path), source=str(path), **components)
