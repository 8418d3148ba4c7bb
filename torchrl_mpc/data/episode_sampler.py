"""Return-weighted episode sampling for behaviour cloning on the MPC demonstrations.

The MPC demonstrations vary in quality (some episodes rotate faster, some drop the object). BC samples
whole episodes in proportion to ``softmax(return / temperature)``, optionally only among the ``top_k``
best, and a uniformly random step inside the chosen episode. :class:`ReturnWeightedEpisodeSampler` is a
stock TorchRL ``Sampler``: plug it into ``ReplayBuffer(storage=..., sampler=...)``.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from torchrl_mpc.persistence.safe_io import read_json

__all__ = ["ReturnWeightedEpisodeSampler"]

_REDUCTIONS = ("last", "sum", "max", "mean")


def _key_to_json(key: NestedKey):
    return list(key) if isinstance(key, tuple) else key


def _key_from_json(key) -> NestedKey:
    return tuple(key) if isinstance(key, list) else key


class ReturnWeightedEpisodeSampler(Sampler):
    """Samples episodes with ``P(episode) = softmax(return / temperature)``, then a uniform step within.

    Episodes are identified by ``episode_key`` (an integer id per stored row) and scored from
    ``return_key``: with ``return_reduction="last"`` (default) the value at the episode's last stored row,
    which is the episode return for a running sum like ``RewardSum``'s ``("next", "episode_reward")``;
    ``"sum"`` sums a per-step reward such as ``("next", "reward")``; ``"max"`` / ``"mean"`` also work for a
    per-episode tag. Row order is storage order, so "last" assumes episodes were not partially
    overwritten (the BC buffer is written once).

    The per-episode table is computed from the storage on the first draw and recomputed after every write
    (the sampler's ``add``/``extend`` hooks) or when the storage length changes.

    Keyword Args:
        episode_key (NestedKey): per-row episode id. Defaults to ``("collector", "traj_ids")``.
        return_key (NestedKey): per-row return information. Defaults to ``("next", "episode_reward")``.
        return_reduction (str): ``"last"``, ``"sum"``, ``"max"`` or ``"mean"``. Defaults to ``"last"``.
        temperature (float): softmax temperature, > 0; large is near uniform, small near greedy.
            Defaults to ``1.0``.
        top_k (int, optional): restrict sampling to the ``top_k`` highest-return episodes (ties broken
            by storage order). Defaults to ``None`` (all episodes).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> # 3 episodes of 4 steps with returns 0, 1, 2 (a per-episode return tag on every row)
        >>> data = TensorDict({"episode": torch.arange(3).repeat_interleave(4),
        ...                    "ret": torch.arange(3.).repeat_interleave(4)}, [12])
        >>> sampler = ReturnWeightedEpisodeSampler(episode_key="episode", return_key="ret", temperature=1.0)
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100), sampler=sampler, batch_size=8)
        >>> _ = rb.extend(data)
        >>> ids, returns, probs = sampler.episode_probabilities(rb.storage)
        >>> torch.allclose(probs, torch.softmax(torch.tensor([0., 1., 2.]), 0))
        True
        >>> rb.sample()["episode"].shape
        torch.Size([8])
    """

    requires_shared_state = False

    def __init__(
        self,
        *,
        episode_key: NestedKey = ("collector", "traj_ids"),
        return_key: NestedKey = ("next", "episode_reward"),
        return_reduction: str = "last",
        temperature: float = 1.0,
        top_k: int | None = None,
    ):
        self.episode_key = episode_key
        self.return_key = return_key
        self._set_config(return_reduction, temperature, top_k)
        self._table = None
        self._table_len = -1

    def _set_config(self, return_reduction: str, temperature: float, top_k: int | None) -> None:
        if return_reduction not in _REDUCTIONS:
            raise ValueError(f"return_reduction must be one of {_REDUCTIONS}, got {return_reduction!r}")
        if not temperature > 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        if top_k is not None and (int(top_k) != top_k or top_k < 1):
            raise ValueError(f"top_k must be a positive integer or None, got {top_k}")
        self.return_reduction = return_reduction
        self.temperature = float(temperature)
        self.top_k = None if top_k is None else int(top_k)
        self._table = None

    # -- per-episode table -------------------------------------------------------------------
    @staticmethod
    def _read(storage: Storage, key: NestedKey, n: int) -> torch.Tensor:
        inner = getattr(storage, "_storage", None)
        try:
            value = inner.get(key)[:n]  # TensorStorage: read one column without indexing every key
        except (AttributeError, KeyError, TypeError):
            value = storage.get(slice(0, n)).get(key)
        return torch.as_tensor(value).reshape(n, -1)[:, 0]

    def _build_table(self, storage: Storage) -> dict:
        n = len(storage)
        if n == 0:
            raise RuntimeError("cannot sample from an empty storage")
        ids = self._read(storage, self.episode_key, n).long()
        values = self._read(storage, self.return_key, n).double()
        unique_ids, inverse = torch.unique(ids, return_inverse=True)
        num_episodes = unique_ids.numel()
        counts = torch.bincount(inverse, minlength=num_episodes)
        positions = torch.arange(n)
        if self.return_reduction == "last":
            last = torch.full((num_episodes,), -1, dtype=torch.long).scatter_reduce(
                0, inverse, positions, reduce="amax"
            )
            returns = values[last]
        elif self.return_reduction == "sum":
            returns = torch.zeros(num_episodes, dtype=values.dtype).index_add_(0, inverse, values)
        elif self.return_reduction == "mean":
            returns = torch.zeros(num_episodes, dtype=values.dtype).index_add_(0, inverse, values) / counts
        else:
            returns = torch.full((num_episodes,), -float("inf"), dtype=values.dtype).scatter_reduce(
                0, inverse, values, reduce="amax"
            )
        logits = returns / self.temperature
        if self.top_k is not None and self.top_k < num_episodes:
            # A stable sort keeps storage order among equal returns.
            keep = torch.sort(returns, descending=True, stable=True).indices[: self.top_k]
            masked = torch.full_like(logits, -float("inf"))
            masked[keep] = logits[keep]
            logits = masked
        probs = torch.softmax(logits, 0)
        order = torch.sort(inverse, stable=True).indices  # rows grouped by episode, storage order within
        starts = torch.cumsum(counts, 0) - counts
        return {"ids": unique_ids, "returns": returns, "probs": probs, "order": order,
                "starts": starts, "counts": counts}

    def _get_table(self, storage: Storage) -> dict:
        if self._table is None or self._table_len != len(storage):
            self._table = self._build_table(storage)
            self._table_len = len(storage)
        return self._table

    def episode_probabilities(self, storage: Storage) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(episode_ids, returns, probabilities)`` for the episodes in ``storage``, sorted by id."""
        table = self._get_table(storage)
        return table["ids"], table["returns"], table["probs"].float()

    # -- Sampler API -------------------------------------------------------------------------
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        table = self._get_table(storage)
        episodes = torch.multinomial(table["probs"], batch_size, replacement=True, generator=self._rng)
        counts = table["counts"][episodes]
        offsets = (torch.rand(batch_size, generator=self._rng, dtype=torch.double) * counts).long()
        offsets = torch.minimum(offsets, counts - 1)
        index = table["order"][table["starts"][episodes] + offsets]
        return index, {}

    def add(self, index: int) -> None:
        self._table = None

    def extend(self, index: torch.Tensor) -> None:
        self._table = None

    def _empty(self) -> None:
        self._table = None
        self._table_len = -1

    def state_dict(self) -> dict[str, Any]:
        return {
            "episode_key": self.episode_key,
            "return_key": self.return_key,
            "return_reduction": self.return_reduction,
            "temperature": self.temperature,
            "top_k": self.top_k,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.episode_key = state_dict["episode_key"]
        self.return_key = state_dict["return_key"]
        self._set_config(state_dict["return_reduction"], state_dict["temperature"], state_dict["top_k"])

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        state["episode_key"] = _key_to_json(state["episode_key"])
        state["return_key"] = _key_to_json(state["return_key"])
        (path / "sampler_metadata.json").write_text(json.dumps(state))

    def loads(self, path) -> None:
        state = read_json(Path(path) / "sampler_metadata.json", what="sampler state")  # errors name the file
        state["episode_key"] = _key_from_json(state["episode_key"])
        state["return_key"] = _key_from_json(state["return_key"])
        self.load_state_dict(state)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(episode_key={self.episode_key!r}, return_key={self.return_key!r}, "
            f"return_reduction={self.return_reduction!r}, temperature={self.temperature}, top_k={self.top_k})"
        )
