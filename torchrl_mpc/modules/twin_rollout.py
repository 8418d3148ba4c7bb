"""Batched open-loop rollouts of the digital twin through ``mujoco.rollout``.

One :class:`TwinRollout` keeps a persistent thread pool (the GIL is released inside MuJoCo) and one
``MjData`` per thread. Controls are given per *control* step and held for the substeps (10 Hz
zero-order hold, as the plant's servos see them); states come back at control boundaries.

Divergence: when MuJoCo hits a divergence warning inside a rollout it stops stepping and later rows
repeat the last state (which may be a reset to ``qpos0`` and look like a fine state to a cost). Such
rollouts are detected by their clock: a rollout whose final time is short of ``t0 + H * dt_control``
(or holds a non-finite value) is flagged, and the planner never scores it as good.
"""
from __future__ import annotations

import time

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

__all__ = ["TwinRollout", "StateLayout"]

_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS


class StateLayout:
    """Offsets of time, qpos and qvel inside an ``mjSTATE_FULLPHYSICS`` vector of ``model``."""

    def __init__(self, model: mujoco.MjModel):
        T, Q = mujoco.mjtState.mjSTATE_TIME, mujoco.mjtState.mjSTATE_QPOS
        # Components are laid out in the order of their bits; prefix sizes give the offsets.
        self.size = mujoco.mj_stateSize(model, _FULL)
        self.time = 0
        self.qpos = mujoco.mj_stateSize(model, T)
        self.qvel = mujoco.mj_stateSize(model, T | Q)
        self.nq, self.nv = model.nq, model.nv


class TwinRollout:
    """Roll a batch of control sequences out from one initial twin state.

    Args:
        model: the twin's ``MjModel``.

    Keyword Args:
        control_dt: control period (s); must be a multiple of the model timestep.
        nthread: worker threads (default: 2, the cores of the reference machine).

    Examples:
        >>> from torchrl_mpc.envs import DigitalTwin
        >>> twin = DigitalTwin()
        >>> roll = TwinRollout(twin.model)
        >>> data = twin.make_data()
        >>> state0 = roll.get_state(data)
        >>> states, diverged = roll.rollout(state0, np.tile(data.ctrl, (4, 3, 1)))
        >>> states.shape, bool(diverged.any())
        ((4, 3, 46), False)
    """

    def __init__(self, model: mujoco.MjModel, *, control_dt: float = 0.1, nthread: int = 2):
        self.model = model
        self.n_substeps = int(round(control_dt / model.opt.timestep))
        if self.n_substeps < 1 or abs(self.n_substeps * model.opt.timestep - control_dt) > 1e-9:
            raise ValueError(f"control_dt {control_dt} must be a multiple of the twin timestep {model.opt.timestep}")
        if nthread < 1:
            raise ValueError(f"nthread must be >= 1, got {nthread}")
        self.control_dt = control_dt
        self.layout = StateLayout(model)
        self.nthread = nthread
        self._start_pool()
        self.physics_s = 0.0  # cumulative seconds spent inside MuJoCo (for the efficiency figure)

    def _start_pool(self) -> None:
        self._pool = mj_rollout.Rollout(nthread=self.nthread)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._out: np.ndarray | None = None

    # A thread pool does not cross a process boundary: a copy sent to a collector worker starts its own.
    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_pool", "_datas", "_out")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._start_pool()

    def get_state(self, data: mujoco.MjData) -> np.ndarray:
        state = np.empty(self.layout.size)
        mujoco.mj_getState(self.model, data, state, _FULL)
        return state

    def rollout(self, state0: np.ndarray, controls: np.ndarray, warmstart: np.ndarray | None = None):
        """Roll out ``controls`` (N, H, nu) from ``state0``.

        Returns:
            states: (N, H, nstate) full-physics states at the end of each control step.
            diverged: (N,) bool, True where MuJoCo stopped early or produced non-finite values.
        """
        n, horizon, nu = controls.shape
        if nu != self.model.nu:
            raise ValueError(f"controls have {nu} entries per step, the twin has {self.model.nu} actuators")
        nsteps = horizon * self.n_substeps
        # One buffer for the largest batch so far: a deadline-bound planner rolls out sub-batches of
        # varying size, and a leading slice of a C-contiguous array is C-contiguous, as MuJoCo needs.
        if self._out is None or self._out.shape[0] < n or self._out.shape[1] != nsteps:
            self._out = np.empty((n, nsteps, self.layout.size))
        out = self._out[:n]
        held = np.repeat(controls, self.n_substeps, axis=1)
        start = time.perf_counter()
        self._pool.rollout(
            self.model,
            self._datas,
            np.broadcast_to(state0, (n, state0.shape[-1])),
            held,
            initial_warmstart=warmstart,
            state=out,
            skip_checks=False,
        )
        self.physics_s += time.perf_counter() - start
        states = out[:, self.n_substeps - 1 :: self.n_substeps]
        expected_end = state0[self.layout.time] + nsteps * self.model.opt.timestep
        final = states[:, -1]
        diverged = (final[:, self.layout.time] < expected_end - 0.5 * self.model.opt.timestep) | ~np.isfinite(
            states
        ).all(axis=(1, 2))
        return states, diverged

    def close(self) -> None:
        """Stop the thread pool (also done when the object is garbage-collected)."""
        self._pool.close()
