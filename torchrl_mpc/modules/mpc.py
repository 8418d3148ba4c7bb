"""The sampling-based MPC as a TorchRL policy module (CEM over gait primitives on the digital twin).

Each call, per env of the batch: sync the twin from the ``measured_state`` key (never from the plant),
sample plans around the warm-started mean, roll them out on the twin, score them, and execute the
first step of the best plan (receding horizon). The plan mean, CEM std and gait phase persist between
calls and are reset where ``is_init`` is set.
"""
from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Binary, Bounded, Composite, Unbounded

from torchrl_mpc.envs.hardware import CONTROL_DT
from torchrl_mpc.envs.measured_state import MEASURED_STATE_DIM, MEASURED_STATE_KEY, MEASURED_STATE_LAYOUT
from torchrl_mpc.envs.objects import ObjectSpec
from torchrl_mpc.envs.scene import object_rest_pose, targets_to_action
from torchrl_mpc.envs.twin import DigitalTwin
from torchrl_mpc.modules.cem import CEM
from torchrl_mpc.modules.costs import GraspCost, heading, rotation_progress
from torchrl_mpc.modules.primitives import GaitPrimitives
from torchrl_mpc.modules.twin_rollout import TwinRollout

__all__ = ["MPCPolicy"]


@dataclasses.dataclass
class _PlanState:
    mean: np.ndarray
    std: np.ndarray | None
    phase: float


