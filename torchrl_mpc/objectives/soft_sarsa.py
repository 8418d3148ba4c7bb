"""Soft-SARSA critic pretraining on the MPC demonstrations, into the online SAC loss's critic ensemble.

Before online SAC, the paper pretrains the 10 critics on the offline MPC buffer with a SARSA backup: the
bootstrap uses the *recorded* next action (the MPC's, not a sample from the policy) and the entropy term of
the frozen BC actor with a small fixed temperature ``alpha_eff``. The loss trains the very tensors the
online :class:`~torchrl_mpc.objectives.EnsembleSACLoss` owns (critic parameters and target parameters), so
online SAC starts from the pretrained critics without any copying.

An optional conservative term (CQL, off by default as in the paper) pushes the critics down on actions the
demonstrations do not hold, so that the SAC actor, once online, is not drawn off the data by the critics'
extrapolation.
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.utils import distance_loss

from torchrl_mpc.modules.actor import tanh_normal_log_prob, tanh_normal_rsample
from torchrl_mpc.objectives.ensemble_critic import REDUCTIONS, EnsembleCriticLoss, get_entry, next_key
from torchrl_mpc.objectives.sac_ensemble import EnsembleSACLoss

__all__ = ["SoftSARSALoss"]


class SoftSARSALoss(EnsembleCriticLoss):
    r"""Soft-SARSA loss for critic-ensemble pretraining from demonstrations with recorded next actions.

    Reference: the paper this project reproduces (real-world SAC with MPC scaffolding; critic pretraining
    with a soft SARSA backup on the MPC data, 50k steps, no CQL term); SARSA: Rummery & Niranjan, 1994;
    the soft (entropy-regularised) backup: Haarnoja et al., 2018 (https://arxiv.org/abs/1812.05905); the
    random-subset min: Chen et al., REDQ, ICLR 2021.

    For a transition :math:`(s, a, r, s', a'_\text{demo}, d)` (:math:`d` = terminated), target critics
    :math:`\bar Q_e`, the frozen BC policy :math:`\pi_\text{BC}` and 2 members :math:`\mathcal{M}` drawn at
    random per update from the target ensemble:

    .. math::

        y = r + \gamma (1 - d) \big[\min_{e \in \mathcal{M}} \bar Q_e(s', a'_\text{demo})
            - \alpha_\text{eff} \log \pi_\text{BC}(\tilde a'_\text{demo} | s')\big] \\
        L = \operatorname{mean}_{e,\ \text{valid rows}} (Q_e(s, a) - y)^2

    where :math:`\tilde a'_\text{demo} = \operatorname{clip}(a'_\text{demo}, -1+\epsilon, 1-\epsilon)`:
    the log-prob of a tanh-squashed Gaussian is unbounded at :math:`\pm 1` (the critic itself sees the
    recorded action unclipped).

    Which rows count: a row needs a real next action unless it terminated. Rows are valid where
    ``next_action_valid`` (written by :class:`~torchrl_mpc.data.AddNextAction`: false at episode
    ends, truncations and the last step of a batch) **or** ``("next", "terminated")`` is true; a terminated
    row's bootstrap is multiplied by zero, so its target is just :math:`r` whatever the stored next action
    is. Truncated rows without a next action are dropped (their bootstrap is needed but unknown). The mean
    runs over the valid rows; a batch without valid rows gives a zero loss (still differentiable).

    Conservative term (``cql_weight > 0``; CQL(H), Kumar et al., NeurIPS 2020, https://arxiv.org/abs/2006.04779):
    on each valid row, with :math:`n` = ``cql_num_actions`` actions :math:`u_j` uniform on :math:`[-1, 1]^d` and
    :math:`n` actions :math:`b_j \sim \pi_\text{BC}(\cdot | s)`, per member

    .. math::

        L_\text{cql} = w \, \operatorname{mean}_{e,\ \text{valid rows}} \Big[
            \log \sum_j \big(e^{Q_e(s, u_j) + d \log 2} + e^{Q_e(s, b_j) - \log \pi_\text{BC}(b_j | s)}\big)
            - \log 2n - Q_e(s, a) \Big]

    a softmax over actions, importance-weighted by the sampling densities (the uniform's is :math:`2^{-d}`),
    minus the value of the recorded action: it lowers the critics where the actions are not the data's and
    raises them at the data's. It is reported as ``loss_cql`` beside ``loss_qvalue``; sum the two to train
    (``loss_cql`` is a zero when ``cql_weight`` is 0, and nothing extra is computed). ``cql_gap`` is the bracket's
    mean without the weight, in the critics' units: how far the softmax over other actions lies above the data's.

    Margin term (``margin_weight > 0``): CQL's random actions rarely lie where the SAC actor will go, along the
    critics' own action gradient, which on the MPC data can rise steeply off the data (``experiments/
    critic_conservatism``). With :math:`g = \nabla_a \operatorname{mean}_e Q_e(s, a)` at the recorded action and
    :math:`a^+ = \operatorname{clip}(a + \delta\, g / \operatorname{rms}(g), -1, 1)` (:math:`\delta` =
    ``margin_step``, the step's rms per action dimension; :math:`g` held fixed),

    .. math::

        L_\text{margin} = w_m \, \operatorname{mean}_{e,\ \text{valid rows}}
            \max\big(0,\ Q_e(s, a^+) - Q_e(s, a)\big)

    a hinge that stops once the recorded action is above its neighbour uphill: it flattens the slope the actor
    would climb without lowering the critics elsewhere. Reported as ``loss_margin`` and, unweighted and without
    the hinge, ``margin_gap`` (how far uphill the neighbour lies).

    Parameter sharing: the loss registers the SAC loss's ``qvalue_network_params`` and
    ``target_qvalue_network_params`` objects as its own, so an optimiser over ``sarsa_loss.parameters()``
    and :meth:`update_target_params` (or ``SoftUpdate(sarsa_loss, tau=...)``) update exactly the tensors
    online SAC then uses. The BC actor is evaluated without gradients and is not registered: it is
    neither in :meth:`parameters` nor in the state dict of this loss.

    Args:
        sac_loss (EnsembleSACLoss): the online loss whose critic and target critics are trained. Its
            ``gamma``, ``sub_sample_len``, ``tau``, ``loss_function`` and ``matmul_dtype`` are used (the paper uses the same
            gamma, tau and ensemble for both phases) unless overridden below.

    Keyword Args:
        actor_network (ProbabilisticActor, optional): the frozen BC policy. Defaults to the SAC loss's actor
            (which, before online training, is the BC-pretrained actor).
        alpha_eff (float): the fixed entropy temperature of the backup. Defaults to ``0.02`` (the paper).
        action_eps (float): clip margin for the log-prob of the recorded next action. Defaults to ``0.02``
            (the paper's BC epsilon).
        gamma (float, optional): overrides the SAC loss's gamma.
        sub_sample_len (int, optional): overrides the SAC loss's number of target members.
        reduction (str): ``"mean"`` (over the valid rows), ``"sum"`` or ``"none"`` (one value per sample,
            ``[N]``, averaged over the ensemble members, 0 on rows that do not count). Defaults to ``"mean"``.
        cql_weight (float): weight :math:`w` of the conservative term. Defaults to ``0.0`` (none: the paper).
        cql_num_actions (int): uniform actions, and as many BC-policy actions, per state for that term.
            Defaults to ``4``.
        margin_weight (float): weight :math:`w_m` of the margin term. Defaults to ``0.0`` (none).
        margin_step (float): its step :math:`\delta` along the critics' action gradient (rms per action
            dimension, in action units). Defaults to ``0.1``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss, SoftSARSALoss
        >>> actor = make_actor(6, 2, num_cells=(16, 16), init_std=0.3)
        >>> sac = EnsembleSACLoss(actor, make_critic(6, 2, num_cells=(16, 16), ensemble_size=4))
        >>> sarsa = SoftSARSALoss(sac)
        >>> data = TensorDict({
        ...     "observation": torch.randn(8, 6),
        ...     "action": torch.rand(8, 2) * 2 - 1,
        ...     "next_action_valid": torch.ones(8, dtype=torch.bool),
        ...     "next": {"observation": torch.randn(8, 6), "action": torch.rand(8, 2) * 2 - 1,
        ...              "reward": torch.randn(8, 1), "terminated": torch.zeros(8, 1, dtype=torch.bool)},
        ... }, [8])
        >>> optim = torch.optim.Adam(sarsa.parameters(), lr=3e-5)
        >>> sarsa(data)["loss_qvalue"].backward()
        >>> optim.step()
        >>> sarsa.update_target_params()  # the SAC loss's target critics move too
        >>> sarsa.target_qvalue_network_params is sac.target_qvalue_network_params
        True
        >>> conservative = SoftSARSALoss(sac, cql_weight=1.0)
        >>> out = conservative(data)
        >>> (out["loss_qvalue"] + out["loss_cql"]).backward()
        >>> flattened = SoftSARSALoss(sac, margin_weight=1.0, margin_step=0.1)
        >>> out = flattened(data)
        >>> (out["loss_qvalue"] + out["loss_margin"]).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss; rename them with :meth:`set_keys`.

        Attributes:
            action (NestedKey): the recorded action (also the critic's action in_key). Defaults to
                ``"action"``.
            next_action (NestedKey): the recorded next action. Defaults to ``("next", "action")``.
            next_action_valid (NestedKey): boolean, true where ``next_action`` is a real next action of
                the same episode. Defaults to ``"next_action_valid"``.
            reward (NestedKey): reward, read under ``"next"``. Defaults to ``"reward"``.
            terminated (NestedKey): termination flag, read under ``"next"``. Defaults to ``"terminated"``.
        """

        action: NestedKey = "action"
        next_action: NestedKey = ("next", "action")
        next_action_valid: NestedKey = "next_action_valid"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_qvalue", "loss_cql", "loss_margin", "state_action_value", "target_value", "next_log_prob",
                "valid_fraction", "cql_gap", "margin_gap"]

    actor_network: TensorDictModule

    def __init__(
        self,
        sac_loss: EnsembleSACLoss,
        *,
        actor_network: TensorDictModule | None = None,
        alpha_eff: float = 0.02,
        action_eps: float = 0.02,
        gamma: float | None = None,
        sub_sample_len: int | None = None,
        reduction: str = "mean",
        cql_weight: float = 0.0,
        cql_num_actions: int = 4,
        margin_weight: float = 0.0,
        margin_step: float = 0.1,
    ):
        if not isinstance(sac_loss, EnsembleSACLoss):
            raise ValueError(f"sac_loss must be an EnsembleSACLoss, got {type(sac_loss).__name__}")
        if alpha_eff < 0:
            raise ValueError(f"alpha_eff must be >= 0, got {alpha_eff}")
        if not 0.0 < action_eps < 1.0:
            raise ValueError(f"action_eps must lie in (0, 1), got {action_eps}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
        if not (isinstance(cql_weight, (int, float)) and math.isfinite(cql_weight) and cql_weight >= 0):
            raise ValueError(f"cql_weight must be a finite number >= 0 (0: no conservative term), got {cql_weight!r}")
        if isinstance(cql_num_actions, bool) or not isinstance(cql_num_actions, int) or cql_num_actions < 1:
            raise ValueError(f"cql_num_actions must be an integer >= 1, got {cql_num_actions!r}")
        if not (isinstance(margin_weight, (int, float)) and math.isfinite(margin_weight) and margin_weight >= 0):
            raise ValueError(f"margin_weight must be a finite number >= 0 (0: no margin term), got {margin_weight!r}")
        if not (isinstance(margin_step, (int, float)) and 0 < margin_step <= 2):
            raise ValueError(f"margin_step must lie in (0, 2] (action units, rms per dimension), got {margin_step!r}")
        super().__init__()
        # The same TensorDictParams objects as the SAC loss: one set of tensors, two losses.
        self.qvalue_network_params = sac_loss.qvalue_network_params
        self.target_qvalue_network_params = sac_loss.target_qvalue_network_params
        self.__dict__["qvalue_network"] = sac_loss.qvalue_network
        self._has_update_associated["qvalue_network"] = True
        self._init_critic_access(sac_loss.qvalue_network)
        # Stored outside _modules: the frozen BC actor is neither trained nor saved by this loss.
        self.__dict__["actor_network"] = sac_loss.actor_network if actor_network is None else actor_network
        self._init_actor_access(self.actor_network)
        self.gamma = sac_loss.gamma if gamma is None else gamma
        self.sub_sample_len = sac_loss.sub_sample_len if sub_sample_len is None else sub_sample_len
        if not 1 <= self.sub_sample_len <= self.num_qvalue_nets:
            raise ValueError(
                f"sub_sample_len must lie in [1, ensemble_size={self.num_qvalue_nets}], got {self.sub_sample_len}"
            )
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")
        self.tau = sac_loss.tau
        self.loss_function = sac_loss.loss_function
        self.matmul_dtype = sac_loss.matmul_dtype
        self.alpha_eff = alpha_eff
        self.action_eps = action_eps
        self.reduction = reduction
        self.cql_weight = float(cql_weight)
        self.cql_num_actions = cql_num_actions
        self.margin_weight = float(margin_weight)
        self.margin_step = float(margin_step)
        self.tensor_keys.action = sac_loss.tensor_keys.action

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = {self.tensor_keys.action, self.tensor_keys.next_action, self.tensor_keys.next_action_valid,
                next_key(self.tensor_keys.reward), next_key(self.tensor_keys.terminated)}
        obs_keys = [k for k in (*self._actor_in_keys, *self._critic_in_keys) if k != self.tensor_keys.action]
        keys.update(obs_keys)
        keys.update(next_key(k) for k in obs_keys)
        return sorted(keys, key=str)

    @torch.no_grad()
    def bc_log_prob(self, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor:
        """``log pi_BC(clip(action) | s')`` (flat ``[N]``), with the frozen actor."""
        loc, scale = self._policy_params(tensordict, next=True)
        bound = 1.0 - self.action_eps
        pre_tanh = torch.atanh(action.reshape(-1, action.shape[-1]).clamp(-bound, bound))
        return tanh_normal_log_prob(loc, scale, pre_tanh)

    @torch.no_grad()
    def target_value(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(y, valid, next_log_prob)``, flat ``[N]``; ``y`` is 0 on invalid rows."""
        reward = get_entry(tensordict, next_key(self.tensor_keys.reward)).reshape(-1)
        terminated = get_entry(tensordict, next_key(self.tensor_keys.terminated)).reshape(-1).bool()
        valid_key = self.tensor_keys.next_action_valid
        valid = tensordict.get(valid_key, default=None)
        if valid is None:
            raise KeyError(
                f"SoftSARSALoss needs the next-action mask {valid_key!r}: build the data with "
                f"torchrl_mpc.data.AddNextAction (or set_keys(next_action_valid=...))"
            )
        valid = valid.reshape(-1).bool() | terminated
        next_action = get_entry(tensordict, self.tensor_keys.next_action)
        next_log_prob = self.bc_log_prob(tensordict, next_action)
        members = self._draw_members()
        x = self._critic_input(tensordict, next_action, next=True)
        q_next = self._ensemble.forward_members(
            x, self._critic_params(target=True, members=members), matmul_dtype=self.matmul_dtype
        )
        next_value = q_next.squeeze(-1).min(0).values - self.alpha_eff * next_log_prob
        # where(), not products with (1 - d) or the mask: on terminated or masked rows the stored next
        # action may be padding, even non-finite, and nan * 0 is nan.
        y = reward + self.gamma * torch.where(terminated, 0.0, next_value)
        y = torch.where(valid, y, 0.0)
        return y, valid, next_log_prob

    def qvalue_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """The masked Soft-SARSA loss; metadata holds targets, mask and BC log-probs (detached)."""
        y, valid, next_log_prob = self.target_value(tensordict)
        action = get_entry(tensordict, self.tensor_keys.action)
        q = self._ensemble.forward_members(
            self._critic_input(tensordict, action, next=False), matmul_dtype=self.matmul_dtype
        ).squeeze(-1)
        err = distance_loss(q, y.expand_as(q), loss_function=self.loss_function).mean(0)  # per sample
        err = torch.where(valid, err, 0.0)
        if self.reduction == "mean":  # over the valid rows
            loss = err.sum() / valid.sum().clamp_min(1)
        else:
            loss = err.sum() if self.reduction == "sum" else err
        return loss, {"state_action_value": q.detach(), "target_value": y, "valid": valid,
                      "next_log_prob": next_log_prob}

    def cql_loss(self, tensordict: TensorDictBase, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(weighted loss, gap)``: the conservative term over the ``valid`` rows (see the class docstring).

        ``gap`` is per sample (``[N]``, averaged over the members, detached); the loss follows ``reduction``.
        """
        action = get_entry(tensordict, self.tensor_keys.action)
        action = action.reshape(-1, action.shape[-1])
        n, (rows, dim) = self.cql_num_actions, action.shape
        with torch.no_grad():  # the sampled actions are fixed points: only the critics learn here
            loc, scale = self._policy_params(tensordict, next=False)
            policy, policy_log_prob = tanh_normal_rsample(loc.expand(n, rows, dim), scale.expand(n, rows, dim))
            uniform = torch.rand(n, rows, dim, dtype=action.dtype, device=action.device) * 2 - 1
        sampled = torch.cat([uniform, policy, action.unsqueeze(0)])  # [2n + 1, N, d]; the data's last
        # One critic call over every (state, action) pair: the state's columns repeated per sampled action.
        blocks = self._critic_input(tensordict, action, next=False, blocks=True)
        action_index = self._critic_in_keys.index(self.tensor_keys.action)
        columns = [sampled if i == action_index else b.expand(2 * n + 1, *b.shape) for i, b in enumerate(blocks)]
        x = torch.cat(columns, -1).reshape((2 * n + 1) * rows, -1)
        q = self._ensemble.forward_members(x, matmul_dtype=self.matmul_dtype).squeeze(-1)  # [E, (2n+1) N]
        q = q.reshape(q.shape[0], 2 * n + 1, rows)
        log_density = torch.cat([
            torch.full((n, rows), -dim * math.log(2.0), dtype=q.dtype, device=q.device), policy_log_prob.to(q.dtype)
        ])
        softmax = torch.logsumexp(q[:, : 2 * n] - log_density, dim=1) - math.log(2 * n)  # [E, N]
        gap = torch.where(valid, (softmax - q[:, -1]).mean(0), 0.0)
        if self.reduction == "mean":
            loss = gap.sum() / valid.sum().clamp_min(1)
        else:
            loss = gap.sum() if self.reduction == "sum" else gap
        return self.cql_weight * loss, gap.detach()

    def margin_loss(self, tensordict: TensorDictBase, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(weighted loss, gap)``: the margin term over the ``valid`` rows (see the class docstring).

        ``gap`` is ``mean_e Q_e(s, a+) - Q_e(s, a)`` per sample (``[N]``, detached, 0 on rows that do not count).
        """
        action = get_entry(tensordict, self.tensor_keys.action)
        action = action.reshape(-1, action.shape[-1]).detach()
        with torch.enable_grad():  # the uphill direction, from detached critics: a fixed point, not a path
            probe = action.clone().requires_grad_(True)
            q_probe = self._ensemble.forward_members(
                self._critic_input(tensordict, probe, next=False), self._critic_params(detach=True),
                matmul_dtype=self.matmul_dtype)
            (grad,) = torch.autograd.grad(q_probe.mean(0).sum(), probe)
        rms = grad.pow(2).mean(-1, keepdim=True).sqrt().clamp_min(1e-12)
        uphill = (action + self.margin_step * grad / rms).clamp(-1.0, 1.0)
        rows = action.shape[0]
        x = self._critic_input(tensordict, torch.cat([action, uphill]), next=False, blocks=True)
        x = [b if b.shape[0] == 2 * rows else b.repeat(2, 1) for b in x]
        q = self._ensemble.forward_members(x, matmul_dtype=self.matmul_dtype).squeeze(-1)  # [E, 2N]
        rise = q[:, rows:] - q[:, :rows]
        hinge = torch.where(valid, rise.clamp_min(0.0).mean(0), 0.0)
        if self.reduction == "mean":
            loss = hinge.sum() / valid.sum().clamp_min(1)
        else:
            loss = hinge.sum() if self.reduction == "sum" else hinge
        return self.margin_weight * loss, torch.where(valid, rise.mean(0), 0.0).detach()

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss, meta = self.qvalue_loss(tensordict)
        valid = meta["valid"]
        n_valid = valid.sum().clamp_min(1)
        if self.cql_weight > 0:
            loss_cql, gap = self.cql_loss(tensordict, valid)
            cql_gap = gap.sum() / n_valid
        else:  # nothing computed: the paper's pretraining costs what it did
            loss_cql, cql_gap = torch.zeros_like(loss), loss.new_zeros(())
        if self.margin_weight > 0:
            loss_margin, gap = self.margin_loss(tensordict, valid)
            margin_gap = gap.sum() / n_valid
        else:
            loss_margin, margin_gap = torch.zeros_like(loss), loss.new_zeros(())
        return TensorDict(
            {
                "loss_qvalue": loss,
                "loss_cql": loss_cql,
                "cql_gap": cql_gap,
                "loss_margin": loss_margin,
                "margin_gap": margin_gap,
                "state_action_value": meta["state_action_value"][:, valid].mean() if valid.any()
                else meta["state_action_value"].new_zeros(()),
                "target_value": meta["target_value"].sum() / n_valid,
                "next_log_prob": torch.where(valid, meta["next_log_prob"], 0.0).sum() / n_valid,
                "valid_fraction": valid.float().mean(),
            },
            [],
        )
