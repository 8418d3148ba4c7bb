"""The sampling-based MPC as a TorchRL policy module: an optimiser over motion primitives, scored on the twin.

Each call, per env of the batch: sync the twin from the ``measured_state`` key (never from the plant),
sample plans around the warm-started mean, roll them out on the twin, score them, and execute the
first step of the best plan (receding horizon). The plan mean, CEM std and gait phase persist between
calls and are reset where ``is_init`` is set.

With ``deadline_s`` the MPC plans against the control tick rather than for a fixed amount of work: the
CEM is anytime (:class:`~torchrl_mpc.modules.CEM` with a deadline) and returns its best plan when the
next sub-batch of candidates would end past ``deadline_s`` after the tick's start, so one config stays
on time on a slower or busier machine, doing less search there. Each call reports the iterations and
candidates it managed (``mpc_iterations``, ``mpc_samples``).

:class:`MPCPolicy` is composed from parts: the twin (what it plans on), an optimiser such as
:class:`~torchrl_mpc.modules.CEM`, the plan parameterisation (:class:`~torchrl_mpc.modules.GaitPrimitives`)
and a cost over the predicted rollouts (:class:`~torchrl_mpc.modules.RotationCost`,
:class:`~torchrl_mpc.modules.HeadingCost`, or any callable taking a :class:`~torchrl_mpc.modules.Prediction`).
:func:`make_allegro_mpc` builds the Allegro tasks' MPC from plain settings (what the example configs
instantiate).

Why not TorchRL's ``MPCPlannerBase`` (``CEMPlanner``, ``MPPIPlanner``): those plan by rolling out a TorchRL
``EnvBase`` world model, one TensorDict per imagined step, and score candidates by the env's reward. Ours
plans on MuJoCo itself through ``mujoco.rollout`` (threads, the GIL released; ``benchmarks/mpc.py`` times
a plan) and scores with its own shaped cost, not the RL reward; a TensorDict per candidate step would
cost more than the physics.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from typing import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Composite, Unbounded

from torchrl_mpc.envs.hardware import CONTROL_DT
from torchrl_mpc.envs.measured_state import MEASURED_STATE_DIM, MEASURED_STATE_KEY, MEASURED_STATE_LAYOUT
from torchrl_mpc.envs.objects import ObjectSpec
from torchrl_mpc.envs.scene import targets_to_action
from torchrl_mpc.envs.twin import DigitalTwin
from torchrl_mpc.modules.cem import CEM
from torchrl_mpc.modules.costs import GraspCost, HeadingCost, Prediction, RotationCost
from torchrl_mpc.modules.primitives import GaitPrimitives
from torchrl_mpc.modules.twin_rollout import TwinRollout

__all__ = ["MPCPolicy", "make_allegro_mpc", "MPC_TASKS"]

MPC_TASKS = ("rotation", "reorientation")


@dataclasses.dataclass
class _PlanState:
    mean: np.ndarray
    std: np.ndarray | None
    phase: float
    targets: np.ndarray | None = None  # (horizon, 16) joint targets of the last plan chosen (None: none, or held)


class MPCPolicy(TensorDictModuleBase):
    """Receding-horizon MPC: ``optimizer`` searches ``primitives``' plan space, scored by ``cost`` on ``twin``.

    Args:
        twin: the :class:`DigitalTwin` the plans are rolled out on.
        optimizer: a :class:`CEM` over the primitives' plan box (``optimize(cost, mean, std)``).
        primitives: the plan parameterisation: plan parameters to joint targets per control step.
        cost: ``cost(prediction) -> (N,)`` over the candidates' predicted rollouts (a :class:`Prediction`),
            lower is better; with ``cost.needs_goal`` the goal is read from ``goal_key``.

    Keyword Args:
        w_prior: cost of the squared deviation of a plan from the prior (the default gait, zero
            residuals), in units of the search box: it keeps the myopic short-horizon search near a
            periodic gait that works, while leaving room for feedback corrections.
        nthread: twin rollout threads.
        measured_state_key, goal_key, action_key, is_init_key: tensordict keys.
        env_id_key: optional integer key naming which env each row belongs to; plans are kept per
            env id (by default the row index of the flattened batch). A scheduler that hands the
            MPC only some envs of a batch sets it.
        deadline_s: time budget (s) of one call, counted from the tick's start: the optimiser stops
            searching when its next piece of work (a sub-batch of candidates, see ``CEM(sub_batch=...)``)
            would end later, by a running average of the earlier ones, and the plan goes out. Every env of
            a batched call shares the budget (what is left is split evenly between the envs still to plan).
            The first sub-batch of each plan always runs (it scores the warm start), so a plan may end
            late by up to one sub-batch when the budget is already spent. ``None`` (default): no
            deadline; the optimiser's full fixed budget runs, with exactly the results it always had.
        tick_start_key: optional float64 key holding the tick's start as ``time.monotonic()`` seconds (a
            plant that publishes when its reading was taken); where absent, the tick starts when the call
            does. Only read with ``deadline_s``.

    Writes ``action`` (in [-1, 1]^16, the env's action space) and diagnostics ``mpc_cost`` (best
    predicted cost), ``mpc_plan_ms`` (wall time of the plan), ``mpc_physics_ms`` (time inside MuJoCo),
    ``mpc_diverged`` (fraction of diverged rollouts), ``mpc_safe_action`` (True when every rollout
    diverged and the current targets were held instead), ``mpc_iterations`` and ``mpc_samples`` (the
    CEM iterations begun, a cut one included, and the candidates scored: the fixed budget without a
    deadline, what the deadline left room for with one).

    Examples:
        >>> from torchrl_mpc.envs import make_env
        >>> twin = DigitalTwin("hex45")
        >>> primitives = GaitPrimitives(horizon=4)
        >>> mpc = MPCPolicy(twin, CEM(primitives.low, primitives.high, num_samples=8, num_elites=2, seed=0),
        ...                 primitives, RotationCost(GraspCost.from_twin(twin)))
        >>> td = make_env("rotation", gap="nominal", seed=0).rollout(3, mpc)
        >>> td["action"].shape, bool(td["mpc_safe_action"].any())
        (torch.Size([3, 16]), False)
        >>> late = MPCPolicy(twin, CEM(primitives.low, primitives.high, num_samples=8, num_elites=2, iterations=3,
        ...                            sub_batch=4, seed=0), primitives, RotationCost(GraspCost.from_twin(twin)),
        ...                  deadline_s=1e-6)  # a budget spent before it starts: only the first sub-batch runs
        >>> td = make_env("rotation", gap="nominal", seed=0).rollout(3, late)
        >>> td["mpc_iterations"].tolist(), td["mpc_samples"].tolist()
        ([1, 1, 1], [4, 4, 4])
    """

    def __init__(
        self,
        twin: DigitalTwin,
        optimizer: CEM,
        primitives: GaitPrimitives,
        cost: Callable[[Prediction], np.ndarray],
        *,
        w_prior: float = 2.0,
        nthread: int = 2,
        measured_state_key=MEASURED_STATE_KEY,
        goal_key="goal",
        action_key="action",
        is_init_key="is_init",
        env_id_key="env_id",
        deadline_s: float | None = None,
        tick_start_key="tick_start",
    ):
        super().__init__()
        if not isinstance(twin, DigitalTwin):
            raise TypeError(f"twin must be a DigitalTwin (make_allegro_mpc builds one from an object name), "
                            f"got {type(twin).__name__}")
        if not callable(cost):
            raise TypeError(f"cost must be a callable Prediction -> (N,) costs, got {type(cost).__name__}")
        if np.shape(optimizer.low) != np.shape(primitives.low):
            raise ValueError(f"the optimizer searches {np.shape(optimizer.low)} parameters but the primitives have "
                             f"{np.shape(primitives.low)}: build it on primitives.low and primitives.high")
        if deadline_s is not None and (isinstance(deadline_s, bool) or not isinstance(deadline_s, (int, float))
                                       or not 0 < deadline_s < math.inf):
            raise ValueError(f"deadline_s must be None (no deadline) or a positive, finite number of seconds, "
                             f"got {deadline_s!r}")
        self.twin, self.cem, self.primitives, self.cost = twin, optimizer, primitives, cost
        self.deadline_s = None if deadline_s is None else float(deadline_s)
        self.tick_start_key = tick_start_key
        # Running estimate of the time from the last plan's search ending to the call returning (turning the
        # plan into an action, writing the outputs): the search must stop that much before the deadline.
        self._finish_s = 0.0
        self._searched_at = 0.0
        self.w_prior = w_prior
        self.needs_goal = bool(getattr(cost, "needs_goal", False))
        self.rollout = TwinRollout(self.twin.model, control_dt=CONTROL_DT, nthread=nthread)
        self._data = self.twin.make_data()
        layout, idx = self.rollout.layout, self.twin.index
        self._pos = slice(layout.qpos + idx.object_qpos, layout.qpos + idx.object_qpos + 3)
        self._quat = slice(layout.qpos + idx.object_qpos + 3, layout.qpos + idx.object_qpos + 7)
        self._linvel = slice(layout.qvel + idx.object_dof, layout.qvel + idx.object_dof + 3)
        self.measured_state_key, self.goal_key, self.action_key, self.is_init_key = (
            measured_state_key, goal_key, action_key, is_init_key)
        self.env_id_key = env_id_key
        self.in_keys = [measured_state_key, is_init_key] + ([goal_key] if self.needs_goal else [])
        self.out_keys = [action_key, "mpc_cost", "mpc_plan_ms", "mpc_physics_ms", "mpc_diverged", "mpc_safe_action",
                         "mpc_iterations", "mpc_samples"]
        self._prior = self.primitives.default_mean()
        self._span = self.primitives.high - self.primitives.low
        self._states: dict[int, _PlanState] = {}

    @property
    def direction(self) -> float:
        """The sign of rotation about the object's local z that the cost counts as progress."""
        return float(getattr(self.cost, "direction", 1.0))

    # -- spec (so collectors need not call the policy to discover its outputs) -----------------
    @property
    def spec(self) -> Composite:
        return Composite(
            {
                self.action_key: Bounded(-1.0, 1.0, shape=(16,), dtype=torch.float32),
                "mpc_cost": Unbounded((), dtype=torch.float32),
                "mpc_plan_ms": Unbounded((), dtype=torch.float32),
                "mpc_physics_ms": Unbounded((), dtype=torch.float32),
                "mpc_diverged": Unbounded((), dtype=torch.float32),
                "mpc_safe_action": Binary(shape=(), dtype=torch.bool),
                "mpc_iterations": Unbounded((), dtype=torch.int64),
                "mpc_samples": Unbounded((), dtype=torch.int64),
            }
        )

    def reset(self) -> None:
        """Forget every env's plan (the next call starts from the default gait)."""
        self._states = {}

    def planned_targets(self, env_id: int = 0) -> np.ndarray | None:
        """The joint targets (``(horizon, 16)``, rad) of the plan chosen at ``env_id``'s last step, whose first
        row it sent; ``None`` before any plan, or where every rollout diverged and it held the last command."""
        state = self._states.get(env_id)
        return None if state is None or state.targets is None else state.targets.copy()

    # The CEM's sampling generator is part of a checkpoint (``state_dict``), so a resumed run draws the
    # candidates an uninterrupted one would. Per-env plans are not: every chunk starts from ``is_init``.
    def get_extra_state(self) -> dict:
        return {"cem_rng": json.dumps(self.cem.rng.bit_generator.state)}

    def set_extra_state(self, state: dict) -> None:
        self.cem.rng.bit_generator.state = json.loads(state["cem_rng"])

    def _fresh_state(self) -> _PlanState:
        return _PlanState(mean=self.primitives.default_mean(), std=None, phase=0.0)

    # -- planning ------------------------------------------------------------------------------
    def _cost_fn(self, state0: np.ndarray, quat0: np.ndarray, phase: float, goal: float | None):
        def cost(thetas: np.ndarray) -> np.ndarray:
            targets = self.primitives.targets(thetas, phase)
            states, diverged = self.rollout.rollout(state0, targets)
            prediction = Prediction(thetas=thetas, pos=states[..., self._pos], quat=states[..., self._quat],
                                    linvel=states[..., self._linvel], quat0=quat0, goal=goal)
            prior = self.w_prior * (((thetas - self._prior) / self._span) ** 2).mean(axis=1)
            return np.where(diverged, np.inf, self.cost(prediction) + prior)

        return cost

    def plan(self, measured: np.ndarray, state: _PlanState, goal: float | None = None,
             deadline: float | None = None) -> tuple[np.ndarray, dict]:
        """One receding-horizon step for one env: returns the action and diagnostics.

        ``deadline`` (a ``time.monotonic()`` time) is when the search must end (``None``: the full budget)."""
        start = time.perf_counter()
        physics0 = self.rollout.physics_s
        self.twin.set_state(self._data, measured)
        state0 = self.rollout.get_state(self._data)
        quat0 = measured[MEASURED_STATE_LAYOUT["object_quat"]]
        cost_fn = self._cost_fn(state0, quat0 / np.linalg.norm(quat0), state.phase, goal)
        n_diverged = [0, 0]

        def counted(thetas):
            costs = cost_fn(thetas)
            n_diverged[0] += int(np.isinf(costs).sum())
            n_diverged[1] += len(costs)
            return costs

        best, best_cost, std = self.cem.optimize(counted, state.mean, state.std, deadline=deadline)
        self._searched_at = time.monotonic()
        safe = not np.isfinite(best_cost)
        if safe:
            # Every rollout diverged: hold the current targets and restart the search next time.
            targets = measured[MEASURED_STATE_LAYOUT["last_command"]]
            state.std, state.targets = None, None
        else:
            state.targets = self.primitives.targets(best[None], state.phase)[0]
            targets = state.targets[0]
            state.phase = self.primitives.advance_phase(state.phase, best)
            state.mean, state.std = self.primitives.shift(best), std
        action = np.clip(targets_to_action(targets), -1.0, 1.0)
        return action, {
            "mpc_cost": best_cost,
            "mpc_plan_ms": 1e3 * (time.perf_counter() - start),
            "mpc_physics_ms": 1e3 * (self.rollout.physics_s - physics0),
            "mpc_diverged": n_diverged[0] / max(n_diverged[1], 1),
            "mpc_safe_action": safe,
            "mpc_iterations": self.cem.last_iterations,
            "mpc_samples": self.cem.last_samples,
        }

    def _call_deadline(self, tensordict: TensorDictBase, called_at: float) -> float | None:
        """When this call's plans must be out (``time.monotonic()`` s), or ``None`` without a deadline."""
        if self.deadline_s is None:
            return None
        tick_start = tensordict.get(self.tick_start_key, None)
        if tick_start is None:
            start = called_at
        elif tick_start.dtype != torch.float64:
            raise TypeError(f"{self.tick_start_key!r} must be float64 time.monotonic() seconds (float32 rounds "
                            f"such times to tens of ms), got {tick_start.dtype}")
        else:
            start = float(tick_start.min())  # the rows of one call share the tick: the earliest reading counts
        return start + self.deadline_s - self._finish_s

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        called_at = time.monotonic()
        if self.measured_state_key not in tensordict.keys(include_nested=True):
            raise KeyError(
                f"MPCPolicy needs the measured state under {self.measured_state_key!r} (what the rig measures); "
                f"the tensordict has keys {sorted(map(str, tensordict.keys(include_nested=True)))}. "
                "Build the env with torchrl_mpc.envs.make_env, which publishes it."
            )
        measured = tensordict.get(self.measured_state_key)
        if measured.shape[-1] != MEASURED_STATE_DIM:
            raise ValueError(
                f"{self.measured_state_key!r} has {measured.shape[-1]} values per state; the twin expects "
                f"{MEASURED_STATE_DIM} (see torchrl_mpc.envs.measured_state)"
            )
        batch_shape = measured.shape[:-1]
        flat = measured.reshape(-1, MEASURED_STATE_DIM).detach().cpu().double().numpy()
        n = flat.shape[0]
        is_init = tensordict.get(self.is_init_key, None)
        is_init = np.zeros(n, bool) if is_init is None else is_init.reshape(n, -1).any(-1).cpu().numpy()
        goals = None
        if self.needs_goal:
            if self.goal_key not in tensordict.keys(include_nested=True):
                raise KeyError(f"this MPC's cost ({type(self.cost).__name__}) needs the goal under {self.goal_key!r}")
            goals = tensordict.get(self.goal_key).reshape(n).cpu().double().numpy()
        env_ids = tensordict.get(self.env_id_key, None)
        env_ids = range(n) if env_ids is None else env_ids.reshape(n).tolist()
        deadline = self._call_deadline(tensordict, called_at)
        actions = np.empty((n, 16))
        diags = []
        for i, env_id in enumerate(env_ids):
            if is_init[i] or env_id not in self._states:
                self._states[env_id] = self._fresh_state()
            # The envs still to plan share what is left of the budget evenly.
            now = time.monotonic()
            share = None if deadline is None else now + (deadline - now) / (n - i)
            actions[i], diag = self.plan(flat[i], self._states[env_id], None if goals is None else float(goals[i]),
                                         deadline=share)
            diags.append(diag)
        device = measured.device
        tensordict.set(self.action_key, torch.as_tensor(actions, dtype=torch.float32, device=device).reshape(*batch_shape, 16))
        for key in ("mpc_cost", "mpc_plan_ms", "mpc_physics_ms", "mpc_diverged"):
            values = torch.tensor([d[key] for d in diags], dtype=torch.float32, device=device)
            tensordict.set(key, values.reshape(batch_shape))
        safe = torch.tensor([d["mpc_safe_action"] for d in diags], dtype=torch.bool, device=device)
        tensordict.set("mpc_safe_action", safe.reshape(batch_shape))
        for key in ("mpc_iterations", "mpc_samples"):
            tensordict.set(key, torch.tensor([d[key] for d in diags], dtype=torch.int64, device=device).reshape(batch_shape))
        if deadline is not None:
            took = time.monotonic() - self._searched_at
            self._finish_s = self.cem.cost_smoothing * took + (1 - self.cem.cost_smoothing) * self._finish_s
        return tensordict


