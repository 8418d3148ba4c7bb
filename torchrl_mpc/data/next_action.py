"""The recorded next action, for the Soft-SARSA backup: ``("next", "action")`` plus a validity mask.

Soft-SARSA (:class:`~torchrl_mpc.objectives.SoftSARSALoss`) bootstraps from ``Q(s', a'_demo)`` with the
action the MPC actually took at ``s'``. A single transition does not carry that action, so it is read off
the trajectory before the data goes into the replay buffer: run :class:`AddNextAction` as the collector's
``postproc`` (or call :func:`add_next_action` on each trajectory batch before ``rb.extend``). It must see
whole trajectory batches, so it is not a sample-time replay-buffer transform.

Apply it to the online data as well, so that the offline and online buffers hold the same keys (the mixed
replay insists on that); online SAC ignores both keys.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

__all__ = ["AddNextAction", "add_next_action"]


def _flag(tensordict: TensorDictBase, key: NestedKey, batch_shape: torch.Size) -> torch.Tensor | None:
    value = tensordict.get(key, default=None)
    if value is None:
        return None
    value = value.bool()
    if value.shape != batch_shape:
        value = value.reshape(batch_shape)  # [*B, 1] -> [*B]
    return value


def add_next_action(
    tensordict: TensorDictBase,
    *,
    action_key: NestedKey = "action",
    next_action_key: NestedKey = ("next", "action"),
    valid_key: NestedKey = "next_action_valid",
    done_keys: tuple[NestedKey, ...] = (("next", "done"), ("next", "terminated"), ("next", "truncated")),
    traj_key: NestedKey | None = ("collector", "traj_ids"),
    time_dim: int = -1,
) -> TensorDictBase:
    """Write the next step's action and a mask of where it is real, in place; returns ``tensordict``.

    ``next_action[t] = action[t + 1]`` along the time dimension of the batch. ``valid[t]`` is true unless
    step ``t`` ended its episode (any of ``done_keys`` true: termination or truncation), ``t`` is the
    last step of the batch (the next action is in the next batch, unknown here), or the trajectory id
    changes between ``t`` and ``t + 1`` (when ``traj_key`` is present). Where invalid, the next action is
    written as zeros.

    Args:
        tensordict: a trajectory batch, e.g. a collector output of batch size ``[T]`` or ``[envs, T]``.

    Keyword Args:
        action_key: the action entry. Defaults to ``"action"``.
        next_action_key: where the next action is written. Defaults to ``("next", "action")``.
        valid_key: where the boolean mask (batch shape) is written. Defaults to ``"next_action_valid"``.
        done_keys: end-of-episode flags; those present are OR-ed. Defaults to ``("next", "done")``,
            ``("next", "terminated")``, ``("next", "truncated")``.
        traj_key: trajectory ids, used when present. Defaults to ``("collector", "traj_ids")``.
        time_dim: the time dimension among the batch dims. Defaults to ``-1`` (TorchRL collectors
            put time last).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = TensorDict({
        ...     "action": torch.arange(5.).unsqueeze(-1),
        ...     "next": {"done": torch.tensor([[False], [True], [False], [False], [False]])},
        ... }, [5])
        >>> td = add_next_action(td)
        >>> td["next", "action"].squeeze(-1)
        tensor([1., 0., 3., 4., 0.])
        >>> td["next_action_valid"]
        tensor([ True, False,  True,  True, False])
    """
    batch_shape = tensordict.batch_size
    if len(batch_shape) == 0:
        raise ValueError("add_next_action needs a trajectory batch with a time dimension, got batch_size=[]")
    dim = time_dim % len(batch_shape)
    length = batch_shape[dim]
    action = tensordict.get(action_key)
    # Shift along the time dim of the action tensor (batch dims come first, so the index carries over).
    shifted = torch.cat([action.narrow(dim, 1, length - 1), torch.zeros_like(action.narrow(dim, 0, 1))], dim)
    valid = torch.ones(batch_shape, dtype=torch.bool, device=action.device)
    valid.narrow(dim, length - 1, 1).fill_(False)
    found = False
    for key in done_keys:
        flag = _flag(tensordict, key, batch_shape)
        if flag is not None:
            valid &= ~flag
            found = True
    if not found:
        raise KeyError(f"none of the done keys {done_keys} is in the tensordict; pass done_keys=...")
    if traj_key is not None:
        traj = tensordict.get(traj_key, default=None)
        if traj is not None:
            traj = traj.reshape(batch_shape)
            same = traj.narrow(dim, 0, length - 1) == traj.narrow(dim, 1, length - 1)
            valid.narrow(dim, 0, length - 1).logical_and_(same)
    mask = valid.reshape(*batch_shape, *([1] * (action.dim() - len(batch_shape))))
    tensordict.set(next_action_key, torch.where(mask, shifted, torch.zeros((), dtype=action.dtype)))
    tensordict.set(valid_key, valid)
    return tensordict


class AddNextAction(nn.Module):
    """Collector ``postproc`` that adds ``("next", "action")`` and ``"next_action_valid"`` to each batch.

    A thin module around :func:`add_next_action` (same keyword arguments), in the style of TorchRL's
    ``MultiStep`` postproc: ``Collector(env, policy, ..., postproc=AddNextAction())``. The last step of
    every collector batch is marked invalid (its next action falls in the next batch), so a collector
    with short batches loses one Soft-SARSA row per batch and env; episode ends are masked regardless.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> post = AddNextAction()
        >>> td = TensorDict({"action": torch.randn(2, 4, 3),
        ...                  "next": {"done": torch.zeros(2, 4, 1, dtype=torch.bool)}}, [2, 4])
        >>> post(td)["next_action_valid"]
        tensor([[ True,  True,  True, False],
                [ True,  True,  True, False]])
    """

    def __init__(
        self,
        *,
        action_key: NestedKey = "action",
        next_action_key: NestedKey = ("next", "action"),
        valid_key: NestedKey = "next_action_valid",
        done_keys: tuple[NestedKey, ...] = (("next", "done"), ("next", "terminated"), ("next", "truncated")),
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        time_dim: int = -1,
    ):
        super().__init__()
        self.kwargs = dict(
            action_key=action_key,
            next_action_key=next_action_key,
            valid_key=valid_key,
            done_keys=tuple(done_keys),
            traj_key=traj_key,
            time_dim=time_dim,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return add_next_action(tensordict, **self.kwargs)
