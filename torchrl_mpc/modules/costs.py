"""MPC costs over predicted twin trajectories (vectorised over candidates and time).

All functions take object positions ``pos`` (N, H, 3) and orientations ``quat`` (N, H, 4, w x y z)
at the control boundaries of each candidate's rollout. The RL reward of the tasks is *not* used
here: the MPC optimises its own shaped cost (the dataset is later labelled with the RL reward).

A cost the :class:`~torchrl_mpc.modules.MPCPolicy` can use is any callable taking a :class:`Prediction`
(the candidates' predicted object trajectories) and returning one cost per candidate, lower is better.
:class:`RotationCost` and :class:`HeadingCost` are the Allegro tasks' (both built on :class:`GraspCost`);
a cost with ``needs_goal = True`` is given the goal the policy reads from its ``goal_key``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

__all__ = ["GraspCost", "HeadingCost", "Prediction", "RotationCost", "rotation_progress", "heading", "predicted_drop",
           "drop_margin"]


def _wrap(x: np.ndarray) -> np.ndarray:
    return (x + math.pi) % (2 * math.pi) - math.pi


def rotation_progress(quat0: np.ndarray, quat: np.ndarray, direction: float = 1.0) -> np.ndarray:
    """Unwrapped rotation about the object's local z since ``quat0``, per step: (N, H) rad."""
    w0, x0, y0, z0 = quat0
    w, x, y, z = (quat[..., i] for i in range(4))
    # q_rel = conj(q0) * q; only its w and z components are needed for the twist about local z.
    rw = w0 * w + x0 * x + y0 * y + z0 * z
    rz = w0 * z - z0 * w - x0 * y + y0 * x
    twist = _wrap(2.0 * np.arctan2(rz * np.sign(rw + 1e-12), np.abs(rw)))
    steps = _wrap(np.diff(twist, axis=-1, prepend=0.0))
    return direction * np.cumsum(steps, axis=-1)


def heading(quat: np.ndarray) -> np.ndarray:
    """Heading of the local z axis in the horizontal plane, relative to world -y (see rotations.axis_heading)."""
    w, x, y, z = (quat[..., i] for i in range(4))
    ax = 2.0 * (x * z + w * y)
    ay = 2.0 * (y * z - w * x)
    return np.arctan2(ax, -ay)


def drop_margin(pos: np.ndarray, palm_center: np.ndarray, drop_radius: float) -> np.ndarray:
    """How far (m) each position ``(..., 3)`` is from the task's drop rule: negative once the object is
    further than ``drop_radius`` from the palm centre or below the palm."""
    return np.minimum(drop_radius - np.linalg.norm(pos - palm_center, axis=-1), pos[..., 2] - palm_center[2])


def predicted_drop(pos: np.ndarray, palm_center: np.ndarray, drop_radius: float) -> np.ndarray:
    """(N,) True where the task's drop rule triggers at any predicted step."""
    return (drop_margin(pos, palm_center, drop_radius) < 0).any(axis=-1)


@dataclasses.dataclass
class GraspCost:
    """Keep the object in the hand: near its rest pose, slow, not about to fall.

    Keyword Args:
        palm_center: the palm's inner-face centre (world).
        rest_offset: the object's rest position relative to the palm centre.
        tolerance: distance from the rest position that costs nothing (m).
        w_position: weight of the squared excess distance (per m^2).
        w_velocity: weight of the mean squared object speed (per (m/s)^2).
        w_axial: weight of the squared offset along the knuckle line (world y, the rest direction
            of the primary axis), with no tolerance: a finger wave also conveys the object along
            its axis, and it slides out of the hand sideways unless that drift is fought early.
        drop_radius: the task's drop rule radius (m).
        drop_penalty: added to candidates predicted to drop (large: such candidates are rejected
            whenever any candidate keeps the object).
    """

    palm_center: np.ndarray
    rest_offset: np.ndarray
    tolerance: float = 0.02
    w_position: float = 2.0e3
    w_velocity: float = 5.0
    w_axial: float = 2.0e3
    drop_radius: float = 0.10
    drop_penalty: float = 1.0e3

    def __call__(self, pos: np.ndarray, linvel: np.ndarray) -> np.ndarray:
        delta = pos - (self.palm_center + self.rest_offset)
        offset = np.linalg.norm(delta, axis=-1)
        position = (np.maximum(offset - self.tolerance, 0.0) ** 2).mean(axis=-1)
        axial = (delta[..., 1] ** 2).mean(axis=-1)
        velocity = (linvel**2).sum(axis=-1).mean(axis=-1)
        drop = predicted_drop(pos, self.palm_center, self.drop_radius)
        return (
            self.w_position * position
            + self.w_axial * axial
            + self.w_velocity * velocity
            + self.drop_penalty * drop
        )

    @classmethod
    def from_twin(cls, twin, **kwargs) -> "GraspCost":
        """The grasp cost around ``twin``'s palm and its object's rest pose (``kwargs``: the weights)."""
        from torchrl_mpc.envs.scene import object_rest_pose

        data = twin.make_data()
        palm = data.site_xpos[twin.index.palm_site].copy()
        rest_pos, _ = object_rest_pose(twin.object, palm[2])
        return cls(palm_center=palm, rest_offset=rest_pos - palm, **kwargs)


