"""MPC costs over predicted twin trajectories (vectorised over candidates and time).

All functions take object positions ``pos`` (N, H, 3) and orientations ``quat`` (N, H, 4, w x y z)
at the control boundaries of each candidate's rollout. The RL reward of the tasks is *not* used
here: the MPC optimises its own shaped cost (the dataset is later labelled with the RL reward).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["GraspCost", "rotation_progress", "heading", "predicted_drop"]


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


def predicted_drop(pos: np.ndarray, palm_center: np.ndarray, drop_radius: float) -> np.ndarray:
    """(N,) True where the task's drop rule triggers at any predicted step."""
    below = pos[..., 2] < palm_center[2]
    away = np.linalg.norm(pos - palm_center, axis=-1) > drop_radius
    return (below | away).any(axis=-1)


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
