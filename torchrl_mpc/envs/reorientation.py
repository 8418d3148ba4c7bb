"""Goal-conditioned reorientation: turn the object's primary axis to a goal heading.

The heading is the angle of the primary axis in the horizontal plane (a rotation about the vertical,
i.e. about an axis perpendicular to the primary axis). Each episode draws a goal uniformly in
``+-goal_range_deg`` (20 deg). The observation is the 60-value rotation observation with the goal
(rad) appended (61 values). Reward, with ``e`` the wrapped heading error::

    r_t = 20 * (|e_{t-1}| - |e_t|) - 0.3 + 200 * I_succ          (r_t = -50 on a drop, which terminates)

Success: ``|e| <= tolerance_deg`` (5 deg) for at least ``hold_s`` (0.5 s = 5 consecutive steps); it
terminates the episode. Timeout after 10 s (100 steps).
"""
from __future__ import annotations

import math

import numpy as np

from torchrl_mpc.envs.rotations import axis_heading, wrap_angle
from torchrl_mpc.envs.task import ROTATION_OBS_DIM, HandTaskEnv

__all__ = ["ReorientationEnv"]


class ReorientationEnv(HandTaskEnv):
    """Turn the primary axis to a goal heading; see the module docstring.

    Keyword Args:
        goal_range_deg: goals are drawn uniformly in [-goal_range_deg, goal_range_deg].
        tolerance_deg: success tolerance on |heading error|.
        hold_s: how long the error must stay within tolerance.
        max_episode_steps: timeout (100 steps = 10 s by default).
        **kwargs: :class:`~torchrl_mpc.envs.task.HandTaskEnv` arguments.

    Examples:
        >>> env = ReorientationEnv(gap="nominal")
        >>> obs, info = env.reset(seed=0)
        >>> obs.shape, bool(abs(info["goal"]) <= np.deg2rad(20))
        ((61,), True)
    """

    obs_dim = ROTATION_OBS_DIM + 1

    def __init__(
        self,
        *,
        goal_range_deg: float = 20.0,
        tolerance_deg: float = 5.0,
        hold_s: float = 0.5,
        max_episode_steps: int = 100,
        **kwargs,
    ):
        if not 0 <= goal_range_deg < 180:
            raise ValueError(f"goal_range_deg must be in [0, 180), got {goal_range_deg}")
        if not tolerance_deg > 0:
            raise ValueError(f"tolerance_deg must be > 0, got {tolerance_deg}")
        self.goal_range = math.radians(goal_range_deg)
        self.tolerance = math.radians(tolerance_deg)
        super().__init__(max_episode_steps=max_episode_steps, **kwargs)
        self.hold_steps = max(1, int(round(hold_s / self.hand.control_dt)))
        self.goal = 0.0

    def _heading_error(self) -> float:
        return wrap_angle(axis_heading(self._prev_reading[2]) - self.goal)

    def _reset_task(self) -> None:
        self.goal = float(self.np_random.uniform(-self.goal_range, self.goal_range))
        self.error = self._heading_error()
        self.in_tolerance = 0

    def _task_observation(self) -> np.ndarray:
        return np.append(self._observation(), np.float32(self.goal))

    def _task_reward(self) -> tuple[float, bool, bool]:
        previous, self.error = self.error, self._heading_error()
        reward = self.reward_scale * (abs(previous) - abs(self.error)) + self.time_penalty
        self.in_tolerance = self.in_tolerance + 1 if abs(self.error) <= self.tolerance else 0
        success = self.in_tolerance >= self.hold_steps
        if success:
            reward += self.success_bonus
        return reward, success, success

    def _task_info(self) -> dict:
        return {
            "goal": np.array(self.goal, dtype=np.float32),
            "heading_error": np.array(self.error, dtype=np.float32),
        }
