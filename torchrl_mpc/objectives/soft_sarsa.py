"""Soft-SARSA critic pretraining on the MPC demonstrations, into the online SAC loss's critic ensemble.

Before online SAC, the paper pretrains the 10 critics on the offline MPC buffer with a SARSA backup: the
bootstrap uses the *recorded* next action (the MPC's, not a sample from the policy) and the entropy term of
the frozen BC actor with a small fixed temperature ``alpha_eff``. The loss trains the very tensors the
online :class:`~torchrl_mpc.objectives.EnsembleSACLoss` owns (critic parameters and target parameters), so
online SAC starts from the pretrained critics without any copying.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.utils import distance_loss

from torchrl_mpc.modules.actor import tanh_normal_log_prob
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
    out_keys = ["loss_qvalue", "state_action_value", "target_value", "next_log_prob", "valid_fraction"]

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
    ):
        if not isinstance(sac_loss, EnsembleSACLoss):
            raise ValueError(f"sac_loss must be an EnsembleSACLoss, got {type(sac_loss).__name__}")
        if alpha_eff < 0:
            raise ValueError(f"alpha_eff must be >= 0, got {alpha_eff}")
        if not 0.0 < action_eps < 1.0:
            raise ValueError(f"action_eps must lie in (0, 1), got {action_eps}")
        if reduction not in REDUCTIONS:
            raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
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

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss, meta = self.qvalue_loss(tensordict)
        valid = meta["valid"]
        n_valid = valid.sum().clamp_min(1)
        return TensorDict(
            {
                "loss_qvalue": loss,
                "state_action_value": meta["state_action_value"][:, valid].mean() if valid.any()
                else meta["state_action_value"].new_zeros(()),
                "target_value": meta["target_value"].sum() / n_valid,
                "next_log_prob": torch.where(valid, meta["next_log_prob"], 0.0).sum() / n_valid,
                "valid_fraction": valid.float().mean(),
            },
            [],
        )
