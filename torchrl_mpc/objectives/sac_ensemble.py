"""Online SAC with a 10-critic ensemble (REDQ-style), on the batched :class:`~torchrl_mpc.modules.EnsembleMLP`.

This is the learner of the online phase: each update trains the actor, the 10 critics and the
temperature from one minibatch of the 30/70 mixed replay. It computes what TorchRL's
``REDQLoss(num_qvalue_nets=10, sub_sample_len=2)`` computes, but evaluates all members with one batched
matmul per layer instead of a vmap over 10 functional copies, which makes a full update faster on CPU
(``benchmarks/learner.py`` measures by how much: ``docs/benchmarks.md``). It owns the critic's parameters and target parameters;
:class:`~torchrl_mpc.objectives.SoftSARSALoss` (critic pretraining) trains the very same tensors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Number

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.data import Composite
from torchrl.objectives.utils import distance_loss

from torchrl_mpc.modules.actor import tanh_normal_rsample
from torchrl_mpc.objectives.ensemble_critic import REDUCTIONS, EnsembleCriticLoss, get_entry, next_key, reduce_loss

__all__ = ["EnsembleSACLoss"]

class EnsembleSACLoss(EnsembleCriticLoss):
    r"""SAC with a critic ensemble and random-subset min targets (REDQ), on a batched ensemble critic.

    Reference: Chen et al., "Randomized Ensembled Double Q-Learning: Learning Fast Without a Model",
    ICLR 2021 (https://openreview.net/forum?id=AY8zfZm0tDd); Haarnoja et al., "Soft Actor-Critic
    Algorithms and Applications", 2018 (https://arxiv.org/abs/1812.05905). The settings are those of
    the paper this project reproduces (real-world SAC with MPC scaffolding: 10 critics, 2 per target,
    gamma 0.995, alpha auto-tuned from 0.05 towards entropy -16, tau 0.01, update-to-data ratio 8).

    With ``E`` critics :math:`Q_e`, target critics :math:`\bar Q_e`, policy :math:`\pi`, temperature
    :math:`\alpha` and a minibatch of transitions :math:`(s, a, r, s', d)` (:math:`d` = terminated):

    .. math::

        a' \sim \pi(\cdot|s'), \quad \mathcal{M} = \text{2 members drawn at random (per update)} \\
        y = r + \gamma (1 - d) \big[\min_{e \in \mathcal{M}} \bar Q_e(s', a') - \alpha \log\pi(a'|s')\big] \\
        L_Q = \operatorname{mean}_{e, \text{batch}} (Q_e(s, a) - y)^2 \\
        L_\pi = \operatorname{mean}_\text{batch} \big[\alpha \log\pi(\tilde a|s) - \operatorname{mean}_e Q_e(s, \tilde a)\big],
        \quad \tilde a \sim \pi(\cdot|s) \text{ (reparameterised)} \\
        L_\alpha = \operatorname{mean}_\text{batch} \big[-\alpha (\log\pi(\tilde a|s) + \bar{\mathcal H})\big]

    Gradients are isolated by construction, so the sum of the three losses can be back-propagated in
    one call: :math:`L_Q` reaches only the critics (the target is computed without gradients),
    :math:`L_\pi` only the actor (the critics are evaluated with detached parameters), :math:`L_\alpha`
    only ``log_alpha``. Target parameters are never touched by a loss step; update them with
    :meth:`update_target_params` (or ``torchrl.objectives.SoftUpdate(loss, tau=...)``) after each
    optimiser step.

    Choices that differ from ``REDQLoss``'s defaults, all deliberate: squared-error critic loss
    (``"l2"``, REDQLoss defaults to smooth L1), no ``min_alpha`` clamp (REDQLoss clamps alpha at 0.1,
    which would override the paper's 0.05), ``alpha_init=0.05``, the alpha loss averages over the
    current-state samples only (as SAC and RLPD do; REDQLoss also averages over the next-state samples),
    gamma is a constructor argument (no value estimator), the next action is resampled from the current
    actor (the stored ``("next", "action")`` is ignored, as in REDQLoss) and no priority is written.
    The critic loss averages over members and batch, as REDQLoss and RLPD do.

    Args:
        actor_network (ProbabilisticActor): the policy, a ``TanhNormal(low=-1, high=1, tanh_loc=False)``
            actor such as :func:`~torchrl_mpc.modules.make_actor` builds. The loss reads its ``(loc,
            scale)`` and samples and scores in closed form from the pre-tanh value
            (:func:`~torchrl_mpc.modules.actor.tanh_normal_rsample`), the same law as the actor's.
        qvalue_network (TensorDictModule): the ensemble critic from
            :func:`~torchrl_mpc.modules.make_critic` (a ``TensorDictModule`` around an
            :class:`~torchrl_mpc.modules.EnsembleMLP`); its in_keys are the observation key(s) and the
            action key.

    Keyword Args:
        gamma (float): discount. Defaults to ``0.995`` (the paper).
        sub_sample_len (int): members drawn for each target. Defaults to ``2`` (the paper).
        alpha_init (float): initial temperature. Defaults to ``0.05`` (the paper).
        fixed_alpha (bool): keep alpha constant (``log_alpha`` becomes a buffer). Defaults to ``False``.
        target_entropy (float or "auto"): :math:`\bar{\mathcal H}`; ``"auto"`` is ``-action_dim``,
            i.e. ``-16`` for the Allegro hand (the paper). Defaults to ``"auto"``.
        action_spec (TensorSpec, optional): used by ``"auto"`` when the actor has no spec.
        min_alpha, max_alpha (float, optional): clamp alpha where it is used. Defaults to ``None``
            (no clamp).
        loss_function (str): critic distance, ``"l2"``, ``"l1"`` or ``"smooth_l1"``. Defaults to
            ``"l2"``.
        tau (float): Polyak factor used by :meth:`update_target_params`. Defaults to ``0.01`` (the paper).
        reduction (str): ``"mean"``, ``"sum"`` or ``"none"`` over the batch, as in every loss of this
            package: ``"none"`` gives one value per sample (``[N]``; the critic loss averaged over the
            ensemble members), ``"sum"`` their sum, ``"mean"`` their mean. Defaults to ``"mean"``.
        matmul_dtype (torch.dtype, optional): ``torch.bfloat16`` runs the critics' hidden-layer matmuls
            in bfloat16 (fp32 parameters, LayerNorm, activations, output layer and losses; see
            :meth:`~torchrl_mpc.modules.EnsembleMLP.forward_members`). Opt-in speed/precision trade: a
            faster update on CPUs with fast bfloat16 matmuls (``benchmarks/learner.py`` times it:
            ``bf16_update_ms``), with bfloat16's 8-bit mantissa (2 to 3 significant digits) in the hidden
            pre-activations. Defaults to ``None`` (fp32, as in the paper).

    Update schedule: :meth:`forward` computes all three terms (one "full update"). REDQ's Algorithm 1
    and RLPD instead update the critics UTD times per env step and the actor and temperature once; for
    that schedule call :meth:`qvalue_loss` per critic update and :meth:`actor_loss` / :meth:`alpha_loss`
    once, which skips the actor-side ensemble evaluation in the other UTD - 1 updates.

    Speed: the learner is CPU-bound on small machines; call
    :func:`torchrl_mpc.runtime.configure_cpu_learner` once per process (it keeps the freed activations
    in the heap instead of page-faulting them back every update). ``benchmarks/learner.py`` compares this
    loss with ``REDQLoss``.

    Not in the loss (optimiser and loop settings of the paper, kept in the training config): Adam with
    lr 3e-4 for the actor (linear warm-up over 200k updates), 3e-5 for the critics, 1e-4 for the
    temperature; batch 256; update-to-data ratio 8.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss
        >>> actor = make_actor(6, 2, num_cells=(16, 16))
        >>> critic = make_critic(6, 2, num_cells=(16, 16), ensemble_size=4)
        >>> loss = EnsembleSACLoss(actor, critic)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 6),
        ...     "action": torch.rand(8, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(8, 6), "reward": torch.randn(8, 1),
        ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)},
        ... }, [8])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
        >>> optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
        >>> (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        >>> optim.step()
        >>> loss.update_target_params()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss; rename them with :meth:`set_keys`.

        Attributes:
            action (NestedKey): the stored action (also the critic's action in_key).
                Defaults to ``"action"``.
            reward (NestedKey): reward, read under ``"next"``. Defaults to ``"reward"``.
            terminated (NestedKey): termination flag, read under ``"next"``; truncation is not read
                (a truncated transition still bootstraps). Defaults to ``"terminated"``.
        """

        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = [
        "loss_actor",
        "loss_qvalue",
        "loss_alpha",
        "alpha",
        "entropy",
        "state_action_value",
        "target_value",
    ]

    actor_network: TensorDictModule
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        *,
        gamma: float = 0.995,
        sub_sample_len: int = 2,
        alpha_init: float = 0.05,
        fixed_alpha: bool = False,
        target_entropy: float | str = "auto",
        action_spec=None,
        min_alpha: float | None = None,
        max_alpha: float | None = None,
        loss_function: str = "l2",
        tau: float = 0.01,
        reduction: str = "mean",
        matmul_dtype: torch.dtype | None = None,
    ):
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
        if not 0.0 < tau <= 1.0:
            raise ValueError(f"tau must lie in (0, 1], got {tau}")
        if alpha_init <= 0:
            raise ValueError(f"alpha_init must be > 0, got {alpha_init}")
        if loss_function not in ("l2", "l1", "smooth_l1"):
            raise ValueError(f"loss_function must be 'l2', 'l1' or 'smooth_l1', got {loss_function!r}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        if not (target_entropy == "auto" or isinstance(target_entropy, Number)):
            raise ValueError(f"target_entropy must be a number or 'auto', got {target_entropy!r}")
        self.convert_to_functional(actor_network, "actor_network", create_target_params=False)
        self.convert_to_functional(qvalue_network, "qvalue_network", create_target_params=True)
        # update_target_params() is this loss's own target updater: no "no updater" warning.
        self._has_update_associated["qvalue_network"] = True
        self._init_critic_access(qvalue_network)
        self._init_actor_access(actor_network)
        if not 1 <= sub_sample_len <= self.num_qvalue_nets:
            raise ValueError(
                f"sub_sample_len must lie in [1, ensemble_size={self.num_qvalue_nets}], got {sub_sample_len}"
            )
        if matmul_dtype not in (None, torch.float32, torch.bfloat16):
            raise ValueError(f"matmul_dtype must be None, torch.float32 or torch.bfloat16, got {matmul_dtype}")
        self.gamma = gamma
        self.sub_sample_len = sub_sample_len
        self.tau = tau
        self.matmul_dtype = None if matmul_dtype == torch.float32 else matmul_dtype
        self.loss_function = loss_function
        self.reduction = reduction
        self.fixed_alpha = fixed_alpha
        log_alpha = torch.tensor(math.log(alpha_init))
        if fixed_alpha:
            self.register_buffer("log_alpha", log_alpha)
        else:
            self.log_alpha = torch.nn.Parameter(log_alpha)
        self.min_alpha = min_alpha
        self.max_alpha = max_alpha
        self.register_buffer("target_entropy", torch.tensor(self._resolve_target_entropy(target_entropy, action_spec)))

    def _resolve_target_entropy(self, target_entropy, action_spec) -> float:
        if target_entropy != "auto":
            return float(target_entropy)
        spec = action_spec if action_spec is not None else getattr(self.actor_network, "spec", None)
        if spec is None:
            raise ValueError("target_entropy='auto' needs an actor with a spec or an action_spec")
        if isinstance(spec, Composite):
            leaves = {k: v for k, v in spec.items(True, True) if v is not None}
            if self.tensor_keys.action in leaves:
                spec = leaves[self.tensor_keys.action]
            elif len(leaves) == 1:  # e.g. an actor writing "act" before set_keys(action="act")
                spec = next(iter(leaves.values()))
            else:
                raise ValueError(f"target_entropy='auto': cannot tell the action among the actor's specs {list(leaves)}")
        return -float(spec.shape.numel())

    @property
    def alpha(self) -> torch.Tensor:
        """The current temperature (no gradient), clamped to ``[min_alpha, max_alpha]`` when given."""
        with torch.no_grad():
            alpha = self.log_alpha.exp()
            if self.min_alpha is not None or self.max_alpha is not None:
                alpha = alpha.clamp(self.min_alpha, self.max_alpha)
        return alpha

    def _sample_policy(self, tensordict: TensorDictBase, *, next: bool) -> tuple[torch.Tensor, torch.Tensor]:
        # Closed-form TanhNormal rsample + log-prob from the pre-tanh value (same law as the actor's).
        return tanh_normal_rsample(*self._policy_params(tensordict, next=next))

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """:math:`L_\\pi`; metadata holds the (detached) ``log_prob`` of the fresh actions and the actions
        themselves (``action``, reparameterised: a penalty on them, e.g. :meth:`RiskCriticLoss.actor_penalty
        <torchrl_mpc.objectives.RiskCriticLoss.actor_penalty>`, reaches the actor)."""
        action, log_prob = self._sample_policy(tensordict, next=False)
        # Column blocks: the gradient flows through the action's columns of the first layer only.
        x = self._critic_input(tensordict, action, next=False, blocks=True)
        # Detached critic parameters: the actor loss moves the actor only.
        q = self._ensemble.forward_members(x, self._critic_params(detach=True), matmul_dtype=self.matmul_dtype).squeeze(-1)
        loss = self.alpha * log_prob - q.mean(0)
        return reduce_loss(loss, self.reduction), {"log_prob": log_prob.detach(), "action": action}

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """:math:`L_Q`; metadata holds the Q-values and targets (detached)."""
        target = self.target_value(tensordict)
        action = get_entry(tensordict, self.tensor_keys.action)
        x = self._critic_input(tensordict, action, next=False)
        q = self._ensemble.forward_members(x, matmul_dtype=self.matmul_dtype).squeeze(-1)
        loss = distance_loss(q, target.expand_as(q), loss_function=self.loss_function).mean(0)  # per sample
        return reduce_loss(loss, self.reduction), {"state_action_value": q.detach(), "target_value": target}

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The soft TD target :math:`y` (flat ``[N]``), from 2 target critics drawn at random."""
        next_action, next_log_prob = self._sample_policy(tensordict, next=True)
        members = self._draw_members()
        x = self._critic_input(tensordict, next_action, next=True)
        q_next = self._ensemble.forward_members(x, self._critic_params(target=True, members=members),
                                                matmul_dtype=self.matmul_dtype)
        next_value = q_next.squeeze(-1).min(0).values - self.alpha * next_log_prob
        reward = get_entry(tensordict, next_key(self.tensor_keys.reward)).reshape(-1)
        terminated = get_entry(tensordict, next_key(self.tensor_keys.terminated)).reshape(-1)
        return reward + self.gamma * (~terminated.bool()).to(reward.dtype) * next_value

    def alpha_loss(self, log_prob: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """:math:`L_\\alpha` from the log-probs of fresh actions at the current states."""
        loss = -self.log_alpha.exp() * (log_prob.detach() + self.target_entropy)
        return reduce_loss(loss, self.reduction), {}

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss_actor, meta_actor = self.actor_loss(tensordict)
        loss_qvalue, meta_q = self.qvalue_loss(tensordict)
        loss_alpha, _ = self.alpha_loss(meta_actor["log_prob"])
        return TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "loss_alpha": loss_alpha,
                "alpha": self.alpha,
                "entropy": -meta_actor["log_prob"].mean(),
                "state_action_value": meta_q["state_action_value"].mean(),
                "target_value": meta_q["target_value"].mean(),
            },
            [],
        )
