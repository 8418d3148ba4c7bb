"""What the losses that train the critic ensemble share: functional critic calls, targets, Polyak updates.

:class:`EnsembleCriticLoss` is the base of :class:`~torchrl_mpc.objectives.EnsembleSACLoss` (online SAC)
and :class:`~torchrl_mpc.objectives.SoftSARSALoss` (critic pretraining). It owns the ensemble's
parameters and target parameters as TorchRL's ``LossModule`` does (``qvalue_network_params``,
``target_qvalue_network_params``), evaluates all members with one batched matmul per layer through
:meth:`~torchrl_mpc.modules.EnsembleMLP.forward_members`, calls the actor without TensorDict overhead
when it is a ``make_actor`` actor, and updates the targets in one fused ``_foreach_lerp_``.

Examples:
    >>> from tensordict import TensorDict
    >>> reduce_loss(torch.tensor([1.0, 2.0, 3.0]), "mean"), reduce_loss(torch.tensor([1.0, 2.0]), "none").shape
    (tensor(2.), torch.Size([2]))
    >>> get_entry(TensorDict({"next": {"reward": torch.ones(2, 1)}}, [2]), next_key("reward")).shape
    torch.Size([2, 1])
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.modules import TanhNormal
from torchrl.objectives import LossModule

from torchrl_mpc.modules.critic import EnsembleMLP

__all__ = ["EnsembleCriticLoss", "REDUCTIONS", "get_entry", "next_key", "reduce_loss"]

REDUCTIONS = ("mean", "sum", "none")  # every loss's reduction, as in TorchRL


def next_key(key: NestedKey) -> tuple:
    """``("next", *key)``: where a key's next-step value lives."""
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def get_entry(tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
    """``tensordict[key]``, or a KeyError naming the missing entry."""
    value = tensordict.get(key, default=None)
    if value is None:
        raise KeyError(f"the loss needs the entry {key!r}, which the input tensordict does not have")
    return value


def reduce_loss(value: torch.Tensor, reduction: str) -> torch.Tensor:
    """``mean``, ``sum`` or ``none`` (the per-sample losses as they are)."""
    if reduction == "mean":
        return value.mean()
    if reduction == "sum":
        return value.sum()
    return value


def _find_ensemble(module: TensorDictModule) -> tuple[EnsembleMLP, tuple[str, ...]]:
    """The EnsembleMLP inside ``module`` and its key path in ``TensorDict.from_module(module)``."""
    for name, sub in module.named_modules():
        if isinstance(sub, EnsembleMLP):
            return sub, tuple(name.split(".")) if name else ()
    raise ValueError(
        f"qvalue_network must contain a torchrl_mpc EnsembleMLP (build it with make_critic); "
        f"got {type(module).__name__}"
    )


class EnsembleCriticLoss(LossModule):
    """What the losses that train the ensemble critic share: functional critic calls and the target update."""

    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def _init_critic_access(self, qvalue_network: TensorDictModule) -> None:
        ensemble, self._param_path = _find_ensemble(qvalue_network)
        # Plain references, not submodules: the parameters are registered once, in *_params.
        self.__dict__["_ensemble"] = ensemble
        self.num_qvalue_nets = self._ensemble.ensemble_size
        self._critic_in_keys = list(qvalue_network.in_keys)

    def _param_dict(self, target: bool) -> dict[str, torch.Tensor]:
        # Cached name -> tensor views of the (target) parameters; LossModule._apply drops "_cache*"
        # attributes, so a device move rebuilds them. load_state_dict copies in place: still valid.
        name = "_cache_target_params" if target else "_cache_params"
        cached = self.__dict__.get(name)
        if cached is None:
            source = self.target_qvalue_network_params if target else self.qvalue_network_params
            if self._param_path:
                source = source.get(self._param_path)
            cached = self.__dict__[name] = dict(source.items())
        return cached

    def _critic_params(self, *, target: bool = False, detach: bool = False,
                       members: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        params = self._param_dict(target)
        if detach:
            params = {k: v.detach() for k, v in params.items()}
        if members is not None:
            params = {k: v[members] for k, v in params.items()}
        return params

    def _draw_members(self) -> torch.Tensor:
        """``sub_sample_len`` distinct members at random, for a target.

        On CPU ``torch.randperm`` from the CPU generator, as always. On an accelerator the draw stays on the
        device (uniform keys, sorted): an index made on the host would be copied over at every update, a
        copy that waits for the device, and inside a CUDA graph a host draw would be frozen at its captured
        value (the graph replays the device's random generator, not the host's).
        """
        device = next(iter(self._param_dict(False).values())).device
        if device.type == "cpu":
            return torch.randperm(self.num_qvalue_nets)[: self.sub_sample_len]
        return torch.rand(self.num_qvalue_nets, device=device).argsort()[: self.sub_sample_len]

    def _critic_input(self, tensordict: TensorDictBase, action: torch.Tensor, *, next: bool,
                      blocks: bool = False) -> torch.Tensor | list[torch.Tensor]:
        """Critic input rows ``[N, in]``: the critic's in_keys, with ``action`` at the action key (``blocks``: the
        list of their column blocks, for :meth:`~torchrl_mpc.modules.EnsembleMLP.forward_members`)."""
        action_key = self.tensor_keys.action
        if action_key not in self._critic_in_keys:
            raise ValueError(
                f"the critic's in_keys {self._critic_in_keys} do not contain the loss's action key "
                f"{action_key!r}; rename the critic's in_keys or call set_keys(action=...)"
            )
        parts = []
        for key in self._critic_in_keys:
            value = action if key == action_key else get_entry(tensordict, next_key(key) if next else key)
            parts.append(value.reshape(-1, value.shape[-1]))
        if blocks:
            return parts
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]

    def _init_actor_access(self, actor_network: TensorDictModule) -> None:
        """Find the module that maps observations to ``(loc, scale)``, to call it without TensorDict overhead."""
        dist_module = actor_network.module[-1] if hasattr(actor_network, "module") else None
        dist_class = getattr(dist_module, "distribution_class", None)
        dist_kwargs = getattr(dist_module, "distribution_kwargs", {}) or {}
        if not (isinstance(dist_class, type) and issubclass(dist_class, TanhNormal)
                and float(dist_kwargs.get("low", -1.0)) == -1.0 and float(dist_kwargs.get("high", 1.0)) == 1.0
                and not dist_kwargs.get("tanh_loc", False)):
            raise ValueError(
                "the actor must be a ProbabilisticActor with TanhNormal(low=-1, high=1, tanh_loc=False), "
                f"as built by make_actor; got distribution {dist_class} with {dist_kwargs}"
            )
        params_module = actor_network.module[0] if len(actor_network.module) == 2 else None
        direct = (
            isinstance(params_module, TensorDictModule)
            and [str(k) for k in params_module.out_keys] == ["loc", "scale"]
            and list(dist_module.in_keys) == ["loc", "scale"]
        )
        self.__dict__["_actor_params_module"] = params_module.module if direct else None
        self._actor_in_keys = list(params_module.in_keys) if direct else list(actor_network.in_keys)

    def _policy_params(self, tensordict: TensorDictBase, *, next: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Flat ``(loc, scale)`` of the policy at ``s`` (or ``s'`` with ``next=True``)."""
        keys = [next_key(k) for k in self._actor_in_keys] if next else self._actor_in_keys
        if self._actor_params_module is not None:
            inputs = [get_entry(tensordict, k) for k in keys]
            loc, scale = self._actor_params_module(*[x.reshape(-1, x.shape[-1]) for x in inputs])
            return loc, scale
        src = tensordict.get("next") if next else tensordict
        params = self.actor_network.get_dist_params(src.select(*self.actor_network.in_keys).reshape(-1))
        return params.get("loc"), params.get("scale")

    @torch.no_grad()
    def update_target_params(self, tau: float | None = None) -> None:
        """Polyak update of the target critics: ``target <- (1 - tau) * target + tau * online``.

        Call once after each optimiser step. Equivalent to ``torchrl.objectives.SoftUpdate(loss,
        tau=tau).step()`` (which also works on this loss) in one fused ``_foreach_lerp_``.

        Args:
            tau (float, optional): defaults to the loss's ``tau``.
        """
        tau = self.tau if tau is None else tau
        online = self._critic_params()
        target = self._critic_params(target=True)
        names = list(online)
        torch._foreach_lerp_([target[k] for k in names], [online[k].data for k in names], tau)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: targets are computed in closed form from the keys.
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = {self.tensor_keys.action, next_key(self.tensor_keys.reward), next_key(self.tensor_keys.terminated)}
        obs_keys = [k for k in (*self._actor_in_keys, *self._critic_in_keys) if k != self.tensor_keys.action]
        keys.update(obs_keys)
        keys.update(next_key(k) for k in obs_keys)
        return sorted(keys, key=str)
