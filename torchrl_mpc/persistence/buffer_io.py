"""Replay buffers to and from checkpoint generations, as plain tensors: no pickle, only the filled rows.

TorchRL's ``ReplayBuffer.dumps``/``loads`` write a pickled ``prefetch.pkl`` (and unpickle it on load)
and save a storage at its full capacity; a lab's shared MPC dataset is exactly the file a crafted
payload would ride in. Here a buffer's filled rows go into ``chunk_rows``-row files of flat
``{"observation": tensor, "next.reward": tensor, ...}`` dicts written with ``torch.save`` and read back
with ``weights_only=True``, and the ring state (length, cursor, write count, capacity) goes into the
generation's JSON metadata. Fixed-size chunks keep every file to a few MB (one ``torch.save`` of a
chunk's copy at a time, not of the whole history); each generation writes all of them afresh, so the
previous one never shares a damaged file (see :mod:`~torchrl_mpc.persistence.generations`).
"""
from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer

from torchrl_mpc.persistence.generations import CheckpointStore, DeferredPayload, Generation
from torchrl_mpc.persistence.safe_io import CheckpointError

__all__ = ["buffer_payload", "load_buffer", "restore_buffer", "save_buffer"]

#: Rows per chunk file: about 5 MB of rotation transitions.
CHUNK_ROWS = 8192


def _rows(buffer: ReplayBuffer):
    storage = buffer.storage
    n = len(storage)
    if n == 0:
        return None, 0
    data = getattr(storage, "_storage", None)
    if not hasattr(data, "flatten_keys"):
        raise TypeError(f"buffer_payload needs a tensor storage (LazyTensorStorage/LazyMemmapStorage), "
                        f"got {type(storage).__name__}")
    return data, n


def _cpu_copy(rows: torch.Tensor) -> torch.Tensor:
    return rows.clone() if rows.device.type == "cpu" else rows.to("cpu")


def buffer_payload(buffer: ReplayBuffer, prefix: str, *, chunk_rows: int = CHUNK_ROWS) -> tuple[dict, dict]:
    """The files and metadata that hold ``buffer``'s filled rows in storage order.

    Returns ``(files, meta)``: ``files`` maps ``"<prefix>/chunk-00000.pt"``... to
    :class:`~torchrl_mpc.persistence.generations.DeferredPayload` s of flat dicts of tensors (each a copy, so
    ``torch.save`` does not write the whole storage, made only when the store writes that chunk: one
    chunk's copy at a time, on CPU even from a device storage); ``meta`` holds the ring state and keys. Pass both to
    :meth:`CheckpointStore.save` (merged with other files) right away, before the buffer changes, and
    ``meta`` back to :func:`restore_buffer`.
    """
    if chunk_rows < 1:
        raise ValueError(f"chunk_rows must be >= 1, got {chunk_rows}")
    data, n = _rows(buffer)
    writer = buffer._writer.state_dict() if hasattr(buffer._writer, "state_dict") else {}
    meta = dict(length=n, capacity=int(buffer.storage.max_size), chunk_rows=int(chunk_rows),
                cursor=int(writer.get("_cursor", n)), write_count=int(writer.get("_write_count", n)), keys=[])
    files = {}
    if data is None:
        return files, meta
    flat = data.flatten_keys(".")
    meta["keys"] = keys = sorted(flat.keys())
    row_bytes = sum(flat.get(k)[0].numel() * flat.get(k).element_size() for k in keys)

    def chunk(start: int, stop: int) -> dict:
        # Copies (not views of the storage), always on CPU: a device storage's checkpoint loads on any machine.
        return {k: _cpu_copy(flat.get(k)[start:stop]) for k in keys}

    for i, start in enumerate(range(0, n, chunk_rows)):
        stop = min(start + chunk_rows, n)
        files[f"{prefix}/chunk-{i:05d}.pt"] = DeferredPayload(functools.partial(chunk, start, stop),
                                                              nbytes=(stop - start) * row_bytes)
    return files, meta


