"""A risk critic: the discounted probability that the object is dropped, learned from the replay's drops.

The SAC critics learn the return, in which a drop is one large penalty among many small rewards; the risk
critic learns the drop alone, as Recovery RL's safety critic does, so that a threshold on it can say "this
action leads to a drop soon" in the units of a probability. It sits beside the SAC losses in the online
stage (:class:`~torchrl_mpc.trainers.OnlineLearner` with ``risk_loss``): the safety shield can warn on it
(:class:`~torchrl_mpc.modules.SafetyShield` with ``risk_critic``) and the actor can be penalised by it
(:meth:`RiskCriticLoss.actor_penalty`).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule

from torchrl_mpc.objectives.ensemble_critic import REDUCTIONS, get_entry, next_key, reduce_loss

__all__ = ["RiskCriticLoss"]


class RiskCriticLoss(LossModule):
    r"""Train :math:`Q_\text{risk}(s, a)`, the discounted probability of a drop, from the replay's drops.

    Reference: Thananjeyan et al., "Recovery RL: Safe Reinforcement Learning with Learned Recovery Zones",
    IEEE RA-L 2021 (https://arxiv.org/abs/2010.15920), whose safety critic this is; Srinivasan et al.,
    "Learning to be Safe: Deep RL with a Safety Critic", 2020 (https://arxiv.org/abs/2010.14603).

    With a failure indicator :math:`f` (the transition dropped the object), termination :math:`d`, the policy
    :math:`\pi` and a target network :math:`\bar Q_\text{risk}` (Polyak-averaged):

    .. math::

        Q_\text{risk}(s, a) = \sigma(\ell(s, a)), \qquad \ell \text{ the network's logit} \\
        a' \sim \pi(\cdot|s'), \qquad
        y = f + \gamma_\text{risk} (1 - f)(1 - d)\, \bar Q_\text{risk}(s', a') \in [0, 1] \\
        L_\text{risk} = \operatorname{mean}_\text{batch} \operatorname{BCE}(\ell(s, a), y)
        \quad \text{(or } (Q_\text{risk}(s, a) - y)^2 \text{ with } \texttt{loss\_function="l2"})

    so :math:`Q_\text{risk}(s, a) = \mathbb{E}\big[\sum_t \gamma_\text{risk}^t f_t\big]`: 1 on a drop,
    :math:`\gamma_\text{risk}^k` for a drop :math:`k` steps ahead, 0 where episodes end or go on without one.
    A success that ends the episode (``terminated`` without a drop) ends the risk too; a truncated episode
    bootstraps, as SAC's critics do. :math:`\gamma_\text{risk}` sets how far ahead the critic looks:
    0.9 weighs a drop 10 steps (1 s) ahead at 0.35.

    The penalty the actor can be given (:meth:`actor_penalty`) is
    :math:`P = \operatorname{mean}_\text{batch} Q_\text{risk}(s, \tilde a)` for the actor's reparameterised
    action :math:`\tilde a`, with the risk critic's parameters detached (it moves the actor only); a learner
    adds :math:`w P` to SAC's actor loss. With a ``risk_budget`` :math:`\beta` the weight is also a Lagrange
    multiplier :math:`\lambda \ge 0` (the constrained problem :math:`\max_\pi J(\pi)` subject to
    :math:`P \le \beta`, as SAC-Lagrangian, a baseline of Recovery RL's comparisons, constrains it), learned by
    :meth:`lagrange_loss`:

    .. math::

        L_\lambda = -\lambda \, (P - \beta) \quad (\lambda = e^{\log\lambda}, \ P \text{ detached})

    so that :math:`\lambda` grows while the actor's actions are riskier than the budget and shrinks when they are
    not; the actor's term is then :math:`(w + \lambda) P`.

    Failures: the loss reads ``("next", "dropped")`` (the hand env's flag; rename it with
    :meth:`set_keys`). The replay stores what both the MPC demonstrations and online data hold
    (:data:`~torchrl_mpc.keys.TRANSITION_KEYS`), which has no drop flag: with ``failure_reward`` the loss
    tells a failure by its reward instead, :math:`f = d \wedge (r \le r_\text{fail})` (the hand tasks give
    -50 on a drop and nothing near it otherwise; the safety shield's refused actions,
    :func:`~torchrl_mpc.data.refused_transitions`, carry the same penalty and count as drops; where the shield
    also warns on this critic, the refusals its warnings cause teach it those warnings back, a loop to measure
    before it is trusted).

    Args:
        risk_network (TensorDictModule): reads the observation key(s) and the action key, writes the logit
            of :math:`Q_\text{risk}` at the ``risk_logit`` key, shaped ``[*batch, 1]`` or
            ``[*batch, members, 1]``, e.g. ``make_critic(..., ensemble_size=1, out_key="risk_logit")``. With
            several members each is trained on the same target and their logits are averaged.
        actor_network (TensorDictModule): the policy that draws :math:`a'` (sampled, without gradients). It is
            read, never trained, and not part of this loss's parameters or ``state_dict``.

    Keyword Args:
        gamma (float): :math:`\gamma_\text{risk}`. Defaults to ``0.9``.
        tau (float): Polyak factor of :meth:`update_target_params`. Defaults to ``0.01``.
        loss_function (str): ``"bce"`` (binary cross-entropy on the logit, soft targets) or ``"l2"``.
            Defaults to ``"bce"``.
        failure_reward (float, optional): tell failures by ``terminated`` and a reward at or below this instead
            of the ``failure`` key. Defaults to ``None`` (read the key).
        reduction (str): ``"mean"``, ``"sum"`` or ``"none"`` (one value per sample) over the batch.
        risk_budget (float, optional): :math:`\beta` in (0, 1), the risk the actor's actions may have on
            average; ``None`` (default): no Lagrange multiplier.
        lagrange_init (float): the multiplier's initial value (> 0). Defaults to ``1.0``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> actor = make_actor(6, 2, num_cells=(16,))
        >>> risk_net = make_critic(6, 2, num_cells=(16,), ensemble_size=1, out_key="risk_logit")
        >>> loss = RiskCriticLoss(risk_net, actor, gamma=0.9)
        >>> dropped = torch.tensor([True, False, False, False]).reshape(4, 1)
        >>> data = TensorDict({"observation": torch.randn(4, 6), "action": torch.rand(4, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(4, 6), "dropped": dropped, "terminated": dropped.clone()}}, [4])
        >>> out = loss(data)
        >>> sorted(out.keys())
        ['loss_risk', 'risk', 'target_risk']
        >>> optim = torch.optim.Adam(loss.risk_network.parameters(), lr=1e-3)
        >>> out["loss_risk"].backward()
        >>> optim.step()
        >>> loss.update_target_params()
        >>> loss.target_value(data)[0].item()  # a drop's target is 1
        1.0
        >>> loss.risk(data).shape  # Q_risk(s, a) of the stored actions, in (0, 1)
        torch.Size([4])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss; rename them with :meth:`set_keys`.

        Attributes:
            action (NestedKey): the stored action, the risk network's action in_key and what the actor writes.
                Defaults to ``"action"``.
            failure (NestedKey): the drop flag, read under ``"next"`` (not read with ``failure_reward``).
                Defaults to ``"dropped"``.
            reward (NestedKey): the reward, read under ``"next"`` with ``failure_reward`` only.
                Defaults to ``"reward"``.
            terminated (NestedKey): termination, read under ``"next"``. Defaults to ``"terminated"``.
            risk_logit (NestedKey): what the risk network writes. Defaults to ``"risk_logit"``.
        """

        action: NestedKey = "action"
        failure: NestedKey = "dropped"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        risk_logit: NestedKey = "risk_logit"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_risk", "risk", "target_risk"]

    def __init__(
        self,
        risk_network: TensorDictModule,
        actor_network: TensorDictModule,
        *,
        gamma: float = 0.9,
        tau: float = 0.01,
        loss_function: str = "bce",
        failure_reward: float | None = None,
        reduction: str = "mean",
        risk_budget: float | None = None,
        lagrange_init: float = 1.0,
    ):
        super().__init__()
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1) (a probability needs a discount below 1), got {gamma}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {tau}")
        if loss_function not in ("bce", "l2"):
            raise ValueError(f"loss_function must be 'bce' or 'l2', got {loss_function!r}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        self.risk_network = risk_network
        # Plain modules rather than TorchRL's functional parameters: the risk critic is small and separate,
        # and its state_dict (network and target) is what a checkpoint saves.
        self.risk_target_network = copy.deepcopy(risk_network).requires_grad_(False)
        self.__dict__["_actor"] = actor_network  # a reference: the SAC loss owns and trains the actor
        self.gamma, self.tau, self.loss_function, self.reduction = float(gamma), float(tau), loss_function, reduction
        self.failure_reward = None if failure_reward is None else float(failure_reward)
        if risk_budget is not None and not 0.0 < risk_budget < 1.0:
            raise ValueError(f"risk_budget must be a probability in (0, 1) or None, got {risk_budget}")
        if not lagrange_init > 0:
            raise ValueError(f"lagrange_init must be > 0, got {lagrange_init}")
        self.risk_budget = None if risk_budget is None else float(risk_budget)
        if risk_budget is not None:
            self.log_lagrange = torch.nn.Parameter(torch.tensor(math.log(lagrange_init)))

    # -- the networks ----------------------------------------------------------------------------------
    def _logits(self, tensordict: TensorDictBase, action: torch.Tensor | None = None, *, next: bool = False,
                network: TensorDictModule | None = None) -> torch.Tensor:
        """The network's logits ``[N, members]`` at ``s`` (or ``s'``) with ``action`` (the stored one if None)."""
        network = self.risk_network if network is None else network
        action_key = self.tensor_keys.action
        if action_key not in network.in_keys:
            raise ValueError(f"the risk network's in_keys {list(network.in_keys)} do not contain the loss's action "
                             f"key {action_key!r}; rename its in_keys or call set_keys(action=...)")
        source = tensordict.get("next") if next else tensordict
        if action is None:
            action = get_entry(source, action_key)
        inputs = {}
        for key in network.in_keys:
            value = action if key == action_key else get_entry(source, key)
            inputs[key] = value.reshape(-1, value.shape[-1])
        n = action.reshape(-1, action.shape[-1]).shape[0]
        out = network(TensorDict(inputs, [n], device=action.device))
        return get_entry(out, self.tensor_keys.risk_logit).reshape(n, -1)

    def risk(self, tensordict: TensorDictBase, action: torch.Tensor | None = None) -> torch.Tensor:
        """:math:`Q_\\text{risk}(s, a)` (flat ``[N]``, in (0, 1)) of ``action`` (default: the stored one)."""
        return torch.sigmoid(self._logits(tensordict, action).mean(-1))

    def _failure(self, tensordict: TensorDictBase) -> torch.Tensor:
        terminated = get_entry(tensordict, next_key(self.tensor_keys.terminated)).reshape(-1).bool()
        if self.failure_reward is None:
            return get_entry(tensordict, next_key(self.tensor_keys.failure)).reshape(-1).bool()
        reward = get_entry(tensordict, next_key(self.tensor_keys.reward)).reshape(-1)
        return terminated & (reward <= self.failure_reward)

    @torch.no_grad()
    def _next_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        nxt = tensordict.get("next")
        inputs = TensorDict({k: get_entry(nxt, k).reshape(-1, get_entry(nxt, k).shape[-1]) for k in self._actor.in_keys},
                            [nxt.numel()], device=nxt.device)
        with set_exploration_type(ExplorationType.RANDOM):
            return self._actor(inputs).get(self.tensor_keys.action)

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The target :math:`y` (flat ``[N]``, in [0, 1])."""
        failure = self._failure(tensordict)
        terminated = get_entry(tensordict, next_key(self.tensor_keys.terminated)).reshape(-1).bool()
        bootstrap = ~(failure | terminated)
        target = failure.float()
        if bootstrap.any():
            q_next = torch.sigmoid(self._logits(tensordict, self._next_action(tensordict), next=True,
                                                network=self.risk_target_network).mean(-1))
            target = torch.where(bootstrap, self.gamma * q_next, target)
        return target

    # -- the losses ------------------------------------------------------------------------------------
    def risk_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """:math:`L_\\text{risk}`; metadata holds :math:`Q_\\text{risk}(s, a)` and the target (detached)."""
        target = self.target_value(tensordict)
        logits = self._logits(tensordict)
        members = target[:, None].expand_as(logits)
        if self.loss_function == "bce":
            loss = F.binary_cross_entropy_with_logits(logits, members, reduction="none")
        else:
            loss = (torch.sigmoid(logits) - members).pow(2)
        risk = torch.sigmoid(logits.detach().mean(-1))
        return reduce_loss(loss.mean(-1), self.reduction), {"risk": risk, "target": target}

    def actor_penalty(self, tensordict: TensorDictBase, action: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """:math:`P`: the risk of ``action`` (the actor's reparameterised sample at ``s``), through the risk
        critic with its parameters detached, so that only the actor gets gradients."""
        params = TensorDict.from_module(self.risk_network)
        with params.detach().to_module(self.risk_network):
            risk = torch.sigmoid(self._logits(tensordict, action).mean(-1))
        return reduce_loss(risk, self.reduction), {"risk": risk.detach()}

    @property
    def lagrange(self) -> torch.Tensor:
        r"""The Lagrange multiplier :math:`\lambda` (no gradient; 0 without a ``risk_budget``)."""
        if self.risk_budget is None:
            return torch.zeros(())
        return self.log_lagrange.detach().exp()

    def lagrange_loss(self, risk: torch.Tensor) -> tuple[torch.Tensor, dict]:
        r""":math:`L_\lambda` from :math:`P` (the actor's risk, :meth:`actor_penalty`'s value; detached here)."""
        if self.risk_budget is None:
            raise RuntimeError("lagrange_loss needs a risk_budget (RiskCriticLoss(..., risk_budget=...))")
        loss = -self.log_lagrange.exp() * (risk.detach().mean() - self.risk_budget)
        return loss, {"lagrange": self.lagrange}

    @torch.no_grad()
    def update_target_params(self, tau: float | None = None) -> None:
        """Polyak update of the target network, ``target <- (1 - tau) * target + tau * online``; call once
        after each optimiser step."""
        tau = self.tau if tau is None else tau
        target = list(self.risk_target_network.parameters())
        online = [p.data for p in self.risk_network.parameters()]
        torch._foreach_lerp_(target, online, tau)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss, meta = self.risk_loss(tensordict)
        return TensorDict({"loss_risk": loss, "risk": meta["risk"].mean(), "target_risk": meta["target"].mean()}, [])

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: the target is computed in closed form from the keys.
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        obs_keys = [k for k in self.risk_network.in_keys if k != self.tensor_keys.action]
        keys = {self.tensor_keys.action, next_key(self.tensor_keys.terminated), *obs_keys}
        keys.update(next_key(k) for k in (*obs_keys, *self._actor.in_keys))
        keys.add(next_key(self.tensor_keys.failure if self.failure_reward is None else self.tensor_keys.reward))
        return sorted(keys, key=str)
