"""Loading what a run or a dataset left on disk without executing anything, and saying clearly when it is damaged.

Everything a run reads back goes through here: tensors with ``torch.load(weights_only=True)`` (state dicts,
plain Python containers and tensors; a crafted pickle that names any other global is refused), JSON with
the path in the error, and finite checks, so that a NaN is caught before it is saved over a good
checkpoint and again when a file is read back.
"""
from __future__ import annotations

import io
import json
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchrl_mpc.atomic_files import fsync_dir, fsync_file, write_bytes_atomic  # noqa: F401  (re-exported)

__all__ = [
    "CheckpointError",
    "NonFiniteError",
    "check_finite",
    "load_tensors",
    "read_json",
    "write_json",
]


class CheckpointError(RuntimeError):
    """A file of a run or dataset cannot be used: missing, truncated, tampered with, or not what was expected."""


class NonFiniteError(CheckpointError):
    """A tensor about to be saved, or just loaded, holds NaN or infinity."""


#: How torch words a ``weights_only`` refusal. It goes on to advise retrying with ``weights_only=False``,
#: which for a file that names ``os.system`` would run it: that message is replaced, never passed on.
_WEIGHTS_ONLY_REFUSAL = "Weights only load failed"
_REFUSED_GLOBAL = re.compile(r"GLOBAL ([\w.]+)")
_REFUSED_OPERAND = re.compile(r"Unsupported operand \S+")
_NO_RETRY = "do not load it with weights_only=False (that would run whatever code it names)"


def _raise_load_error(path: Path, err: BaseException, what: str) -> None:
    message = str(err)
    if isinstance(err, pickle.UnpicklingError) and message.startswith(_WEIGHTS_ONLY_REFUSAL):
        # ``from None``: chained, torch's own message (and its unsafe advice) would be printed as well.
        named = _REFUSED_GLOBAL.search(message)
        if named:
            raise CheckpointError(
                f"cannot load {path}: refused, because it would need unpickling: it names {named.group(1)}, and a "
                f"{what} holds tensors and plain values only, so the file was crafted or written by another "
                f"program. Replace it with a file you trust; {_NO_RETRY}"
            ) from None
        operand = _REFUSED_OPERAND.search(message)
        raise CheckpointError(
            f"cannot load {path}: refused ({operand.group(0).lower() if operand else 'a pickle instruction'} that "
            f"only full unpickling would run): the file is damaged, or is not a {what}. Restore it, or start the "
            f"run (or collection) again; {_NO_RETRY}"
        ) from None
    raise CheckpointError(
        f"cannot load {path}: {type(err).__name__}: {message}. The file is damaged, truncated, or not a {what}; "
        "restore it, or start the run (or collection) again"
    ) from err


def load_tensors(source: str | os.PathLike | bytes, *, name: str | None = None, what: str = "torchrl_mpc file") -> Any:
    """``torch.load(..., weights_only=True, map_location="cpu")`` with an error that names the file.

    ``source`` is a path or the file's bytes (``name`` then labels the error). ``weights_only`` loading
    rebuilds tensors, state dicts and plain containers only: a pickle that references any other global
    (``os.system``, a class) raises instead of running.

    Examples:
        >>> import io, torch
        >>> buf = io.BytesIO(); torch.save({"w": torch.ones(2)}, buf)
        >>> load_tensors(buf.getvalue(), name="learner.pt")["w"]
        tensor([1., 1.])
        >>> load_tensors(b"not a checkpoint", name="learner.pt")
        Traceback (most recent call last):
            ...
        torchrl_mpc.persistence.safe_io.CheckpointError: cannot load learner.pt: ...
    """
    label = Path(name if name is not None else source if not isinstance(source, bytes) else "<bytes>")
    try:
        if isinstance(source, bytes):
            return torch.load(io.BytesIO(source), map_location="cpu", weights_only=True)
        return torch.load(Path(source), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError, KeyError, AttributeError,
            TypeError, IndexError) as err:
        _raise_load_error(label, err, what)


def read_json(path: str | os.PathLike, *, what: str = "JSON file") -> Any:
    """``json.loads`` of a file, with the path and what to do in the error."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is not valid JSON ({err}): the {what} is damaged; restore it or "
                              "delete it to start that step again") from err


def write_json(path: str | os.PathLike, payload: Any) -> None:
    """Crash-safe JSON write: a temporary file in the same folder, then an atomic rename over ``path``."""
    write_bytes_atomic(path, (json.dumps(payload, indent=2) + "\n").encode())


def _tensors(obj: Any, prefix: str):
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, Mapping):
        for key, value in obj.items():
            yield from _tensors(value, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            yield from _tensors(value, f"{prefix}[{i}]")
    elif hasattr(obj, "items") and hasattr(obj, "keys"):  # TensorDict
        for key, value in obj.items(include_nested=True, leaves_only=True):
            yield from _tensors(value, f"{prefix}.{key}" if prefix else str(key))


def check_finite(obj: Any, *, where: str) -> None:
    """Raise :class:`NonFiniteError` naming the first floating tensor in ``obj`` with a NaN or infinity.

    ``obj`` is a tensor, a (nested) dict/list of them, or a TensorDict. ``where`` says what it is (a file,
    "the learner state to save").

    Examples:
        >>> import torch
        >>> check_finite({"actor": {"w": torch.ones(2)}}, where="learner")
        >>> check_finite({"actor": {"w": torch.tensor([1.0, float("nan")])}}, where="learner")
        Traceback (most recent call last):
            ...
        torchrl_mpc.persistence.safe_io.NonFiniteError: learner: actor.w holds 1 NaN/inf value(s) of 2;...
    """
    for key, tensor in _tensors(obj, ""):
        if tensor.is_floating_point() or tensor.is_complex():
            bad = ~torch.isfinite(tensor)
            if bad.any():
                raise NonFiniteError(
                    f"{where}: {key} holds {int(bad.sum())} NaN/inf value(s) of {tensor.numel()}; refusing to use it "
                    "(a diverged learner or a damaged file; the previous checkpoint is left as it was)"
                )
