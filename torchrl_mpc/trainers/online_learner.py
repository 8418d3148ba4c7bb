"""The learner side of the online stage: ensemble SAC from a mixed replay, with its counters and its checkpoint.

:class:`OnlineLearner` is what the lockstep and the asynchronous drivers share: it labels each collected
batch for the replay (episode ids, the recorded next action for Soft-SARSA rows, the controller tag),
counts steps, drops and missed ticks per controller, runs SAC updates on the
:class:`~torchrl_mpc.objectives.EnsembleSACLoss` (one critic update per call, the actor and temperature
every ``actor_every`` calls, REDQ's schedule), keeps a CPU copy of the actor for the plants when it learns
on another device, and commits itself (networks, optimisers, warm-up, counters, random states and the
online replay's rows) as one :class:`~torchrl_mpc.persistence.CheckpointStore` generation.

Two optional safety signals, both off by default (the paper's learner): the safety shield's refused actions
as failure transitions (``learn_from_refusals``: :func:`~torchrl_mpc.data.refused_transitions` rows added to
the online replay beside each batch), and a risk critic (``risk_loss``, a
:class:`~torchrl_mpc.objectives.RiskCriticLoss`) updated with every critic update, which can also penalise the
actor (``risk_actor_weight``) and which the shield can warn on (:attr:`OnlineLearner.plant_risk_network`).

On a GPU (``device="cuda"``): fused Adam, target members drawn on the device, losses kept as device tensors
(:attr:`~OnlineLearner.last_losses` reads them), and two opt-in speed-ups of the update, both off by default:
``compile_update`` (``torch.compile``) and ``cudagraphs`` (the update recorded as CUDA graphs and replayed; CUDA
only), LeanRL's recipe (:mod:`~torchrl_mpc.trainers.compiled_update`). Keep the replay on the device too
(``MixedReplayBuffer(device=...)``) so that a sampled batch is never copied from the host. The CPU learner is
untouched by all of it. The GPU path is unverified until ``scripts/gpu_check.sh`` has run on a machine with CUDA.

It knows nothing of the clock or of processes: the drivers (:class:`~torchrl_mpc.trainers.LockstepRunner`,
:class:`~torchrl_mpc.trainers.AsyncRunner`) decide when it records, learns and saves.
"""
from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_mpc.data import (MixedReplayBuffer, add_next_action, check_refusal_causes, check_refusal_rows,
                              refused_transitions)
from torchrl_mpc.envs.task import HandTaskEnv
from torchrl_mpc.keys import CONTROLLER_KEY, POLICY, SHIELD_CAUSE_KEY, SHIELD_CAUSES, SHIELD_INTERVENED_KEY, TRANSITION_KEYS
from torchrl_mpc.persistence import (
    LEARNER_FILE,
    CheckpointError,
    CheckpointStore,
    Generation,
    apply_learner_state,
    buffer_payload,
    learner_state,
    restore_buffer,
    save_learner_state,
)
from torchrl_mpc.persistence.generations import serialize
from torchrl_mpc.trainers.compiled_update import CompiledUpdate, check_cudagraphs_device
from torchrl_mpc.trainers.fingerprint import check_fingerprint
from torchrl_mpc.trainers.rng_state import rng_state, set_rng_state

__all__ = ["ONLINE_EPISODE_OFFSET", "OnlineLearner"]

ONLINE_EPISODE_OFFSET = 1_000_000  # online episode ids start here (offline ids are 0..N-1)
REPLAY_PREFIX = "replay/online"    # the online buffer's chunk files inside a checkpoint generation
_ADAM_IMPL = ("foreach", "fused", "capturable")  # how an Adam steps: this learner's choice, not its checkpoint's
# What every run counts; the drivers add their own keys (next evaluation, wall time, ...) to the same dict,
# so that one checkpoint holds them all.
COUNTERS = ("online_steps", "updates", "actor_updates", "drops", "mpc_drops", "episodes", "mpc_steps",
            "misses_policy", "misses_mpc", "shield_interventions", "refused_transitions", "slipped_ticks",
            # which signal started each of the shield's interventions (SHIELD_CAUSES)
            "shield_predictor_interventions", "shield_risk_interventions", "shield_lookahead_interventions")


