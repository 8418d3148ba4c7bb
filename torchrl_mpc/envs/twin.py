"""The digital twin: the nominal hand and object the MPC plans with, set only from measurements.

The twin has the nominal parameters of :data:`torchrl_mpc.envs.reality_gap.NOMINAL_PARAMS`, no noise
and no latency, and a configurable (coarser) timestep. It never reads the plant's simulator state:
:meth:`DigitalTwin.set_state` takes a measured-state vector (:mod:`torchrl_mpc.envs.measured_state`).
"""
from __future__ import annotations

import mujoco
import numpy as np

from torchrl_mpc.envs.measured_state import pack_measured_state, unpack_measured_state
from torchrl_mpc.envs.objects import ObjectSpec, get_object
from torchrl_mpc.envs.reality_gap import NOMINAL_PARAMS
from torchrl_mpc.envs.rotations import quat_conj, quat_rotate
from torchrl_mpc.envs.scene import HandModel, SceneIndex, build_scene, scale_dynamics

__all__ = ["DigitalTwin"]


class DigitalTwin:
    """Nominal MuJoCo model of the hand and ``obj``.

    Args:
        obj: object name or :class:`ObjectSpec` (the adaptation experiment swaps it).

    Keyword Args:
        timestep: twin physics step (s); 5 ms trades a little fidelity for 2.5x fewer physics steps than the plant's 2 ms.
        params: overrides of the nominal parameters (keys of :data:`NOMINAL_PARAMS` but ``size_scale``), e.g.
            a pessimistic twin at the edges of the reality gap for a safety check
            (``dict(object_friction=0.3, object_mass=0.2, gain_scale=0.6)``). Default: the nominal twin.
        hand_model: a :class:`~torchrl_mpc.envs.scene.HandModel` the twin shares with the plant (hand
            properties a lab has identified, such as the driver's torque caps); ``None``: the MJCF as written.

    Examples:
        >>> twin = DigitalTwin("hex45", timestep=0.005)
        >>> data = twin.make_data()
        >>> state = twin.measure(data)
        >>> twin.set_state(data, state)
        >>> bool(np.allclose(twin.measure(data), state))
        True
    """

    def __init__(self, obj: str | ObjectSpec = "hex45", *, timestep: float = 0.005, params: dict | None = None,
                 hand_model: HandModel | None = None):
        self.object = get_object(obj)
        self.timestep = timestep
        allowed = set(NOMINAL_PARAMS) - {"size_scale"}
        unknown = set(params or {}) - allowed
        if unknown:
            raise ValueError(f"DigitalTwin params {sorted(unknown)} are unknown; allowed: {sorted(allowed)}")
        p = {**NOMINAL_PARAMS, **(params or {})}
        self.params = p
        self.model = build_scene(
            self.object,
            timestep=timestep,
            object_friction=p["object_friction"],
            fingertip_friction=p["fingertip_friction"],
            hand_friction=p["hand_friction"],
            hand_model=hand_model,
        )
        self.index = SceneIndex.from_model(self.model)
        if params:  # the nominal twin keeps the object's own mass: only an override rescales it
            scale_dynamics(self.model, self.index,
                           object_mass=p["object_mass"] * self.object.mass / NOMINAL_PARAMS["object_mass"],
                           gain_scale=p["gain_scale"], damping_scale=p["damping_scale"])

    def make_data(self) -> mujoco.MjData:
        data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, data)
        return data

    def set_state(self, data: mujoco.MjData, measured: np.ndarray) -> None:
        """Set ``data`` (qpos, qvel, ctrl, time) from a measured-state vector and run ``mj_forward``."""
        measured = np.asarray(measured, dtype=np.float64)
        fields = unpack_measured_state(measured)
        if measured.ndim != 1 or not np.all(np.isfinite(measured)):
            raise ValueError("DigitalTwin.set_state expects one finite measured-state vector")
        quat = fields["object_quat"]
        norm = np.linalg.norm(quat)
        if not 0.9 < norm < 1.1:
            raise ValueError(f"measured object quaternion has norm {norm:.3f}; expected a unit quaternion")
        idx = self.index
        data.qpos[idx.joint_qpos] = fields["joint_pos"]
        data.qvel[idx.joint_dof] = fields["joint_vel"]
        a, v = idx.object_qpos, idx.object_dof
        data.qpos[a : a + 3] = fields["object_pos"]
        data.qpos[a + 3 : a + 7] = quat / norm
        data.qvel[v : v + 3] = fields["object_linvel"]
        # A free joint's angular velocity is in the body frame; the measurement is in the rig frame.
        data.qvel[v + 3 : v + 6] = quat_rotate(quat_conj(quat / norm), fields["object_angvel"])
        data.ctrl[:] = fields["last_command"]
        data.time = float(fields["time"][0])
        data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, data)

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        """The measured state the twin's current state would produce on a noise-free rig."""
        idx = self.index
        a, v = idx.object_qpos, idx.object_dof
        quat = data.qpos[a + 3 : a + 7]
        return pack_measured_state(
            time=data.time,
            joint_pos=data.qpos[idx.joint_qpos],
            joint_vel=data.qvel[idx.joint_dof],
            object_pos=data.qpos[a : a + 3],
            object_quat=quat,
            object_linvel=data.qvel[v : v + 3],
            object_angvel=quat_rotate(quat, data.qvel[v + 3 : v + 6]),
            last_command=data.ctrl,
        )