class MPCPolicy(TensorDictModuleBase):
    """CEM-MPC over motion primitives plus joint residuals, planning on a :class:`DigitalTwin`.

    Args:
        twin: the digital twin (or an object name / ``ObjectSpec`` to build a 5 ms nominal twin).

    Keyword Args:
        task: ``"rotation"`` (maximise rotation about the primary axis) or ``"reorientation"``
            (reach the goal heading read from ``goal_key``).
        horizon: control steps planned (0.1 s each).
        num_samples, num_elites, iterations, alpha, std_init, std_min: CEM settings (see :class:`CEM`).
        num_knots, residual_scale: residual knots of the primitives (see :class:`GaitPrimitives`).
        direction: sign of the desired rotation about the object's local z (as the task's).
        w_rotation: cost per rad of predicted rotation progress over the horizon (rotation task).
        w_heading: cost per rad of mean |heading error| over the horizon (reorientation task).
        target_speed_deg_s: predicted progress beyond this speed earns nothing (``None``: no cap).
            The twin can rotate the prism much faster than it can keep it: an uncapped planner
            drops it; the cap makes the MPC a cautious, reliable demonstrator (the paper's MPC
            rotates at 9.9 deg/s and never drops).
        w_prior: cost of the squared deviation of a plan from the prior (the default gait, zero
            residuals), in units of the search box: it keeps the myopic short-horizon search near a
            periodic gait that works, while leaving room for feedback corrections.
        grasp_tolerance, w_position, w_velocity, w_axial, drop_penalty, drop_radius: grasp terms (see :class:`GraspCost`).
        nthread: twin rollout threads.
        seed: seeds the CEM sampling.
        measured_state_key, goal_key, action_key, is_init_key: tensordict keys.
        env_id_key: optional integer key naming which env each row belongs to; plans are kept per
            env id (by default the row index of the flattened batch). A scheduler that hands the
            MPC only some envs of a batch sets it.

    Writes ``action`` (in [-1, 1]^16, the env's action space) and diagnostics ``mpc_cost`` (best
    predicted cost), ``mpc_plan_ms`` (wall time of the plan), ``mpc_physics_ms`` (time inside MuJoCo),
    ``mpc_diverged`` (fraction of diverged rollouts) and ``mpc_safe_action`` (True when every rollout
    diverged and the current targets were held instead).

    Examples:
        >>> from torchrl_mpc.envs import make_env
        >>> env = make_env("rotation", gap="nominal", seed=0)
        >>> mpc = MPCPolicy("hex45", horizon=4, num_samples=8, num_elites=2, iterations=1, seed=0)
        >>> td = env.rollout(3, mpc)
        >>> td["action"].shape, bool(td["mpc_safe_action"].any())
        (torch.Size([3, 16]), False)
    """

    def __init__(
        self,
        twin: DigitalTwin | str | ObjectSpec = "hex45",
        *,
        task: str = "rotation",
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
        grasp_tolerance: float = 0.02,
        w_position: float = 2.0e3,
        w_velocity: float = 5.0,
        w_axial: float = 2.0e3,
        drop_penalty: float = 1.0e3,
        drop_radius: float = 0.10,
        nthread: int = 2,
        seed: int | None = None,
        measured_state_key=MEASURED_STATE_KEY,
        goal_key="goal",
        action_key="action",
        is_init_key="is_init",
        env_id_key="env_id",
    ):
        super().__init__()
        if task not in ("rotation", "reorientation"):
            raise ValueError(f"task must be 'rotation' or 'reorientation', got {task!r}")
        if horizon < 1:
            raise ValueError(f"horizon must be a positive number of control steps, got {horizon}")
        if num_elites > num_samples:
            raise ValueError(f"num_elites ({num_elites}) cannot exceed num_samples ({num_samples})")
        self.twin = twin if isinstance(twin, DigitalTwin) else DigitalTwin(twin)
        self.task, self.direction = task, float(direction)
        self.w_rotation, self.w_heading, self.w_prior = w_rotation, w_heading, w_prior
        self.max_progress = np.inf if target_speed_deg_s is None else np.radians(target_speed_deg_s) * horizon * CONTROL_DT
        self.primitives = GaitPrimitives(horizon=horizon, num_knots=num_knots, residual_scale=residual_scale,
                                         control_dt=CONTROL_DT)
        self.cem = CEM(self.primitives.low, self.primitives.high, num_samples=num_samples, num_elites=num_elites,
                       iterations=iterations, alpha=alpha, std_init=std_init, std_min=std_min, seed=seed)
        self.rollout = TwinRollout(self.twin.model, control_dt=CONTROL_DT, nthread=nthread)
        self._data = self.twin.make_data()
        palm = self._data.site_xpos[self.twin.index.palm_site].copy()
        rest_pos, _ = object_rest_pose(self.twin.object, palm[2])
        self.grasp = GraspCost(palm_center=palm, rest_offset=rest_pos - palm, tolerance=grasp_tolerance,
                               w_position=w_position, w_velocity=w_velocity, w_axial=w_axial,
                               drop_radius=drop_radius,
                               drop_penalty=drop_penalty)
        layout, idx = self.rollout.layout, self.twin.index
        self._pos = slice(layout.qpos + idx.object_qpos, layout.qpos + idx.object_qpos + 3)
        self._quat = slice(layout.qpos + idx.object_qpos + 3, layout.qpos + idx.object_qpos + 7)
        self._linvel = slice(layout.qvel + idx.object_dof, layout.qvel + idx.object_dof + 3)
        self.measured_state_key, self.goal_key, self.action_key, self.is_init_key = (
            measured_state_key, goal_key, action_key, is_init_key)
        self.env_id_key = env_id_key
        self.in_keys = [measured_state_key, is_init_key] + ([goal_key] if task == "reorientation" else [])
        self.out_keys = [action_key, "mpc_cost", "mpc_plan_ms", "mpc_physics_ms", "mpc_diverged", "mpc_safe_action"]
        self._prior = self.primitives.default_mean()
        self._span = self.primitives.high - self.primitives.low
        self._states: dict[int, _PlanState] = {}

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
            }
        )

    def reset(self) -> None:
        """Forget every env's plan (the next call starts from the default gait)."""
        self._states = {}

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
            pos, quat, linvel = states[..., self._pos], states[..., self._quat], states[..., self._linvel]
            total = self.grasp(pos, linvel) + self.w_prior * (((thetas - self._prior) / self._span) ** 2).mean(axis=1)
            if goal is None:
                progress = rotation_progress(quat0, quat, self.direction)[:, -1]
                total = total - self.w_rotation * np.minimum(progress, self.max_progress)
            else:
                error = np.abs((heading(quat) - goal + np.pi) % (2 * np.pi) - np.pi)
                total = total + self.w_heading * error.mean(axis=-1)
            return np.where(diverged, np.inf, total)

        return cost

    def plan(self, measured: np.ndarray, state: _PlanState, goal: float | None = None) -> tuple[np.ndarray, dict]:
        """One receding-horizon step for one env: returns the action and diagnostics."""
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

        best, best_cost, std = self.cem.optimize(counted, state.mean, state.std)
        safe = not np.isfinite(best_cost)
        if safe:
            # Every rollout diverged: hold the current targets and restart the search next time.
            targets = measured[MEASURED_STATE_LAYOUT["last_command"]]
            state.std = None
        else:
            targets = self.primitives.targets(best[None], state.phase)[0, 0]
            state.phase = self.primitives.advance_phase(state.phase, best)
            state.mean, state.std = self.primitives.shift(best), std
        action = np.clip(targets_to_action(targets), -1.0, 1.0)
        return action, {
            "mpc_cost": best_cost,
            "mpc_plan_ms": 1e3 * (time.perf_counter() - start),
            "mpc_physics_ms": 1e3 * (self.rollout.physics_s - physics0),
            "mpc_diverged": n_diverged[0] / max(n_diverged[1], 1),
            "mpc_safe_action": safe,
        }

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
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
        if self.task == "reorientation":
            if self.goal_key not in tensordict.keys(include_nested=True):
                raise KeyError(f"the reorientation MPC needs the goal heading under {self.goal_key!r}")
            goals = tensordict.get(self.goal_key).reshape(n).cpu().double().numpy()
        env_ids = tensordict.get(self.env_id_key, None)
        env_ids = range(n) if env_ids is None else env_ids.reshape(n).tolist()
        actions = np.empty((n, 16))
        diags = []
        for i, env_id in enumerate(env_ids):
            if is_init[i] or env_id not in self._states:
                self._states[env_id] = self._fresh_state()
            actions[i], diag = self.plan(flat[i], self._states[env_id], None if goals is None else float(goals[i]))
            diags.append(diag)
        device = measured.device
        tensordict.set(self.action_key, torch.as_tensor(actions, dtype=torch.float32, device=device).reshape(*batch_shape, 16))
        for key in ("mpc_cost", "mpc_plan_ms", "mpc_physics_ms", "mpc_diverged"):
            values = torch.tensor([d[key] for d in diags], dtype=torch.float32, device=device)
            tensordict.set(key, values.reshape(batch_shape))
        safe = torch.tensor([d["mpc_safe_action"] for d in diags], dtype=torch.bool, device=device)
        tensordict.set("mpc_safe_action", safe.reshape(batch_shape))
        return tensordict
