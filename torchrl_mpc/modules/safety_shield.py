"""An MPC safety shield: check the learned policy on the twin every step, hand control to the MPC before a drop.

Each step, per env, :class:`SafetyShield` asks the learned policy for its action, then plays the
policy forward on the digital twin for ``lookahead`` control steps: the twin starts from the measured
state (as the MPC's does), takes the proposed action, and at every later step the policy acts on the
observation the twin's predicted state would give (closed loop, as on the rig). If the object leaves
the hand anywhere on that look-ahead (the MPC's drop rule, :func:`predicted_drop`, with the task's
radius, 0.10 m, unless ``drop_radius`` is set tighter), the shield does not send the policy's action: the MPC
takes over for ``chunk_length`` steps, from its prior (``is_init``), then hands back.

What takes over is the ``fallback``: ``"mpc"`` (the MPC's chunk, as above), ``"hold"`` (the last joint
command is held for the chunk: the fingers stop, keeping their grip), or ``"safer"`` (each step of the chunk
the MPC plans, and its plan and the hold are both played forward on the twin; the MPC's action is sent unless
its plan is predicted to drop and the hold is not, else whichever keeps the object longest and nearest).

Every step carries ``controller`` (0 policy, 1 MPC: the same tag as MPC guidance, so in training the
shield's MPC chunks go to the replay like any MPC chunk), ``shield_intervened`` (a drop was predicted:
this step started an MPC chunk), ``shield_cause`` (which signal started it, an index into
:data:`~torchrl_mpc.keys.SHIELD_CAUSES`: the drop predictor, the risk warning or the twin's look-ahead, checked in
that order; 0 where none did), ``shield_hold`` (the step held the last command: the ``hold`` and
``safer`` fallbacks; still tagged ``controller`` = MPC, the scaffolding's step and not the policy's)
and ``shield_ms`` (the wall time of the step's decision: the
policy, the look-ahead and, when it acts, the fallback's plan and look-aheads). :attr:`SafetyShield.stats`
counts checks, interventions, steps per controller (``mpc_steps``: every fallback step) and held steps
(``hold_steps``); :meth:`SafetyShield.decision_ms` gives the timings.

The twin's prediction is nominal (no latency, nominal friction and masses): it misses drops the
reality gap causes, and it flags some that would not happen. ``drop_radius`` trades the two. A
``drop_predictor`` (:class:`~torchrl_mpc.modules.DropPredictor`, fitted on the plant's own rollouts) is a
second, earlier warning: when it warns on the measured state and the proposed action, the fallback takes
over without the look-ahead (counted in ``stats["predictor_interventions"]``). A ``risk_critic`` (the network of
a :class:`~torchrl_mpc.objectives.RiskCriticLoss`, learned from the replay's drops) is a third: where its drop
probability for the proposed action is above ``risk_threshold``, the fallback takes over, again without the
look-ahead (``stats["risk_interventions"]``); every step then carries that probability as ``shield_risk``.

The blocked action is data: with ``record_refused=True`` every step also carries ``shield_refused_action`` (the
policy's action the shield did not send, on the steps that started a chunk; zeros elsewhere) and
``shield_predicted_observation`` (the observation the twin predicts one step after that action). The learner
(:class:`~torchrl_mpc.trainers.OnlineLearner` with ``learn_from_refusals``, through
:func:`~torchrl_mpc.data.refused_transitions`) turns them into failure transitions for the policy; the step
itself, acted by the fallback, stays the MPC's.

Action smoothing (off by default): with ``action_ema=beta`` the policy's steps send an exponential moving average
of the commands, ``a_sent = beta * clip(a_policy) + (1 - beta) * a_last``, as deployed in-hand policies do for
stability (DeXtreme). ``a_last`` is the plant's last command (the measured state's ``last_command``): after a
fallback chunk the average restarts from the MPC's last action, after a reset from the home pose's. The fallback's
steps pass through unsmoothed. Every check (the look-ahead, whose later policy steps are smoothed the same way on the
twin, the drop predictor, the risk critic) judges the smoothed action, the one the plant would receive, and that is
the action a refusal records.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Composite, Unbounded

from torchrl_mpc.envs.hardware import CONTROL_DT
from torchrl_mpc.envs.instability import divergences
from torchrl_mpc.envs.measured_state import MEASURED_STATE_DIM, MEASURED_STATE_KEY, MEASURED_STATE_LAYOUT
from torchrl_mpc.envs.rotations import twist_angle
from torchrl_mpc.envs.scene import action_to_targets, targets_to_action
from torchrl_mpc.envs.task import DROP_RADIUS, ROTATION_OBS_DIM, obs_slices
from torchrl_mpc.envs.twin import DigitalTwin
from torchrl_mpc.keys import (
    CONTROLLER_KEY,
    MPC,
    POLICY,
    PREDICTED_OBSERVATION_KEY,
    REFUSED_ACTION_KEY,
    RISK_KEY,
    SHIELD_CAUSE_KEY,
    SHIELD_CAUSES,
    SHIELD_INTERVENED_KEY,
)
from torchrl_mpc.modules.costs import drop_margin
from torchrl_mpc.modules.drop_predictor import DropPredictor
from torchrl_mpc.modules.mpc import MPCPolicy
from torchrl_mpc.modules.risk_quantile import RunningQuantile

__all__ = ["SafetyShield", "FALLBACKS"]

_OBS = obs_slices()
_SHIELD_KEYS = (SHIELD_INTERVENED_KEY, SHIELD_CAUSE_KEY, "shield_hold", "shield_ms")
FALLBACKS = ("mpc", "hold", "safer")


def _commanding(targets: np.ndarray) -> np.ndarray:
    """The env actions (clipped to the action box) that command joint ``targets`` (``(..., 16)``, rad)."""
    return np.clip(targets_to_action(targets), -1.0, 1.0)


def _holding(measured: np.ndarray) -> np.ndarray:
    """The actions that hold the last joint command of measured states ``(..., MEASURED_STATE_DIM)``."""
    return _commanding(measured[..., MEASURED_STATE_LAYOUT["last_command"]])


class SafetyShield(TensorDictModuleBase):
    """Run ``policy`` unless the twin predicts its next actions drop the object; then run ``mpc`` for a chunk.

    Args:
        policy: the learned policy (a TensorDict module reading ``observation``, writing ``action``).
        mpc: the MPC that takes over (an :class:`MPCPolicy`).

    Keyword Args:
        twins: the twin(s) the look-ahead runs on (default: the MPC's own). Each must model the 16-joint hand
            and the same object as the MPC's twin. With several (e.g. the nominal twin and a pessimistic one at
            the edges of the reality gap, ``DigitalTwin(params=...)``), a drop predicted on any of them counts.
        edge_twin: parameters of one more twin to check on (``DigitalTwin(params=edge_twin)`` of the MPC twin's
            object and timestep, e.g. ``dict(object_friction=0.3, object_mass=0.2, gain_scale=0.6)``, the gap's
            worst edges); ``None``: none.
        lookahead: control steps played forward per check (>= 1; 5 = 0.5 s).
        chunk_length: steps the fallback keeps control once it takes over (>= 1).
        fallback: what takes over: ``"mpc"`` (the MPC's chunk), ``"hold"`` (the last joint command held) or
            ``"safer"`` (per step, the MPC's action or the hold, whichever the twin predicts keeps the object).
        drop_radius: the look-ahead counts a drop when the object gets further than this from the palm
            centre, or below the palm (default: the task's rule, 0.10 m).
        drop_predictor: a :class:`~torchrl_mpc.modules.DropPredictor` (or the path of one it saved): where it
            warns, the fallback takes over without asking the twin; ``None``: the twin's look-ahead alone.
        risk_critic: a TensorDict module reading the observation and the action and writing the logit of the
            drop probability at ``risk_logit_key`` (trailing entries, e.g. ensemble members, are averaged), such
            as :class:`~torchrl_mpc.objectives.RiskCriticLoss`'s ``risk_network``; where the probability of the
            proposed action is above ``risk_threshold`` the fallback takes over without asking the twin.
            ``None``: no risk warning.
        risk_threshold: the drop probability above which the risk critic warns, in ``(0, 1)``; or a
            :class:`~torchrl_mpc.modules.RunningQuantile`: it warns above that quantile of the risks it scored on its
            recent steps (the critic's level differs from plant to plant; its ranking carries over better).
        risk_logit_key: where the risk critic writes its logit.
        action_ema: ``None`` (default): the policy's action is sent as it is; a weight ``beta`` in ``(0, 1]``: the
            policy's steps send ``beta * action + (1 - beta) * last command`` (1: no smoothing). The fallback's
            steps are never smoothed.
        record_refused: write ``shield_refused_action`` and ``shield_predicted_observation`` on every step
            (the learner's failure transitions); ``False`` (default) keeps the outputs as they were.
        observation_dim: the policy's observation size (the predicted observation's; 60 for rotation, 61 with
            the reorientation goal, which the prediction carries over).
        observation_key, action_key, is_init_key, measured_state_key: tensordict keys.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_mpc.envs import make_env
        >>> from torchrl_mpc.modules import make_allegro_mpc
        >>> env = make_env("rotation", gap="nominal", seed=0)
        >>> mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, seed=0)
        >>> hold = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])
        >>> shield = SafetyShield(hold, mpc, lookahead=3)
        >>> td = env.rollout(4, shield)
        >>> td["controller"].shape, shield.stats["policy_steps"] + shield.stats["mpc_steps"]
        (torch.Size([4]), 4)
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        mpc: MPCPolicy,
        *,
        twins: DigitalTwin | Sequence[DigitalTwin] | None = None,
        edge_twin: Mapping[str, float] | None = None,
        lookahead: int = 5,
        chunk_length: int = 10,
        fallback: str = "mpc",
        drop_radius: float | None = None,
        drop_predictor: DropPredictor | str | None = None,
        risk_critic: TensorDictModuleBase | None = None,
        risk_threshold: float = 0.5,
        risk_logit_key="risk_logit",
        action_ema: float | None = None,
        record_refused: bool = False,
        observation_dim: int = ROTATION_OBS_DIM,
        observation_key="observation",
        action_key="action",
        is_init_key="is_init",
        measured_state_key=MEASURED_STATE_KEY,
    ):
        super().__init__()
        if not isinstance(mpc, MPCPolicy):
            raise TypeError(f"SafetyShield needs an MPCPolicy to take over (it reads its twin and drop rule), "
                            f"got {type(mpc).__name__}")
        twins = [mpc.twin] if twins is None else [twins] if isinstance(twins, DigitalTwin) else list(twins)
        if edge_twin:
            twins.append(DigitalTwin(mpc.twin.object, timestep=mpc.twin.timestep, params=dict(edge_twin)))
        if not twins:
            raise ValueError("SafetyShield needs at least one twin for its look-ahead (twins=None: the MPC's)")
        for twin in twins:
            if not isinstance(twin, DigitalTwin):
                raise TypeError(f"SafetyShield needs a DigitalTwin for its look-ahead, got {type(twin).__name__}")
            if twin.model.nu != 16 or twin.index.joint_qpos.size != 16:
                raise ValueError(f"the shield's twin has {twin.model.nu} actuators; the Allegro tasks command 16 joints")
            if twin.object.name != mpc.twin.object.name:
                raise ValueError(f"the shield's twin holds {twin.object.name!r} but the MPC plans for "
                                 f"{mpc.twin.object.name!r}: both must model the object in the hand")
        if isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 1:
            raise ValueError(f"lookahead must be a positive number of control steps, got {lookahead!r}")
        if isinstance(chunk_length, bool) or not isinstance(chunk_length, int) or chunk_length < 1:
            raise ValueError(f"chunk_length must be a positive number of control steps, got {chunk_length!r}")
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback must be one of {FALLBACKS}, got {fallback!r}")
        if drop_radius is not None and not 0.0 < drop_radius <= DROP_RADIUS:
            raise ValueError(f"drop_radius must be in (0, {DROP_RADIUS}] m (the task's drop rule), got {drop_radius!r}")
        if isinstance(drop_predictor, (str, bytes)) or hasattr(drop_predictor, "__fspath__"):
            drop_predictor = DropPredictor.load(drop_predictor)
        if drop_predictor is not None and not isinstance(drop_predictor, DropPredictor):
            raise TypeError(f"drop_predictor must be a DropPredictor or the path of one, "
                            f"got {type(drop_predictor).__name__}")
        if not isinstance(risk_threshold, RunningQuantile) and (
                isinstance(risk_threshold, bool) or not isinstance(risk_threshold, (int, float))
                or not 0.0 < risk_threshold < 1.0):
            raise ValueError(f"risk_threshold must be a probability in (0, 1) or a RunningQuantile (a quantile of the "
                             f"critic's recent values), got {risk_threshold!r}")
        if action_ema is not None and (isinstance(action_ema, bool) or not isinstance(action_ema, (int, float))
                                       or not 0.0 < action_ema <= 1.0):
            raise ValueError(f"action_ema must be None (no smoothing) or the new action's weight in (0, 1] "
                             f"(1: no smoothing), got {action_ema!r}")
        self.action_ema = None if action_ema is None else float(action_ema)
        self.policy, self.mpc, self.twins = policy, mpc, twins
        self.drop_predictor = drop_predictor
        if not isinstance(risk_threshold, RunningQuantile):
            risk_threshold = float(risk_threshold)
        self.risk_critic, self.risk_threshold, self.risk_logit_key = risk_critic, risk_threshold, risk_logit_key
        self.record_refused, self.observation_dim = bool(record_refused), int(observation_dim)
        self.lookahead, self.chunk_length, self.fallback = lookahead, chunk_length, fallback
        self.drop_radius = DROP_RADIUS if drop_radius is None else float(drop_radius)
        self.observation_key, self.action_key, self.is_init_key = observation_key, action_key, is_init_key
        self.measured_state_key = measured_state_key
        self.in_keys = list(dict.fromkeys([observation_key, measured_state_key, is_init_key]
                                          + list(policy.in_keys) + list(mpc.in_keys)))
        self.out_keys = list(dict.fromkeys(list(policy.out_keys) + list(mpc.out_keys)
                                           + [CONTROLLER_KEY, *_SHIELD_KEYS] + self._extra_keys()))
        self._datas = [twin.make_data() for twin in twins]
        self._substeps = [int(round(CONTROL_DT / twin.model.opt.timestep)) for twin in twins]
        self._palm = self._datas[0].site_xpos[twins[0].index.palm_site].copy()
        self._remaining: dict[int, int] = {}  # per env row: MPC steps left in the current intervention
        self.stats = dict(checks=0, interventions=0, predictor_interventions=0, policy_steps=0, mpc_steps=0,
                          hold_steps=0)
        if risk_critic is not None:
            self.stats["risk_interventions"] = 0
        self._decision_ms: list[float] = []

    @property
    def spec(self) -> Composite:
        spec = self.mpc.spec.clone()
        spec[CONTROLLER_KEY] = Bounded(POLICY, MPC, shape=(), dtype=torch.int64)
        spec["shield_intervened"] = Binary(shape=(), dtype=torch.bool)
        spec[SHIELD_CAUSE_KEY] = Bounded(0, len(SHIELD_CAUSES) - 1, shape=(), dtype=torch.int64)
        spec["shield_hold"] = Binary(shape=(), dtype=torch.bool)
        spec["shield_ms"] = Unbounded((), dtype=torch.float32)
        if self.risk_critic is not None:
            spec[RISK_KEY] = Bounded(0.0, 1.0, shape=(), dtype=torch.float32)
        if self.record_refused:
            spec[REFUSED_ACTION_KEY] = Bounded(-1.0, 1.0, shape=(16,), dtype=torch.float32)
            spec[PREDICTED_OBSERVATION_KEY] = Unbounded((self.observation_dim,), dtype=torch.float32)
        return spec

    def _extra_keys(self) -> list[str]:
        """The optional outputs: the risk of the proposed action, the refused action and its predicted outcome."""
        return ([RISK_KEY] if self.risk_critic is not None else []) + (
            [REFUSED_ACTION_KEY, PREDICTED_OBSERVATION_KEY] if self.record_refused else [])

    def reset(self) -> None:
        """Forget every env's intervention and the counters (an adaptive risk threshold keeps its window of risks)."""
        self._remaining = {}
        self.stats = {key: 0 for key in self.stats}
        self._decision_ms = []

    @property
    def intervention_rate(self) -> float:
        """Interventions per policy check (0 before any check)."""
        return self.stats["interventions"] / max(self.stats["checks"], 1)

    def decision_ms(self, percentile: float) -> float:
        """A percentile of the per-step decision time (ms) over every step so far (nan before any)."""
        return float(np.percentile(self._decision_ms, percentile)) if self._decision_ms else math.nan

    # -- the look-ahead -----------------------------------------------------------------------
    def _twin_observation(self, twin: DigitalTwin, data: mujoco.MjData, prev_obs: np.ndarray, prev_quat: np.ndarray,
                          action: np.ndarray) -> np.ndarray:
        """The observation ``twin``'s state in ``data`` would give after ``action``, continuing ``prev_obs``."""
        idx = twin.index
        a, v = idx.object_qpos, idx.object_dof
        quat = data.qpos[a + 3 : a + 7].copy()
        obs = prev_obs.copy()
        obs[_OBS["joint_pos"]] = data.qpos[idx.joint_qpos]
        obs[_OBS["object_pos_rel_palm"]] = data.qpos[a : a + 3] - self._palm
        obs[_OBS["object_quat"]] = quat
        # psi accumulates the twist since the last observation (the task unwraps it the same way).
        delta = twist_angle(prev_quat, quat)
        obs[_OBS["psi_prev"]] = prev_obs[_OBS["psi"]]
        obs[_OBS["psi"]] = prev_obs[_OBS["psi"]] + self.mpc.direction * delta
        obs[_OBS["joint_vel"]] = data.qvel[idx.joint_dof]
        obs[_OBS["object_linvel"]] = data.qvel[v : v + 3]
        obs[_OBS["prev_action"]] = action
        return obs

    def _smoothed(self, actions: np.ndarray, last: np.ndarray) -> np.ndarray:
        """The commands the EMA sends for the policy's ``actions`` (clipped as the plant would) after ``last``."""
        beta = self.action_ema
        return beta * np.clip(actions, -1.0, 1.0) + (1.0 - beta) * last

    def _predicts_drop(self, obs: np.ndarray, measured: np.ndarray, action: np.ndarray, device) -> bool:
        """Play the policy forward on every twin from ``measured``, starting with ``action``."""
        return any(self._lookahead(k, measured, action, obs=obs, device=device)[0] < self.lookahead
                   for k in range(len(self.twins)))

    def _open_loop_outlook(self, measured: np.ndarray, actions: np.ndarray) -> tuple[int, float]:
        """The worst over the twins of :meth:`_lookahead` for an open-loop action sequence (the last held)."""
        return min(self._lookahead(k, measured, actions) for k in range(len(self.twins)))

    def _lookahead(self, k: int, measured: np.ndarray, actions: np.ndarray, *, obs: np.ndarray | None = None,
                   device=None) -> tuple[int, float]:
        """Play ``self.lookahead`` control steps on twin ``k`` from ``measured``; returns (steps before the
        predicted drop, ``lookahead`` when none; the least margin to the drop rule, m).

        With ``obs`` the policy acts in closed loop after ``actions`` (one action), on the observations the
        twin's states would give; else ``actions`` (``(16,)`` or ``(T, 16)``) are played open loop, the last held.
        """
        twin, data, n_substeps = self.twins[k], self._datas[k], self._substeps[k]
        model, a = twin.model, twin.index.object_qpos
        actions = np.atleast_2d(actions)
        action = actions[0]
        twin.set_state(data, measured)
        quat = measured[MEASURED_STATE_LAYOUT["object_quat"]]
        margin = math.inf
        blown = divergences(data)
        for step in range(self.lookahead):
            data.ctrl[:] = action_to_targets(action)
            mujoco.mj_step(model, data, n_substeps)
            pos = data.qpos[a : a + 3]
            # MuJoCo resets a diverged state to finite defaults (the object back in place): its warning counter tells.
            if divergences(data) > blown or not np.all(np.isfinite(data.qpos)):
                return step, -math.inf
            margin = min(margin, float(drop_margin(pos, self._palm, self.drop_radius)))
            if margin < 0:  # the drop rule (predicted_drop) triggers
                return step, margin
            if step + 1 < self.lookahead:
                if obs is None:
                    action = actions[min(step + 1, len(actions) - 1)]
                    continue
                obs = self._twin_observation(twin, data, obs, quat, action)
                quat = data.qpos[a + 3 : a + 7].copy()
                td = TensorDict({self.observation_key: torch.as_tensor(obs, dtype=torch.float32, device=device)[None]},
                                [1], device=device)
                proposal = self.policy(td).get(self.action_key)[0].detach().cpu().double().numpy()
                # On the twin as on the plant: the policy's later steps are smoothed from the twin's last command.
                action = proposal if self.action_ema is None else self._smoothed(proposal, action)
        return self.lookahead, margin

    def _predict_observation(self, obs: np.ndarray, measured: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The observation the (first) twin predicts one control step after ``action`` from ``measured``."""
        twin, data = self.twins[0], self._datas[0]
        twin.set_state(data, measured)
        data.ctrl[:] = action_to_targets(action)
        mujoco.mj_step(twin.model, data, self._substeps[0])
        return self._twin_observation(twin, data, obs, measured[MEASURED_STATE_LAYOUT["object_quat"]], action)

    def _risk(self, proposed: TensorDictBase) -> torch.Tensor:
        """The risk critic's drop probability for each row's proposed action (``(n,)``, on the CPU)."""
        with torch.no_grad():
            td = self.risk_critic(proposed.select(*self.risk_critic.in_keys).clone(False))
        logit = td.get(self.risk_logit_key)
        return torch.sigmoid(logit.reshape(proposed.shape[0], -1).float().mean(-1)).cpu()

    def _hold_is_safer(self, row: int, measured: np.ndarray) -> bool:
        """The ``safer`` fallback's choice for ``row``: whether holding the last command keeps the object on
        the twin where the MPC's plan (planned for this step, then its last target held) would not, or keeps it
        longer or further from the drop rule when both are predicted to drop."""
        targets = self.mpc.planned_targets(row)
        if targets is None:  # the MPC itself held the last command (every rollout diverged)
            return False
        mpc_outlook = self._open_loop_outlook(measured, _commanding(targets))
        if mpc_outlook[0] == self.lookahead:
            return False
        return self._open_loop_outlook(measured, _holding(measured)) > mpc_outlook

    # -- acting -------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in (self.observation_key, self.measured_state_key):
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"SafetyShield needs {key!r} in the tensordict (the policy's observation and what "
                               "the rig measures); build the env with torchrl_mpc.envs.make_env")
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1)
        n = flat.shape[0]
        obs_all = flat.get(self.observation_key)
        if self.record_refused and obs_all.shape[-1] != self.observation_dim:
            raise ValueError(f"the shield records predicted observations of {self.observation_dim} entries "
                             f"(observation_dim) but the observation has {obs_all.shape[-1]}")
        if obs_all.shape[-1] < ROTATION_OBS_DIM or flat.get(self.measured_state_key).shape[-1] != MEASURED_STATE_DIM:
            raise ValueError(f"the shield expects a hand-task observation ({ROTATION_OBS_DIM}+ entries) and a "
                             f"{MEASURED_STATE_DIM}-entry measured state, got {obs_all.shape[-1]} and "
                             f"{flat.get(self.measured_state_key).shape[-1]}")
        is_init = flat.get(self.is_init_key, None)
        is_init = torch.zeros(n, dtype=torch.bool) if is_init is None else is_init.reshape(n, -1).any(-1).cpu()
        start = time.perf_counter()
        proposed = self.policy(flat.clone(False))
        obs_np = obs_all.detach().cpu().double().numpy()
        measured_np = flat.get(self.measured_state_key).detach().cpu().double().numpy()
        actions_np = proposed.get(self.action_key).detach().cpu().double().numpy()
        if self.action_ema is not None:
            # The average's memory is the plant's last command (the measured state's), not a copy the shield keeps:
            # after a fallback (or guidance) chunk the fingers track the MPC's last command, and averaging with the
            # policy's action from before the chunk would pull them back to where they were a chunk ago, at the
            # moment the grasp is most fragile; after a reset they hold the home pose, and starting there (as the
            # env's ActionEMA wrapper does) keeps the first command from jumping. It needs no per-env state either,
            # so batches, is_init and the async runner's plants need nothing more.
            actions_np = self._smoothed(actions_np, _holding(measured_np))
            action = proposed.get(self.action_key)
            proposed.set(self.action_key, torch.as_tensor(actions_np, dtype=action.dtype, device=action.device))
        warns = (self.drop_predictor.warns(torch.as_tensor(measured_np), torch.as_tensor(actions_np)).cpu()
                 if self.drop_predictor is not None else torch.zeros(n, dtype=torch.bool))
        risk = self._risk(proposed) if self.risk_critic is not None else None
        if risk is None:
            risky = torch.zeros(n, dtype=torch.bool)
        elif isinstance(self.risk_threshold, RunningQuantile):  # against the values scored before, then joins them
            risky = self.risk_threshold.warn(risk)
        else:
            risky = risk > self.risk_threshold
        policy_ms = 1e3 * (time.perf_counter() - start) / n

        controller = torch.full((n,), POLICY, dtype=torch.int64)
        intervened = torch.zeros(n, dtype=torch.bool)
        cause = torch.zeros(n, dtype=torch.int64)  # SHIELD_CAUSES: the first signal that fired (the look-ahead runs last)
        check_ms = torch.zeros(n)
        for i in range(n):
            if bool(is_init[i]):
                self._remaining[i] = 0
            if self._remaining.get(i, 0) > 0:
                controller[i] = MPC
                continue
            t0 = time.perf_counter()
            self.stats["checks"] += 1
            if bool(warns[i]) or bool(risky[i]) or self._predicts_drop(obs_np[i], measured_np[i], actions_np[i],
                                                                         obs_all.device):
                self.stats["predictor_interventions"] += int(warns[i])
                if risk is not None:
                    self.stats["risk_interventions"] += int(risky[i])
                intervened[i] = True  # a predicted drop: the MPC takes over
                cause[i] = SHIELD_CAUSES.index("predictor" if warns[i] else "risk" if risky[i] else "lookahead")
                controller[i] = MPC
                self._remaining[i] = self.chunk_length
                self.stats["interventions"] += 1
            check_ms[i] = 1e3 * (time.perf_counter() - t0)

        out = proposed
        if self.record_refused:
            # The policy's action the shield refused, and where the twin says it leads: the learner's failure data.
            refused = torch.zeros(n, 16)
            predicted = torch.zeros(n, self.observation_dim)
            for i in intervened.nonzero().squeeze(-1).tolist():
                t0 = time.perf_counter()
                refused[i] = torch.as_tensor(actions_np[i], dtype=torch.float32)
                predicted[i] = torch.as_tensor(self._predict_observation(obs_np[i], measured_np[i], actions_np[i]),
                                               dtype=torch.float32)
                check_ms[i] += 1e3 * (time.perf_counter() - t0)
        # The MPC's outputs get fresh tensors on every step, zero where the policy acted: a key the collector
        # carries from the last step (its buffers hold every spec key) must not pass as this step's output.
        for key, leaf in self.mpc.spec.items(include_nested=True, leaves_only=True):
            if key != self.action_key:
                out.set(key, torch.zeros((n, *leaf.shape), dtype=leaf.dtype, device=obs_all.device))
        out.set(self.action_key, out.get(self.action_key).clone())
        mpc_rows = (controller == MPC).nonzero().squeeze(-1)
        hold = torch.zeros(n, dtype=torch.bool)
        mpc_ms = torch.zeros(n)
        if mpc_rows.numel():
            t0 = time.perf_counter()
            if self.fallback == "hold":
                hold[mpc_rows] = True
            else:
                sub = flat[mpc_rows].clone(False)
                sub.set(self.mpc.env_id_key, mpc_rows)
                sub.set(self.is_init_key, intervened[mpc_rows].reshape(-1, 1))  # a new chunk starts from the prior
                sub = self.mpc(sub)
                for key in self.mpc.out_keys:
                    out.get(key)[mpc_rows] = sub.get(key).to(out.get(key).dtype)
                if self.fallback == "safer":
                    for i in mpc_rows.tolist():
                        hold[i] = self._hold_is_safer(i, measured_np[i])
            if hold.any():
                held = torch.as_tensor(_holding(measured_np[hold.numpy()]))
                out.get(self.action_key)[hold] = held.to(out.get(self.action_key))
            mpc_ms[mpc_rows] = 1e3 * (time.perf_counter() - t0) / mpc_rows.numel()
            for i in mpc_rows.tolist():
                self._remaining[i] -= 1
        decision = torch.where(controller == MPC, check_ms + mpc_ms, check_ms) + policy_ms
        self._decision_ms.extend(decision.tolist())
        self.stats["mpc_steps"] += int((controller == MPC).sum())
        self.stats["policy_steps"] += int((controller == POLICY).sum())
        self.stats["hold_steps"] += int(hold.sum())
        device = obs_all.device
        out.set(CONTROLLER_KEY, controller.to(device))
        out.set(SHIELD_INTERVENED_KEY, intervened.to(device))
        out.set(SHIELD_CAUSE_KEY, cause.to(device))
        out.set("shield_hold", hold.to(device))
        out.set("shield_ms", decision.to(device=device, dtype=torch.float32))
        if risk is not None:
            out.set(RISK_KEY, risk.to(device))
        if self.record_refused:
            out.set(REFUSED_ACTION_KEY, refused.to(device))
            out.set(PREDICTED_OBSERVATION_KEY, predicted.to(device))
        tensordict.update(out.reshape(batch_shape))
        return tensordict