def make_allegro_mpc(
    twin: DigitalTwin | str | ObjectSpec = "hex45",
    *,
    task: str = "rotation",
    twin_timestep: float = 0.005,
    horizon: int = 6,
    num_samples: int = 24,
    num_elites: int = 4,
    iterations: int = 1,
    alpha: float = 0.1,
    std_init: float = 0.15,
    std_min: float = 0.03,
    num_knots: int = 2,
    residual_scale: float = 0.3,
    direction: float = 1.0,
    w_rotation: float = 10.0,
    w_heading: float = 20.0,
    w_prior: float = 2.0,
    target_speed_deg_s: float | None = 10.0,
    w_overspeed: float = 0.0,
    grasp_tolerance: float = 0.02,
    w_position: float = 2.0e3,
    w_velocity: float = 5.0,
    w_axial: float = 2.0e3,
    drop_penalty: float = 1.0e3,
    drop_radius: float = 0.10,
    nthread: int = 2,
    deadline_s: float | None = None,
    sub_batch: int | None = 4,
    seed: int | None = None,
    **keys,
) -> MPCPolicy:
    """The Allegro tasks' MPC from plain settings: CEM over finger-gait primitives plus joint residuals.

    Args:
        twin: a :class:`DigitalTwin`, or an object name / ``ObjectSpec`` to build a nominal twin with
            ``twin_timestep``.

    Keyword Args:
        task: ``"rotation"`` (:class:`RotationCost`: maximise rotation about the primary axis, capped at
            ``target_speed_deg_s``; ``None``: no cap) or ``"reorientation"`` (:class:`HeadingCost`: reach the
            goal heading read from ``goal_key``, weight ``w_heading``).
        horizon: control steps planned (0.1 s each).
        num_samples, num_elites, iterations, alpha, std_init, std_min: the :class:`CEM` settings.
        num_knots, residual_scale: residual knots of the :class:`GaitPrimitives`.
        direction, w_rotation: the rotation cost's sign and weight (per rad of predicted progress).
        w_prior: see :class:`MPCPolicy`.
        w_overspeed: rotation task: cost per rad of predicted progress beyond ``target_speed_deg_s``
            (0: faster progress only stops paying; see :class:`RotationCost`).
        grasp_tolerance, w_position, w_velocity, w_axial, drop_penalty, drop_radius: the :class:`GraspCost`.
        nthread: twin rollout threads.
        deadline_s: the plan's time budget from the tick's start (s), see :class:`MPCPolicy`; ``None``: no
            deadline, the fixed budget ``iterations x num_samples``.
        sub_batch: with ``deadline_s``, candidates rolled out per batch, the step at which the search can stop
            (``None``: a whole iteration; see :class:`CEM`).
        seed: seeds the CEM sampling.
        **keys: tensordict keys of :class:`MPCPolicy` (``measured_state_key``, ``goal_key``, ``action_key``,
            ``is_init_key``, ``env_id_key``, ``tick_start_key``).

    Examples:
        >>> from torchrl_mpc.envs import make_env
        >>> mpc = make_allegro_mpc("hex45", horizon=4, num_samples=8, num_elites=2, seed=0)
        >>> td = make_env("rotation", gap="nominal", seed=0).rollout(3, mpc)
        >>> td["action"].shape, type(mpc.cost).__name__
        (torch.Size([3, 16]), 'RotationCost')
    """
    if task not in MPC_TASKS:
        raise ValueError(f"task must be one of {MPC_TASKS}, got {task!r}")
    if horizon < 1:
        raise ValueError(f"horizon must be a positive number of control steps, got {horizon}")
    if num_elites > num_samples:
        raise ValueError(f"num_elites ({num_elites}) cannot exceed num_samples ({num_samples})")
    twin = twin if isinstance(twin, DigitalTwin) else DigitalTwin(twin, timestep=twin_timestep)
    primitives = GaitPrimitives(horizon=horizon, num_knots=num_knots, residual_scale=residual_scale,
                                control_dt=CONTROL_DT)
    optimizer = CEM(primitives.low, primitives.high, num_samples=num_samples, num_elites=num_elites,
                    iterations=iterations, alpha=alpha, std_init=std_init, std_min=std_min, sub_batch=sub_batch,
                    seed=seed)
    grasp = GraspCost.from_twin(twin, tolerance=grasp_tolerance, w_position=w_position, w_velocity=w_velocity,
                                w_axial=w_axial, drop_radius=drop_radius, drop_penalty=drop_penalty)
    if task == "rotation":
        cap = math.inf if target_speed_deg_s is None else math.radians(target_speed_deg_s) * horizon * CONTROL_DT
        cost = RotationCost(grasp, w_rotation=w_rotation, max_progress=cap, w_overspeed=w_overspeed,
                            direction=direction)
    else:
        cost = HeadingCost(grasp, w_heading=w_heading, direction=direction)
    return MPCPolicy(twin, optimizer, primitives, cost, w_prior=w_prior, nthread=nthread, deadline_s=deadline_s, **keys)
