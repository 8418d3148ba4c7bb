"""The online phase's replay: every minibatch exactly 30 % from the fixed MPC buffer, 70 % from online data.

RLPD-style symmetric sampling: the offline MPC demonstrations keep anchoring the critics while the online
buffer grows. TorchRL's ``ReplayBufferEnsemble`` only gives the ratio in expectation. TorchRL's
``OfflineToOnlineReplayBuffer`` draws the same exact count (``round(f * B)`` offline rows; a test checks
both on the same data), but it tags no row with its source (the online loop logs the MPC share of what it
learns from) and it needs an offline dataset even at fraction 0 (the ablations without replay have none).
So :class:`MixedReplayBuffer` sits beside it, composing two stock ``ReplayBuffer`` objects
(``LazyTensorStorage`` / ``LazyMemmapStorage`` + ``RandomSampler``). The offline ratio is configurable; 0
turns offline replay off.
"""
from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

__all__ = ["MixedReplayBuffer", "OFFLINE", "ONLINE"]

#: Values of the per-row source tag.
ONLINE = 0
OFFLINE = 1


def _leaf_keys(td: TensorDictBase) -> set:
    return {k if isinstance(k, tuple) else (k,) for k in td.keys(include_nested=True, leaves_only=True)}


def _fmt(keys) -> list[str]:
    return sorted(".".join(k) for k in keys)


class MixedReplayBuffer:
    """A fixed offline buffer and a growing online buffer, sampled in an exact ratio with a source tag.

    ``sample(B)`` returns ``n_off = floor(offline_ratio * B + 0.5)`` rows from the offline buffer followed
    by ``B - n_off`` rows from the online buffer (uniform, with replacement, each from its own sampler),
    with an int64 ``source_key`` entry per row: :data:`OFFLINE` (1) or :data:`ONLINE` (0). The split is
    exact for every batch, not in expectation.

    Writes (:meth:`extend`) go to the online buffer only; the offline buffer is never modified. The online
    data must have exactly the offline buffer's keys (checked on every ``extend``, with a ``ValueError``
    that lists the differing keys): keys present on one side only would otherwise silently vanish from or
    break the merged batch. Use the same env, transforms and postprocs (e.g.
    :class:`~torchrl_mpc.data.AddNextAction`) for both.

    Before the online buffer holds ``min_online`` rows (default: the online share of the batch), batches
    are drawn 100 % from the offline buffer (tag 1 on every row), so learning can start on the MPC data
    while the first online transitions come in. With ``offline_ratio=0`` there is no offline fallback and
    sampling raises until enough online rows exist; :meth:`can_sample` tells which case holds.

    Args:
        offline_buffer (ReplayBuffer, optional): the MPC demonstrations, already filled. May be ``None``
            only with ``offline_ratio=0``; with ratio 0 an offline buffer that is given is kept (and saved)
            but never sampled.

    Keyword Args:
        online_buffer (ReplayBuffer, optional): where online data goes. Defaults to
            ``ReplayBuffer(storage=LazyTensorStorage(online_capacity), sampler=RandomSampler())``; pass a
            ``LazyMemmapStorage`` one for large runs on disk. Use plain ``ReplayBuffer`` on both sides:
            ``TensorDictReplayBuffer`` adds an ``index`` entry to samples.
        online_capacity (int): capacity of the default online buffer. Defaults to ``1_000_000`` (the paper).
        offline_ratio (float): offline share of each batch, in ``[0, 1)``. Defaults to ``0.3`` (the paper).
        batch_size (int): default batch size. Defaults to ``256`` (the paper).
        min_online (int, optional): online rows needed before mixing starts. Defaults to the online share
            of the batch being drawn.
        source_key (NestedKey): where the tag is written. Defaults to ``"source"``.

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
        >>> _ = rb.extend(batch(50))
        >>> rb.sample()["source"].tolist()  # exactly 3 offline + 7 online
        [1, 1, 1, 0, 0, 0, 0, 0, 0, 0]
        >>> len(rb.online_buffer), len(rb.offline_buffer)
        (50, 100)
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
        if online_buffer is None:
            if online_capacity < 1:
                raise ValueError(f"online_capacity must be >= 1, got {online_capacity}")
            online_buffer = ReplayBuffer(storage=LazyTensorStorage(online_capacity), sampler=RandomSampler())
        self._offline = offline_buffer
        self._online = online_buffer
        self.offline_ratio = float(offline_ratio)
        self.batch_size = int(batch_size)
        self.min_online = min_online
        self.source_key = source_key
        self._expected_keys = None

    # -- composition ---------------------------------------------------------------------------
    @property
    def offline_buffer(self) -> ReplayBuffer | None:
        """The fixed offline (MPC) buffer."""
        return self._offline

    @property
    def online_buffer(self) -> ReplayBuffer:
        """The online buffer that :meth:`extend` writes to."""
        return self._online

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

    def _offline_keys(self) -> set | None:
        if self._expected_keys is None and self._offline is not None and len(self._offline) > 0:
            self._expected_keys = _leaf_keys(self._offline[:1])
        return self._expected_keys

    def _check_keys(self, data: TensorDictBase) -> None:
        expected = self._offline_keys()
        if expected is None:
            if len(self._online) == 0:
                return
            expected = self._expected_keys = _leaf_keys(self._online[:1])
        got = _leaf_keys(data)
        if got != expected:
            raise ValueError(
                "online data must have exactly the offline buffer's keys; "
                f"missing from the online data: {_fmt(expected - got)}, "
                f"not in the offline buffer: {_fmt(got - expected)}"
            )

    # -- buffer API ------------------------------------------------------------------------------
    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Write ``data`` (a tensordict with a leading batch dim) to the online buffer; returns indices."""
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"MixedReplayBuffer.extend takes a TensorDict, got {type(data).__name__}")
        if data.batch_dims > 1:
            data = data.reshape(-1)  # [envs, T] collector batches -> rows
        self._check_keys(data)
        return self._online.extend(data)

    def sample(self, batch_size: int | None = None) -> TensorDictBase:
        """A ``[batch_size]`` batch: offline rows first, then online rows, tagged in ``source_key``."""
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
        parts, tags = [], []
        if n_offline:
            parts.append(self._offline.sample(n_offline))
            tags.append(torch.full((n_offline,), OFFLINE, dtype=torch.long))
        if n_online:
            parts.append(self._online.sample(n_online))
            tags.append(torch.full((n_online,), ONLINE, dtype=torch.long))
        if len(parts) == 1:
            out = parts[0]
        else:
            try:
                out = torch.cat(parts, 0)
            except (KeyError, RuntimeError) as err:
                off, on = _leaf_keys(parts[0]), _leaf_keys(parts[1])
                raise ValueError(
                    f"offline and online samples differ (offline only: {_fmt(off - on)}, online only: "
                    f"{_fmt(on - off)}); use plain ReplayBuffer on both sides with the same data layout"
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
        }

    def _load_config(self, config: dict) -> None:
        self.offline_ratio = float(config["offline_ratio"])
        self.batch_size = int(config["batch_size"])
        self.min_online = config["min_online"]
        key = config["source_key"]
        self.source_key = tuple(key) if isinstance(key, list) else key
        self._expected_keys = None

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
