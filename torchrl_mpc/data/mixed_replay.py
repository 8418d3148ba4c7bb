"""The online phase's replay: every minibatch exactly 30 % from the fixed MPC buffer, 70 % from online data.

RLPD-style symmetric sampling: the offline MPC demonstrations keep anchoring the critics while the online
buffer grows. TorchRL's ``ReplayBufferEnsemble`` only gives the ratio in expectation. TorchRL's
``OfflineToOnlineReplayBuffer`` draws the same exact count (``round(f * B)`` offline rows; a test checks
both on the same data), but it tags no row with its source (the online loop logs the MPC share of what it
learns from) and it needs an offline dataset even at fraction 0 (the ablations without replay have none).
So :class:`MixedReplayBuffer` sits beside it, composing two stock ``ReplayBuffer`` objects
(``LazyTensorStorage`` / ``LazyMemmapStorage`` + ``RandomSampler``). The offline ratio is configurable; 0
turns offline replay off.

A merged minibatch can only hold the keys both sides hold (TorchRL drops a key that one member lacks
without a word), so the buffer fixes its stored keys once, the offline buffer's by default, and takes a
collector's batches as they come: extra entries (the collector's ``traj_ids``, the actor's ``loc`` and
``scale``, the mixture's ``weights_version``...) are not stored, a missing one is an error naming it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

__all__ = ["MixedReplayBuffer", "OFFLINE", "ONLINE"]

#: Values of the per-row source tag.
ONLINE = 0
OFFLINE = 1


def _as_tuple(key) -> tuple:
    if isinstance(key, str):
        return (key,)
    if isinstance(key, tuple) and key and all(isinstance(part, str) for part in key):
        return key
    raise TypeError(f"a key must be a string or a tuple of strings, got {key!r}")


def _leaf_keys(td: TensorDictBase) -> set:
    return {_as_tuple(k) for k in td.keys(include_nested=True, leaves_only=True)}


def _fmt(keys) -> list[str]:
    return sorted(".".join(k) for k in keys)


def _layout(td: TensorDictBase, keys) -> dict:
    """``{leaf key: (per-row shape, dtype)}`` of ``keys`` in ``td``."""
    return {key: (td.get(key).shape[td.batch_dims:], td.get(key).dtype) for key in keys}


def _on_device(buffer: ReplayBuffer, device: torch.device) -> ReplayBuffer:
    """``buffer`` if its storage is on ``device`` already, else a copy of its rows on a ``LazyTensorStorage`` there."""
    storage = buffer.storage
    if torch.device(getattr(storage, "device", "cpu")) == device:
        return buffer
    sampler = getattr(buffer, "_sampler", None)
    if type(sampler) is not RandomSampler:
        raise ValueError(f"device={str(device)!r} copies the offline buffer onto the device with a RandomSampler, but "
                         f"it samples with {type(sampler).__name__}: build it on the device yourself")
    n = len(buffer)
    copy = ReplayBuffer(storage=LazyTensorStorage(max(n, 1), device=device), sampler=RandomSampler())
    if n:
        copy.extend(buffer[:n])
    return copy


class MixedReplayBuffer:
    """A fixed offline buffer and a growing online buffer, sampled in an exact ratio with a source tag.

    ``sample(B)`` returns ``n_off = floor(offline_ratio * B + 0.5)`` rows from the offline buffer followed
    by ``B - n_off`` rows from the online buffer (uniform, with replacement, each from its own sampler),
    with an int64 ``source_key`` entry per row: :data:`OFFLINE` (1) or :data:`ONLINE` (0). The split is
    exact for every batch, not in expectation.

    Writes (:meth:`extend`) go to the online buffer only; the offline buffer is never modified.

    Stored keys. A merged batch holds exactly :attr:`stored_keys`, fixed once: the leaf keys of ``keys``
    when given, else the leaf keys of the offline buffer, else (no offline buffer) those of the first
    batch written. :meth:`extend` takes any tensordict that holds them, e.g. a
    ``torchrl.collectors.Collector`` or :class:`~torchrl_mpc.collectors.ScaffoldedCollector` batch as
    it comes: entries outside the stored keys (``("collector", "traj_ids")``, ``loc``, ``scale``,
    ``action_log_prob``, ``weights_version``, ...) are not stored. A stored key that the data lacks, or
    holds with another per-row shape or dtype, is a ``ValueError`` naming it, before anything is written;
    so is a declared key that the offline buffer lacks. No key is ever present on one side only, which
    TorchRL would silently drop from the merged batch. Run the same postprocs on both sources (e.g.
    :class:`~torchrl_mpc.data.AddNextAction`, which writes the ``("next", "action")`` Soft-SARSA needs).

    Before the online buffer holds ``min_online`` rows (default: the online share of the batch), batches
    are drawn 100 % from the offline buffer (tag 1 on every row), so learning can start on the MPC data
    while the first online transitions come in. With ``offline_ratio=0`` there is no offline fallback and
    sampling raises until enough online rows exist; :meth:`can_sample` tells which case holds.

    Args:
        offline_buffer (ReplayBuffer, optional): the MPC demonstrations, already filled. May be ``None``
            only with ``offline_ratio=0``; with ratio 0 an offline buffer that is given is kept (and saved)
            but never sampled (it still fixes the stored keys).

    Keyword Args:
        online_buffer (ReplayBuffer, optional): where online data goes. Defaults to
            ``ReplayBuffer(storage=LazyTensorStorage(online_capacity), sampler=RandomSampler())``; pass a
            ``LazyMemmapStorage`` one for large runs on disk. Plain ``ReplayBuffer`` objects on both sides
            are simplest: a ``TensorDictReplayBuffer`` stores its own ``index`` entry in every row (then
            declare ``keys``).
        online_capacity (int): capacity of the default online buffer. Defaults to ``1_000_000`` (the paper).
        offline_ratio (float): offline share of each batch, in ``[0, 1)``. Defaults to ``0.3`` (the paper).
        batch_size (int): default batch size. Defaults to ``256`` (the paper).
        min_online (int, optional): online rows needed before mixing starts. Defaults to the online share
            of the batch being drawn.
        source_key (NestedKey): where the tag is written. Defaults to ``"source"``.
        keys (sequence of NestedKey, optional): the keys to store (a sub-tensordict key stands for its
            leaves), e.g. :data:`torchrl_mpc.keys.TRANSITION_KEYS`. Declare them when the offline buffer
            holds more than the learner needs, or when there is no offline buffer and the online data
            should still hold a fixed set. Defaults to ``None``: the offline buffer's keys.
        device (torch.device or str, optional): keep every row on this device, e.g. a CUDA learner's: the
            default online buffer's ``LazyTensorStorage`` is built there, and the offline buffer's rows are
            copied once onto a ``LazyTensorStorage`` there (a new ``ReplayBuffer`` with a ``RandomSampler``,
            which :attr:`offline_buffer` then is; its source is left as it was). :meth:`sample` then draws the
            indices, gathers the rows and writes the tags on the device, so a GPU learner's batch is never
            copied from the host; :meth:`extend` copies collected (CPU) batches over. Checkpoints hold the
            rows as CPU tensors whatever the device (:func:`~torchrl_mpc.persistence.buffer_payload`). Not with
            ``online_buffer`` (build its storage on the device yourself). Defaults to ``None``: the storages as
            given (the default online one on CPU, as the paper's CPU learner has it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> def batch(n):
        ...     return TensorDict({"observation": torch.randn(n, 3), "action": torch.rand(n, 2)}, [n])
        >>> offline = ReplayBuffer(storage=LazyTensorStorage(1000))
        >>> _ = offline.extend(batch(100))
        >>> rb = MixedReplayBuffer(offline, online_capacity=1000, offline_ratio=0.3, batch_size=10)
        >>> rb.sample()["source"].tolist()  # no online data yet: all offline
        [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]
        >>> collected = batch(50).update({"loc": torch.zeros(50, 2), "collector": {"traj_ids": torch.zeros(50)}})
        >>> _ = rb.extend(collected)  # a collector batch as it comes: its extra entries are not stored
        >>> sample = rb.sample()
        >>> sample["source"].tolist()  # exactly 3 offline + 7 online
        [1, 1, 1, 0, 0, 0, 0, 0, 0, 0]
        >>> sorted(sample.keys()), rb.stored_keys
        (['action', 'observation', 'source'], ['action', 'observation'])
        >>> len(rb.online_buffer), len(rb.offline_buffer)
        (50, 100)
        >>> try:
        ...     rb.extend(batch(5).exclude("action"))
        ... except ValueError as error:
        ...     print(str(error).split(";")[0])
        the data lacks stored keys ['action']
    """

    def __init__(
        self,
        offline_buffer: ReplayBuffer | None,
        *,
        online_buffer: ReplayBuffer | None = None,
        online_capacity: int = 1_000_000,
        offline_ratio: float = 0.3,
        batch_size: int = 256,
        min_online: int | None = None,
        source_key: NestedKey = "source",
        keys: Sequence[NestedKey] | None = None,
        device: torch.device | str | None = None,
    ):
        if not isinstance(offline_ratio, (int, float)) or not 0.0 <= offline_ratio < 1.0:
            raise ValueError(f"offline_ratio must lie in [0, 1) (0 disables offline replay), got {offline_ratio!r}")
        if offline_ratio > 0 and offline_buffer is None:
            raise ValueError(f"offline_ratio={offline_ratio} needs an offline_buffer (None is allowed only with ratio 0)")
        if offline_buffer is not None and offline_ratio > 0 and len(offline_buffer) == 0:
            raise ValueError("the offline buffer is empty: fill it with the MPC demonstrations first")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if min_online is not None and min_online < 1:
            raise ValueError(f"min_online must be >= 1 or None, got {min_online}")
        if device is not None:
            device = torch.device(device)
            if online_buffer is not None:
                raise ValueError(f"device={str(device)!r} builds the online buffer on that device: give online_buffer "
                                 "or device, not both (a given buffer's storage is where it was built)")
            if offline_buffer is not None:
                offline_buffer = _on_device(offline_buffer, device)
        if online_buffer is None:
            if online_capacity < 1:
                raise ValueError(f"online_capacity must be >= 1, got {online_capacity}")
            storage = LazyTensorStorage(online_capacity) if device is None else LazyTensorStorage(online_capacity,
                                                                                                   device=device)
            online_buffer = ReplayBuffer(storage=storage, sampler=RandomSampler())
        self.device = device
        self._offline = offline_buffer
        self._online = online_buffer
        self.offline_ratio = float(offline_ratio)
        self.batch_size = int(batch_size)
        self.min_online = min_online
        self.source_key = source_key
        self._declared = self._declare(keys)
        self._stored = None  # {leaf key: (per-row shape, dtype)} once known
        self._reference()  # a declared key that the offline buffer lacks fails here, not at the first extend

    @staticmethod
    def _declare(keys) -> tuple | None:
        if keys is None:
            return None
        if isinstance(keys, str):
            raise TypeError(f"keys is a sequence of keys, e.g. [{keys!r}], got the string {keys!r}")
        declared = tuple(dict.fromkeys(_as_tuple(k) for k in keys))
        if not declared:
            raise ValueError("keys must name at least one key, or be None (the offline buffer's keys)")
        return declared

    # -- composition ---------------------------------------------------------------------------
    @property
    def offline_buffer(self) -> ReplayBuffer | None:
        """The fixed offline (MPC) buffer."""
        return self._offline

    @property
    def online_buffer(self) -> ReplayBuffer:
        """The online buffer that :meth:`extend` writes to."""
        return self._online

    @property
    def stored_keys(self) -> list[NestedKey] | None:
        """The leaf keys every stored row and every sample holds (sorted; ``None`` until known: no offline
        buffer, no declared keys and nothing written yet). The source tag is added to samples on top."""
        stored = self._reference()
        if stored is None:
            return None
        return sorted((k[0] if len(k) == 1 else k for k in stored), key=lambda k: (isinstance(k, tuple), k))

    def split(self, batch_size: int | None = None) -> tuple[int, int]:
        """``(n_offline, n_online)`` of a mixed batch: ``n_offline = floor(ratio * B + 0.5)``."""
        batch_size = self.batch_size if batch_size is None else int(batch_size)
        n_offline = int(math.floor(self.offline_ratio * batch_size + 0.5))
        return n_offline, batch_size - n_offline

    def _min_online(self, batch_size: int) -> int:
        return max(self.split(batch_size)[1], 1) if self.min_online is None else self.min_online

    def is_mixing(self, batch_size: int | None = None) -> bool:
        """Whether :meth:`sample` draws online rows now (False: offline-only warm-up, or not ready)."""
        batch_size = self.batch_size if batch_size is None else batch_size
        return len(self._online) >= self._min_online(batch_size)

    def can_sample(self, batch_size: int | None = None) -> bool:
        """Whether :meth:`sample` would return a batch (rather than raise) now."""
        return self.is_mixing(batch_size) or (self.offline_ratio > 0 and len(self._offline) > 0)

    def _select(self, data: TensorDictBase, source: str) -> dict:
        """The stored layout as ``data`` holds it: the declared keys' leaves, or all its leaves."""
        if self._declared is None:
            return _layout(data, _leaf_keys(data))
        missing = [k for k in self._declared if k not in data.keys(include_nested=True)]
        if missing:
            raise ValueError(f"the {source} lacks declared keys {_fmt(missing)}; it holds {_fmt(_leaf_keys(data))}")
        return _layout(data, _leaf_keys(data.select(*self._declared)))

    def _reference(self) -> dict | None:
        """The stored layout: from the offline buffer when there is one, else from the online rows."""
        if self._stored is None:
            if self._offline is not None and len(self._offline) > 0:
                self._stored = self._select(self._offline[:1], "offline buffer")
            elif len(self._online) > 0:
                self._stored = self._select(self._online[:1], "online buffer")
        return self._stored

    def _check(self, data: TensorDictBase, stored: dict) -> None:
        have = _leaf_keys(data)
        missing = [k for k in stored if k not in have]
        if missing:
            origin = "declared" if self._declared is not None else (
                "the offline buffer's" if self._offline is not None else "the first batch's")
            raise ValueError(
                f"the data lacks stored keys {_fmt(missing)}; the replay stores {origin} keys {_fmt(stored)} "
                "(write them before extend, e.g. AddNextAction for ('next', 'action') and next_action_valid)"
            )
        wrong = {k: (data.get(k).shape[data.batch_dims:], data.get(k).dtype) for k in stored}
        wrong = {k: v for k, v in wrong.items() if v != stored[k]}
        if wrong:
            detail = ", ".join(f"{'.'.join(k)}: {tuple(v[0])} {v[1]} (stored: {tuple(stored[k][0])} {stored[k][1]})"
                               for k, v in sorted(wrong.items()))
            raise ValueError(f"the data holds stored keys with another per-row shape or dtype: {detail}")

    # -- buffer API ------------------------------------------------------------------------------
    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Write the stored keys of ``data`` (a tensordict with a leading batch dim, e.g. a collector batch
        as it comes) to the online buffer; returns indices. Other entries of ``data`` are not stored."""
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"MixedReplayBuffer.extend takes a TensorDict, got {type(data).__name__}")
        if data.batch_dims > 1:
            data = data.reshape(-1)  # [envs, T] collector batches -> rows
        stored = self._reference()
        if stored is None:  # no offline buffer and nothing written yet: this batch fixes the keys
            stored = self._select(data, "data")
        self._check(data, stored)
        index = self._online.extend(data.select(*stored))
        self._stored = stored
        return index

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """A ``[batch_size]`` batch of the stored keys: offline rows first, then online rows, tagged in
        ``source_key``."""
        batch_size = self.batch_size if batch_size is None else int(batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        n_offline, n_online = self.split(batch_size)
        if not self.is_mixing(batch_size):
            if self.offline_ratio == 0 or self._offline is None:
                raise RuntimeError(
                    f"the online buffer holds {len(self._online)} rows, {self._min_online(batch_size)} needed, "
                    f"and offline_ratio=0 has no offline fallback: collect more before sampling"
                )
            n_offline, n_online = batch_size, 0
        stored = self._reference()
        parts, tags = [], []
        # Both sides are cut to the stored keys: with declared keys the offline buffer may hold more (for
        # instance the "index" entry of a TensorDictReplayBuffer).
        # The tags are made where the rows are (the default device for a CPU storage, as before).
        if n_offline:
            parts.append(self._offline.sample(n_offline).select(*stored))
            tags.append(torch.full((n_offline,), OFFLINE, dtype=torch.long, device=parts[-1].device))
        if n_online:
            parts.append(self._online.sample(n_online).select(*stored))
            tags.append(torch.full((n_online,), ONLINE, dtype=torch.long, device=parts[-1].device))
        if len(parts) == 1:
            out = parts[0]
        else:
            try:
                out = torch.cat(parts, 0)
            except (KeyError, RuntimeError) as err:
                off, on = (_layout(part, stored.keys() & _leaf_keys(part)) for part in parts)
                differ = _fmt(k for k in stored if off.get(k) != on.get(k))
                raise ValueError(
                    f"offline and online samples differ at {differ}: the online buffer was filled outside extend "
                    "or loaded from another layout"
                ) from err
        out.set(self.source_key, torch.cat(tags) if len(tags) > 1 else tags[0])
        return out

    def __len__(self) -> int:
        """Rows held in total (offline + online)."""
        return len(self._online) + (len(self._offline) if self._offline is not None else 0)

    def __repr__(self) -> str:
        n_off = len(self._offline) if self._offline is not None else None
        return (
            f"{type(self).__name__}(offline_ratio={self.offline_ratio}, batch_size={self.batch_size}, "
            f"offline_rows={n_off}, online_rows={len(self._online)})"
        )

    # -- persistence -------------------------------------------------------------------------------
    def _config(self) -> dict:
        return {
            "offline_ratio": self.offline_ratio,
            "batch_size": self.batch_size,
            "min_online": self.min_online,
            "source_key": list(self.source_key) if isinstance(self.source_key, tuple) else self.source_key,
            "has_offline": self._offline is not None,
            "keys": None if self._declared is None else [list(k) for k in self._declared],
        }

    def _load_config(self, config: dict) -> None:
        self.offline_ratio = float(config["offline_ratio"])
        self.batch_size = int(config["batch_size"])
        self.min_online = config["min_online"]
        key = config["source_key"]
        self.source_key = tuple(key) if isinstance(key, list) else key
        if "keys" in config:  # saved before the stored keys could be declared: keep this buffer's
            self._declared = None if config["keys"] is None else tuple(tuple(k) for k in config["keys"])
        self._stored = None

    def state_dict(self) -> dict[str, Any]:
        """Both buffers' state dicts (contents included) and the mixing settings."""
        return {
            "config": self._config(),
            "online": self._online.state_dict(),
            "offline": self._offline.state_dict() if self._offline is not None else None,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._load_config(state_dict["config"])
        self._online.load_state_dict(state_dict["online"])
        if state_dict["offline"] is not None:
            if self._offline is None:
                raise ValueError("the state has an offline buffer but this MixedReplayBuffer has none")
            self._offline.load_state_dict(state_dict["offline"])

    def dumps(self, path) -> None:
        """Save both buffers' filled rows and the settings as the next generation of a store at ``path``.

        The format is tensors plus JSON (:func:`~torchrl_mpc.persistence.buffer_payload`): loading it never
        unpickles. A training run checkpoints only the online side (the offline buffer is a fixed
        dataset it references); this saves both, for a buffer passed around on its own.
        """
        from torchrl_mpc.persistence.buffer_io import buffer_payload
        from torchrl_mpc.persistence.generations import CheckpointStore

        files, meta = buffer_payload(self._online, "online")
        meta = dict(config=self._config(), online=meta)
        if self._offline is not None:
            offline_files, meta["offline"] = buffer_payload(self._offline, "offline")
            files.update(offline_files)
        CheckpointStore(path).save(files, meta=meta)

    def loads(self, path) -> None:
        """Load a :meth:`dumps` store into this buffer's (compatible, freshly built, empty) buffers."""
        from torchrl_mpc.persistence.buffer_io import restore_buffer
        from torchrl_mpc.persistence.generations import CheckpointStore

        generation = CheckpointStore(path).load()
        meta = generation.meta
        if meta["config"]["has_offline"] and self._offline is None:
            raise ValueError(f"{path} holds an offline buffer but this MixedReplayBuffer has none")
        restore_buffer(self._online, generation, "online", meta["online"])
        if meta["config"]["has_offline"]:
            restore_buffer(self._offline, generation, "offline", meta["offline"])
        self._load_config(meta["config"])