class OnlineLearner:
    """Ensemble SAC on a mixed replay, with the run's counters and a crash-safe checkpoint.

    Args:
        actor: the SAC actor (a ``ProbabilisticActor`` writing ``action``), e.g. from
            :func:`~torchrl_mpc.modules.make_actor`; the one ``loss`` was built with.
        loss: an :class:`~torchrl_mpc.objectives.EnsembleSACLoss` (it owns critics, targets and alpha).
        replay: the :class:`~torchrl_mpc.data.MixedReplayBuffer` collected batches go to.

    Keyword Args:
        actor_lr, critic_lr, alpha_lr (float): Adam learning rates (paper: 3e-4, 3e-5, 1e-4).
        actor_warmup_updates (int): actor updates over which its learning rate ramps linearly from ~0
            (paper: 200,000). ``0`` turns the warm-up off. Defaults to ``0``.
        actor_every (int): one actor + temperature update per this many critic updates (1: every one).
            Defaults to ``1``.
        utd (int): critic updates per collected step that :meth:`learn` runs. Defaults to ``8`` (paper).
        device: where the networks, losses and sampled batches live. The plants act with
            :attr:`plant_actor`, a CPU copy refreshed by :meth:`sync_plant_actor` (the actor itself on CPU).
        learn_from_refusals (bool): add the safety shield's refused actions to the online replay as failure
            transitions (the batches must come from a ``SafetyShield(record_refused=True)``; counted in
            ``counters["refused_transitions"]``). Defaults to ``False``.
        refusal_reward (float): their reward. Defaults to a tenth of the hand tasks' drop penalty (``-5``): at the
            full penalty (``HandTaskEnv.drop_penalty``) the refusals, many more than real drops and close to the
            grasp's edge, taught the critics that rotating there is as bad as a drop, and the shielded policy
            stopped rotating (``experiments/safety_learning``, the collapse ablation). A refusal above the drop
            penalty is not a drop to a :class:`~torchrl_mpc.objectives.RiskCriticLoss` built with
            ``failure_reward`` (the penalty).
        refusal_next_observation (str): their next observation, ``"predicted"`` (the twin's) or ``"same"``.
        refusal_terminal (bool): whether they end their episode (``True``, the default) or bootstrap from the
            twin's next observation, a penalty on the refused action alone
            (:func:`~torchrl_mpc.data.refused_transitions`' ``terminal``).
        refusal_causes: which of the shield's signals make a refusal a failure transition, a list of
            :data:`~torchrl_mpc.data.REFUSAL_CAUSES` names (the batches must carry ``shield_cause``), or ``None``
            (default): every one.
        risk_loss: a :class:`~torchrl_mpc.objectives.RiskCriticLoss` built on ``actor``, updated once per critic
            update from the same minibatch, or ``None`` (default). The replay holds no drop flag: build it with
            ``failure_reward`` (the drop penalty) unless the stored keys hold its ``failure`` key.
        risk_lr (float): Adam learning rate of the risk critic. Defaults to ``3e-4``.
        risk_actor_weight (float): the weight :math:`w` of the risk penalty added to the actor's loss
            (:meth:`RiskCriticLoss.actor_penalty <torchrl_mpc.objectives.RiskCriticLoss.actor_penalty>`); ``0``
            (default) leaves the actor's loss as SAC's, unless the risk loss has a ``risk_budget``: then its
            Lagrange multiplier is added to the weight and learned with each actor update (Adam, ``risk_lr``).
        compile_update (bool): ``torch.compile`` the update's two steps (critic; actor + temperature), LeanRL's
            way (:class:`~torchrl_mpc.trainers.compiled_update.CompiledUpdate`). The first updates compile (slow).
            Not with ``risk_loss``. Defaults to ``False`` (eager).
        cudagraphs (bool): record the update's steps as CUDA graphs and replay them (with ``compile_update``: the
            compiled steps), so that one update costs a few launches instead of a few hundred; every sampled
            batch must have the replay's batch size. Needs a CUDA ``device`` (a ``ValueError`` elsewhere). Not with
            ``risk_loss``. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.data import MixedReplayBuffer
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss
        >>> actor = make_actor(4, 2, num_cells=(16,))
        >>> loss = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(16,), ensemble_size=4), target_entropy=-2.0)
        >>> learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8),
        ...                         actor_lr=3e-4, critic_lr=3e-4, alpha_lr=1e-4, utd=2)
        >>> n = 16  # a collected batch: what a TorchRL collector yields, extra keys included
        >>> batch = TensorDict({"observation": torch.randn(n, 4), "action": torch.rand(n, 2) * 2 - 1,
        ...     "collector": {"traj_ids": torch.zeros(n, dtype=torch.int64)},
        ...     "next": {"observation": torch.randn(n, 4), "reward": torch.randn(n, 1),
        ...              "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
        ...              "truncated": torch.zeros(n, 1, dtype=torch.bool), "dropped": torch.zeros(n, 1, dtype=torch.bool),
        ...              "episode_reward": torch.zeros(n, 1)}}, [n])
        >>> stored = learner.record(batch)
        >>> losses = learner.learn(n)
        >>> learner.counters["online_steps"], learner.counters["updates"], sorted(losses)
        (16, 32, ['alpha', 'loss_actor', 'loss_alpha', 'loss_qvalue'])
    """

    def __init__(
        self,
        actor: TensorDictModuleBase,
        loss,
        replay: MixedReplayBuffer,
        *,
        actor_lr: float,
        critic_lr: float,
        alpha_lr: float,
        actor_warmup_updates: int = 0,
        actor_every: int = 1,
        utd: int = 8,
        device: torch.device | str = "cpu",
        learn_from_refusals: bool = False,
        refusal_reward: float = HandTaskEnv.drop_penalty / 10,
        refusal_next_observation: str = "predicted",
        refusal_terminal: bool = True,
        refusal_causes=None,
        risk_loss=None,
        risk_lr: float = 3e-4,
        risk_actor_weight: float = 0.0,
        compile_update: bool = False,
        cudagraphs: bool = False,
    ):
        for name, value in dict(actor_lr=actor_lr, critic_lr=critic_lr, alpha_lr=alpha_lr, risk_lr=risk_lr).items():
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name}={value!r} is not allowed: it must be a number > 0")
        for name, value, low in (("actor_warmup_updates", actor_warmup_updates, 0), ("actor_every", actor_every, 1),
                                 ("utd", utd, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}={value!r} is not allowed: it must be an integer >= {low}")
        if isinstance(refusal_reward, bool) or not isinstance(refusal_reward, (int, float)) \
                or not math.isfinite(refusal_reward):
            raise ValueError(f"refusal_reward={refusal_reward!r} is not allowed: it must be a finite number")
        check_refusal_rows(refusal_next_observation, refusal_terminal, prefix="refusal_")
        if isinstance(risk_actor_weight, bool) or not isinstance(risk_actor_weight, (int, float)) \
                or not risk_actor_weight >= 0:
            raise ValueError(f"risk_actor_weight={risk_actor_weight!r} is not allowed: it must be a number >= 0")
        if risk_actor_weight > 0 and risk_loss is None:
            raise ValueError(f"risk_actor_weight={risk_actor_weight} penalises the actor by a risk critic: give risk_loss")
        for name, value in dict(compile_update=compile_update, cudagraphs=cudagraphs).items():
            if not isinstance(value, bool):
                raise ValueError(f"{name}={value!r} is not allowed: it must be True or False")
        check_cudagraphs_device(cudagraphs, device)
        if (compile_update or cudagraphs) and risk_loss is not None:
            raise ValueError("compile_update and cudagraphs cover the SAC update only, not the risk critic: "
                             "use them with risk_loss=None, or the eager update with a risk critic")
        self.learn_from_refusals, self.refusal_reward = bool(learn_from_refusals), float(refusal_reward)
        self.refusal_next_observation, self.refusal_terminal = refusal_next_observation, refusal_terminal
        self.refusal_causes = check_refusal_causes(refusal_causes)
        self.risk_actor_weight = float(risk_actor_weight)
        self.device = torch.device(device)
        self.actor, self.loss, self.replay = actor.to(self.device), loss.to(self.device), replay
        self.actor_every, self.utd = actor_every, utd
        # The plants act with a CPU copy of the actor; on a CPU learner it is the actor itself.
        self.plant_actor = self.actor if self.device.type == "cpu" else copy.deepcopy(self.actor).cpu()
        self.compile_update, self.cudagraphs = compile_update, cudagraphs
        self.optimizers = dict(
            actor=self._adam(loss.actor_network_params.values(True, True), actor_lr, in_graph=False),
            critic=self._adam(loss.qvalue_network_params.values(True, True), critic_lr, in_graph=True),
            alpha=self._adam([loss.log_alpha], alpha_lr, in_graph=True),
        )
        self.risk_loss = risk_loss.to(self.device) if risk_loss is not None else None
        # What the shield on the plants warns with: the risk network itself on a CPU learner, else a CPU copy.
        self.plant_risk_network = None
        if risk_loss is not None:
            self.optimizers["risk"] = torch.optim.Adam(list(risk_loss.risk_network.parameters()), lr=risk_lr)
            if risk_loss.risk_budget is not None:
                self.optimizers["lagrange"] = torch.optim.Adam([risk_loss.log_lagrange], lr=risk_lr)
            network = self.risk_loss.risk_network
            self.plant_risk_network = network if self.device.type == "cpu" else copy.deepcopy(network).cpu()
        # How each optimiser steps (fused, capturable, foreach) is this learner's, not its checkpoint's: restore()
        # puts these back after loading a state written elsewhere (a GPU learner's checkpoint on a CPU one, say).
        self._optimizer_impl = {name: [{k: g[k] for k in _ADAM_IMPL} for g in opt.param_groups]
                                for name, opt in self.optimizers.items()}
        warmup = max(actor_warmup_updates, 1)
        self.actor_warmup = torch.optim.lr_scheduler.LambdaLR(self.optimizers["actor"],
                                                              lambda k: min(1.0, (k + 1) / warmup))
        self.counters: dict[str, Any] = dict.fromkeys(COUNTERS, 0)
        # Floats on CPU; 0-dim device tensors elsewhere, read by last_losses (reading one waits for the device).
        self._last_losses: dict[str, float | torch.Tensor] = dict(
            loss_actor=float("nan"), loss_qvalue=float("nan"), loss_alpha=float("nan"), alpha=float("nan"))
        if risk_loss is not None:
            self._last_losses.update(loss_risk=float("nan"), risk_penalty=float("nan"))
            if risk_loss.risk_budget is not None:
                self._last_losses.update(lagrange=float("nan"))
        self._value = _item if self.device.type == "cpu" else _detached
        self.compiled = (CompiledUpdate(self.loss, self.optimizers, compile=compile_update, cudagraphs=cudagraphs,
                                        device=self.device) if compile_update or cudagraphs else None)
        self._traj_offset = 0

    def _adam(self, params, lr: float, *, in_graph: bool) -> torch.optim.Adam:
        """Adam as this learner steps it: PyTorch's default on CPU (the paper's learner, unchanged); fused on CUDA;
        capturable where a CUDA graph records its step (compiled steps leave that to the compiler, as LeanRL does)."""
        params = list(params)
        if self.device.type != "cuda":
            return torch.optim.Adam(params, lr=lr)
        if in_graph and self.compile_update:
            return torch.optim.Adam(params, lr=lr, capturable=self.cudagraphs)
        return torch.optim.Adam(params, lr=lr, fused=True, capturable=in_graph and self.cudagraphs)

    @property
    def recording(self) -> bool:
        """Whether the next updates may record CUDA graphs (``cudagraphs=True``, before the capture and after a
        restore): meanwhile no other thread may use the GPU, so a driver that writes the replay from another
        thread keeps those writes out of these updates (:class:`~torchrl_mpc.trainers.AsyncRunner` does)."""
        return self.compiled is not None and self.compiled.recording

    @property
    def last_losses(self) -> dict[str, float]:
        """The latest value of each loss (``nan`` before the first update), as floats. On an accelerator the
        updates keep them as device tensors and this reads them: it waits for the device, once per call."""
        return {name: float(value) for name, value in self._last_losses.items()}

    # -- collected data ---------------------------------------------------------------------------------
    def new_collector(self) -> None:
        """Call before the batches of a new collector: it numbers its trajectories from 0 again."""
        self._traj_offset = self.counters["episodes"]

    def record(self, batch: TensorDictBase) -> TensorDictBase:
        """Label a collected batch, count it, and write its transitions to the replay; returns what was stored.

        Labels: ``controller`` (:data:`~torchrl_mpc.keys.POLICY` on every step when no scaffold acted),
        ``episode_id`` (the collector's trajectory ids, unique across collectors and offset from the
        offline ids), ``episode_return`` and the recorded next action (Soft-SARSA's rows). Counts: steps,
        drops (and those in MPC steps), MPC steps, the safety shield's interventions and missed ticks per
        controller (a wall-clock plant's ``deadline_missed``; none in lockstep). With ``learn_from_refusals``, the
        shield's refusals are stored too, after the batch's own rows, as failure transitions.
        """
        steps, counters = batch.numel(), self.counters
        if CONTROLLER_KEY not in batch.keys():
            batch.set(CONTROLLER_KEY, torch.full(batch.shape, POLICY, dtype=torch.int64))
        traj = batch["collector", "traj_ids"] + self._traj_offset
        counters["episodes"] = max(counters["episodes"], int(traj.max()) + 1)
        batch.set("episode_id", traj + ONLINE_EPISODE_OFFSET)
        batch.set("episode_return", batch["next", "episode_reward"].reshape(batch.shape))
        add_next_action(batch)
        counters["online_steps"] += steps
        by_mpc = batch[CONTROLLER_KEY] != POLICY
        dropped = batch["next", "dropped"].reshape(batch.shape)
        counters["drops"] += int(dropped.sum())
        counters["mpc_drops"] += int((dropped & by_mpc).sum())
        counters["mpc_steps"] += int(by_mpc.sum())
        if SHIELD_INTERVENED_KEY in batch.keys():  # MPC chunks the shield started (their steps are MPC steps too)
            counters["shield_interventions"] += int(batch[SHIELD_INTERVENED_KEY].sum())
        if SHIELD_CAUSE_KEY in batch.keys():
            causes = torch.bincount(batch[SHIELD_CAUSE_KEY].reshape(-1).cpu(), minlength=len(SHIELD_CAUSES)).tolist()
            for name, count in zip(SHIELD_CAUSES[1:], causes[1:]):
                counters[f"shield_{name}_interventions"] += count
        missed = batch.get(("next", "deadline_missed"), None)
        if missed is not None:
            missed = missed.reshape(batch.shape)
            counters["misses_policy"] += int((missed & ~by_mpc).sum())
            counters["misses_mpc"] += int((missed & by_mpc).sum())
        slipped = batch.get(("next", "slipped_ticks"), None)
        if slipped is not None:  # a simulated plant that fell behind the wall clock (see MujocoPlant)
            counters["slipped_ticks"] += int(slipped.sum())
        transitions = batch.select(*TRANSITION_KEYS, strict=True).reshape(-1)
        if self.learn_from_refusals:
            refused = refused_transitions(batch, reward=self.refusal_reward,
                                          next_observation=self.refusal_next_observation,
                                          causes=self.refusal_causes, terminal=self.refusal_terminal)
            counters["refused_transitions"] += refused.shape[0]
            transitions = torch.cat([transitions, refused.to(transitions.device)])
        self.replay.extend(transitions)
        return transitions

    # -- learning ---------------------------------------------------------------------------------------
    def update(self, batch: TensorDictBase | None = None) -> dict[str, float | torch.Tensor]:
        """One critic update (from ``batch``, or a fresh sample of the replay); every ``actor_every``-th
        also updates the actor and the temperature. Returns the losses (kept for :attr:`last_losses`): floats
        on CPU, 0-dim device tensors on an accelerator (no update waits for the device to read them)."""
        if batch is None:
            batch = self.replay.sample()
        batch = batch.to(self.device)
        if self.compiled is not None:
            return self._update_compiled(batch)
        loss, optimizers, value = self.loss, self.optimizers, self._value
        loss_q, _ = loss.qvalue_loss(batch)
        optimizers["critic"].zero_grad(set_to_none=True)
        loss_q.backward()
        optimizers["critic"].step()
        loss.update_target_params()
        self.counters["updates"] += 1
        out = dict(loss_qvalue=value(loss_q))
        risk = self.risk_loss
        if risk is not None:
            loss_risk, _ = risk.risk_loss(batch)
            optimizers["risk"].zero_grad(set_to_none=True)
            loss_risk.backward()
            optimizers["risk"].step()
            risk.update_target_params()
            out.update(loss_risk=value(loss_risk))
        if self.counters["updates"] % self.actor_every == 0:
            loss_pi, meta = loss.actor_loss(batch)
            loss_alpha, _ = loss.alpha_loss(meta["log_prob"])
            optimizers["actor"].zero_grad(set_to_none=True)
            optimizers["alpha"].zero_grad(set_to_none=True)
            total = loss_pi + loss_alpha
            constrained = risk is not None and risk.risk_budget is not None
            if self.risk_actor_weight > 0 or constrained:
                # The risk critic's parameters are detached in the penalty: it moves the actor only.
                penalty, _ = risk.actor_penalty(batch, meta["action"])
                total = total + (self.risk_actor_weight + risk.lagrange) * penalty
                out.update(risk_penalty=value(penalty))
                if constrained:  # the multiplier grows while the actor is riskier than the budget
                    loss_lagrange, _ = risk.lagrange_loss(penalty)
                    optimizers["lagrange"].zero_grad(set_to_none=True)
                    total = total + loss_lagrange
            total.backward()  # the losses reach disjoint parameters (EnsembleSACLoss, RiskCriticLoss.actor_penalty)
            optimizers["actor"].step()
            optimizers["alpha"].step()
            if constrained:
                optimizers["lagrange"].step()
                out.update(lagrange=value(risk.lagrange))
            self.actor_warmup.step()
            self.counters["actor_updates"] += 1
            out.update(loss_actor=value(loss_pi), loss_alpha=value(loss_alpha), alpha=value(loss.alpha))
        self._last_losses.update(out)
        return out

    def _update_compiled(self, batch: TensorDictBase) -> dict[str, float | torch.Tensor]:
        """:meth:`update` through :attr:`compiled` (the same schedule and steps, compiled and/or graph-replayed)."""
        counters, value = self.counters, self._value
        out = dict(loss_qvalue=value(self.compiled.critic(batch)["loss_qvalue"]))
        counters["updates"] += 1
        if counters["updates"] % self.actor_every == 0:
            losses = self.compiled.actor(batch)
            self.optimizers["actor"].step()  # eager: its learning rate follows the warm-up
            self.actor_warmup.step()
            counters["actor_updates"] += 1
            out.update({name: value(losses[name]) for name in ("loss_actor", "loss_alpha", "alpha")})
        self._last_losses.update(out)
        return out

    def learn(self, steps: int) -> dict[str, float]:
        """``utd * steps`` updates once the replay can be sampled (none before), then refresh the plants' actor."""
        if self.replay.can_sample():
            for _ in range(self.utd * steps):
                self.update()
            self.sync_plant_actor()
        return dict(self.last_losses)

    def _own_optimizer_impl(self) -> None:
        """Put back how this learner's optimisers step after a load (which takes the saved groups' flags), and
        move each step counter where that implementation keeps it (the device when fused or capturable)."""
        for name, optimizer in self.optimizers.items():
            for group, impl in zip(optimizer.param_groups, self._optimizer_impl[name]):
                group.update(impl)
                on_device = bool(impl.get("fused")) or bool(impl.get("capturable"))
                for param in group["params"]:
                    state = optimizer.state.get(param, {})
                    step = state.get("step")
                    if torch.is_tensor(step):
                        state["step"] = step.to(param.device if on_device else "cpu")

    def sync_plant_actor(self) -> None:
        """Copy the learned weights into :attr:`plant_actor` (nothing to do on a CPU learner)."""
        if self.plant_actor is not self.actor:
            self.plant_actor.load_state_dict(self.actor.state_dict())
        if self.risk_loss is not None and self.plant_risk_network is not self.risk_loss.risk_network:
            self.plant_risk_network.load_state_dict(self.risk_loss.risk_network.state_dict())

    # -- state ------------------------------------------------------------------------------------------
    def components(self) -> dict[str, Any]:
        """Everything with a state that a checkpoint saves, by the names checkpoints have always used."""
        risk = dict(risk_loss=self.risk_loss) if self.risk_loss is not None else {}
        return dict(actor=self.actor, sac_loss=self.loss, actor_warmup=self.actor_warmup, **risk,
                    **{f"optim_{name}": opt for name, opt in self.optimizers.items()})

    def save(self, store: CheckpointStore, *, fingerprint: Mapping, extra: Mapping[str, Any] | None = None,
             meta: Mapping[str, Any] | None = None, files: Mapping[str, bytes] | None = None) -> Generation:
        """Commit one checkpoint generation: the learner, ``extra`` components (e.g. the chunk schedule),
        the counters, the random states and the online replay's rows. ``fingerprint`` (the settings that
        define the run) is stored for :meth:`restore` to compare; ``meta`` goes to the manifest; ``files``
        (name -> bytes, e.g. the run's CSV records) are committed in the same generation."""
        replay_files, replay_meta = buffer_payload(self.replay.online_buffer, REPLAY_PREFIX)
        files = {**(files or {}), **replay_files}
        files[LEARNER_FILE] = learner_state(**self.components(), **(extra or {}), counters=dict(self.counters),
                                            rng=rng_state(), config=dict(fingerprint))
        return store.save(files, meta=dict(meta or {}, counters=dict(self.counters), replay=replay_meta))

    def restore(self, generation: Generation, *, fingerprint: Mapping, extra: Mapping[str, Any] | None = None,
                retired: Mapping[str, Mapping[str, Any]] | None = None,
                introduced: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        """Resume from a verified generation written by :meth:`save`.

        Refuses (``ValueError``) a checkpoint whose fingerprint differs from ``fingerprint`` (settings
        listed in ``retired`` are accepted at their retired value, those in ``introduced`` at their neutral one: see
        :func:`~torchrl_mpc.trainers.check_fingerprint`), and (``CheckpointError``) one whose replay length
        disagrees with its counters.
        """
        source = generation.path
        state = generation.load(LEARNER_FILE)
        check_fingerprint(state.get("config", {}), fingerprint, source, retired=retired, introduced=introduced)
        rest = apply_learner_state(state, source=str(source), **self.components(), **(extra or {}))
        self._own_optimizer_impl()
        if self.compiled is not None:
            self.compiled.reset()  # the graphs hold the optimisers' replaced state tensors
        self.counters.update(rest["counters"])
        for key in COUNTERS:  # a checkpoint of an older run may lack a counter that is new
            self.counters.setdefault(key, 0)
        set_rng_state(rest["rng"])
        restore_buffer(self.replay.online_buffer, generation, REPLAY_PREFIX, generation.meta["replay"])
        capacity = self.replay.online_buffer.storage.max_size
        rows = self.counters["online_steps"] + self.counters["refused_transitions"]  # the refusals have rows too
        if len(self.replay.online_buffer) != min(rows, capacity):
            raise CheckpointError(f"{source}: the online replay holds {len(self.replay.online_buffer)} rows but the "
                                  f"counters say {self.counters['online_steps']} online steps and "
                                  f"{self.counters['refused_transitions']} refused transitions; the checkpoint is "
                                  "inconsistent")
        self.sync_plant_actor()

    def _snapshot_components(self, fingerprint: Mapping) -> dict[str, Any]:
        risk = dict(risk_loss=self.risk_loss) if self.risk_loss is not None else {}
        return dict(actor=self.actor, sac_loss=self.loss, **risk, config=dict(fingerprint), counters=dict(self.counters))

    def snapshot_bytes(self, *, fingerprint: Mapping, **extra: Any) -> bytes:
        """What :meth:`save_snapshot` writes (with ``extra`` entries), serialized now: it does not change as training
        goes on."""
        return bytes(serialize(learner_state(**self._snapshot_components(fingerprint), **extra)))

    def save_snapshot(self, path, *, fingerprint: Mapping) -> None:
        """The learner alone (actor, critics, targets, temperature) as one file, e.g. at 20 online minutes."""
        save_learner_state(path, **self._snapshot_components(fingerprint))


def _item(value: torch.Tensor) -> float:
    return value.item()


def _detached(value: torch.Tensor) -> torch.Tensor:
    return value.detach()