@dataclasses.dataclass
class Prediction:
    """What a cost sees of ``N`` candidate plans rolled out ``H`` control steps on the twin.

    Attributes:
        thetas: (N, D) the candidates' plan parameters.
        pos, quat, linvel: (N, H, 3), (N, H, 4) and (N, H, 3): the object's predicted position,
            orientation (w x y z) and linear velocity at the end of each control step.
        quat0: (4,) the measured object orientation the rollouts start from.
        goal: the goal read from the tensordict (for costs with ``needs_goal``), else ``None``.
    """

    thetas: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    linvel: np.ndarray
    quat0: np.ndarray
    goal: float | None = None


@dataclasses.dataclass
class RotationCost:
    """Keep the grasp and rotate about the object's primary axis.

    ``cost = grasp - w_rotation * min(progress, cap) + w_overspeed * max(progress - cap, 0)``

    Keyword Args:
        grasp: the :class:`GraspCost`.
        w_rotation: cost per rad of predicted rotation progress over the horizon.
        max_progress: predicted progress beyond this (rad over the horizon) earns nothing. The twin can
            rotate the prism much faster than it can keep it: an uncapped planner drops it; a cap makes
            the MPC a cautious, reliable demonstrator (the paper's MPC rotates at 9.9 deg/s, never drops).
        w_overspeed: cost per rad of predicted progress beyond ``max_progress``. With 0 the cap only stops
            paying, and a planner searching around a fast gait keeps the gait's pace; a positive weight makes
            the cap a target pace (the paper's MPC is slow by design, and a slow demonstrator is what the
            pretrained policy inherits).
        direction: sign of the desired rotation about the object's local z (as the task's).

    Examples:
        >>> grasp = GraspCost(palm_center=np.zeros(3), rest_offset=np.array([0.0, 0.0, 0.03]))
        >>> cost = RotationCost(grasp, w_rotation=10.0)
        >>> still = np.tile([1.0, 0.0, 0.0, 0.0], (2, 3, 1))
        >>> turned = still.copy(); turned[1, -1] = [np.cos(0.05), 0.0, 0.0, np.sin(0.05)]  # 0.1 rad about z
        >>> p = Prediction(thetas=np.zeros((2, 1)), pos=np.tile([0.0, 0.0, 0.03], (2, 3, 1)), quat=turned,
        ...                linvel=np.zeros((2, 3, 3)), quat0=still[0, 0])
        >>> np.round(cost(p), 3).tolist()  # the turned candidate costs 10 * 0.1 less
        [0.0, -1.0]
    """

    grasp: GraspCost
    w_rotation: float = 10.0
    max_progress: float = math.inf
    w_overspeed: float = 0.0
    direction: float = 1.0
    needs_goal: ClassVar[bool] = False

    def __post_init__(self):
        if self.w_overspeed < 0:
            raise ValueError(f"w_overspeed must be >= 0 (a cost per rad beyond max_progress), got {self.w_overspeed}")
        if self.w_overspeed > 0 and not math.isfinite(self.max_progress):
            raise ValueError("w_overspeed > 0 needs a finite max_progress (the pace beyond which progress costs)")

    def __call__(self, p: Prediction) -> np.ndarray:
        progress = rotation_progress(p.quat0, p.quat, self.direction)[:, -1]
        excess = np.maximum(progress - self.max_progress, 0.0) if self.w_overspeed else 0.0
        return (self.grasp(p.pos, p.linvel) - self.w_rotation * np.minimum(progress, self.max_progress)
                + self.w_overspeed * excess)


@dataclasses.dataclass
class HeadingCost:
    """Keep the grasp and bring the primary axis to the goal heading: ``grasp + w_heading * mean |error|``.

    Keyword Args:
        grasp: the :class:`GraspCost`.
        w_heading: cost per rad of mean |heading error| over the horizon.
    """

    grasp: GraspCost
    w_heading: float = 20.0
    direction: float = 1.0  # the reorientation task counts rotation about local +z (the shield reads it)
    needs_goal: ClassVar[bool] = True

    def __call__(self, p: Prediction) -> np.ndarray:
        if p.goal is None:
            raise ValueError("HeadingCost needs the goal heading: the MPC passes it when the cost has needs_goal")
        error = np.abs((heading(p.quat) - p.goal + np.pi) % (2 * np.pi) - np.pi)
        return self.grasp(p.pos, p.linvel) + self.w_heading * error.mean(axis=-1)