def restore_buffer(buffer: ReplayBuffer, generation: Generation, prefix: str, meta: dict) -> ReplayBuffer:
    """Replace ``buffer``'s contents with a generation's rows written by :func:`buffer_payload` (same ``prefix``).

    Checks that the rows add up to ``meta["length"]`` with the recorded keys, and that the buffer has room;
    a mismatch raises :class:`~torchrl_mpc.persistence.CheckpointError` naming the generation.
    """
    if len(buffer) != 0:
        buffer.empty()  # replace, as TorchRL's ``loads`` does
    n, keys = int(meta["length"]), list(meta["keys"])
    capacity = int(buffer.storage.max_size)
    if n > capacity or (n == meta["capacity"] and capacity != meta["capacity"]):
        raise CheckpointError(f"{generation.path}: {prefix} holds {n} rows of a {meta['capacity']}-row buffer; "
                              f"this buffer has capacity {capacity}: use the run's replay capacity")
    names = sorted(f for f in generation.files if f.startswith(prefix + "/chunk-"))
    expected = -(-n // int(meta["chunk_rows"])) if n else 0
    if len(names) != expected:
        raise CheckpointError(f"{generation.path}: {prefix} has {len(names)} chunk files, {expected} expected "
                              f"for {n} rows")
    if n == 0:
        return buffer
    parts = []
    for name in names:
        chunk = generation.load(name)
        if not isinstance(chunk, dict) or sorted(chunk) != keys:
            raise CheckpointError(f"{generation.path / name}: keys {sorted(chunk) if isinstance(chunk, dict) else chunk!r} "
                                  f"differ from the recorded {keys}")
        parts.append(chunk)
    columns = {k: torch.cat([p[k] for p in parts]) for k in keys}
    lengths = {k: v.shape[0] for k, v in columns.items()}
    if set(lengths.values()) != {n}:
        raise CheckpointError(f"{generation.path}: {prefix} rows per key {lengths} do not match length {n}")
    buffer.extend(TensorDict(columns, batch_size=[n]).unflatten_keys("."))
    if hasattr(buffer._writer, "load_state_dict"):
        buffer._writer.load_state_dict({"_cursor": int(meta["cursor"]) % capacity,
                                        "_write_count": int(meta["write_count"])})
    return buffer


def save_buffer(buffer: ReplayBuffer, path: str | os.PathLike, *, meta: dict | None = None,
                chunk_rows: int = CHUNK_ROWS) -> Generation:
    """Save ``buffer`` (and ``meta``) as the next generation of the store at ``path``.

    A standalone dataset (the MPC demonstrations): one store, one buffer under ``buffer/``, the caller's
    ``meta`` (e.g. collection progress) committed in the same step, so they can never disagree.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100))
        >>> _ = rb.extend(TensorDict({"obs": torch.arange(10.0), "next": {"r": torch.ones(10)}}, [10]))
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = save_buffer(rb, d + "/dataset", meta={"episodes": 1})
        ...     fresh = ReplayBuffer(storage=LazyTensorStorage(100))
        ...     meta = load_buffer(fresh, d + "/dataset")
        >>> len(fresh), fresh[:3]["obs"].tolist(), meta["episodes"]
        (10, [0.0, 1.0, 2.0], 1)
    """
    files, buffer_meta = buffer_payload(buffer, "buffer", chunk_rows=chunk_rows)
    return CheckpointStore(path).save(files, meta=dict(meta or {}, buffer=buffer_meta))


def load_buffer(buffer: ReplayBuffer, path: str | os.PathLike) -> dict[str, Any]:
    """Fill ``buffer`` from the store at ``path`` (see :func:`save_buffer`); returns the caller's ``meta``."""
    path = Path(path)
    store = CheckpointStore(path)
    if not store.exists():
        raise FileNotFoundError(f"no saved buffer at {path}")
    generation = store.load()
    meta = dict(generation.meta)
    restore_buffer(buffer, generation, "buffer", meta.pop("buffer"))
    meta["generation"] = generation.name
    meta["manifest_sha256"] = generation.manifest_sha256
    return meta
