"""Compose the MuJoCo model of the hand plus one object, and index what the tasks read.

The plant and the twin are built by the same function, so they differ only in the parameters passed
(object size and mass, friction, gains, damping, timestep): that difference *is* the reality gap.

Examples:
    >>> import numpy as np
    >>> low, high = joint_limits()
    >>> bool(np.allclose(action_to_targets(-np.ones(16)), low)), bool(np.allclose(targets_to_action(high), 1.0))
    (True, True)
"""
from __future__ import annotations

import dataclasses
import functools
import math
from importlib import resources

import mujoco
import numpy as np

from torchrl_mpc.envs.objects import ObjectSpec, add_object, get_object

__all__ = [
    "HAND_XML",
    "JOINT_NAMES",
    "FINGERTIP_SITES",
    "HOME_QPOS",
    "HandModel",
    "SceneIndex",
    "build_scene",
    "object_rest_pose",
    "joint_limits",
    "action_to_targets",
    "targets_to_action",
]

HAND_XML = resources.files("torchrl_mpc.envs") / "assets" / "allegro_right.xml"

JOINT_NAMES = tuple(f"{finger}j{i}" for finger in ("ff", "mf", "rf", "th") for i in range(4))
FINGERTIP_SITES = ("ff_tip", "mf_tip", "rf_tip", "th_tip")

# A cradle: fingers curled so their tips hover over the object's finger-side top edge, thumb raised
# on the wrist side, so an object lying across the palm rests in the pocket between them.
HOME_QPOS = np.array(
    [0.0, 0.9, 0.9, 0.9] * 3 + [1.30, 0.60, 0.40, 0.40],
    dtype=np.float64,
)

# Object at rest: primary axis along the knuckle line (world y), a flat face down on the palm.
_OBJECT_REST_X = 0.025  # world x of the axis: over the palm, next to the knuckles
# local z -> world -y, local +y -> world up: positive rotation about local z rolls the top towards
# the fingertips (world -x), the direction finger flexion drives.
_OBJECT_REST_QUAT = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)


def object_rest_pose(obj: ObjectSpec, palm_surface_z: float, y_offset: float = 0.0):
    """Nominal placement (pos, quat) of ``obj`` resting on the palm, before the settle phase."""
    return (
        np.array([_OBJECT_REST_X, y_offset, palm_surface_z + obj.rest_height + 0.002]),
        np.array(_OBJECT_REST_QUAT),
    )


_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}


@dataclasses.dataclass(frozen=True)
class HandModel:
    """Model-level properties of the hand that the MJCF fixes for every preset alike (``None``: keep the MJCF's).

    A plant preset sets them to describe a different hand (a calibration); they are fixed per hand, not drawn
    per episode, because a rig's motors, bearings and driver do not change when the object is put back.
    They are applied to the model spec before it compiles, so MuJoCo derives everything that depends on them.

    Keyword Args:
        cone: friction cone, ``"pyramidal"`` or ``"elliptic"``.
        impratio: ratio of frictional to normal constraint impedance (MuJoCo's ``option/impratio``, >= 1;
            with an elliptic cone, > 1 makes friction stiffer so contacts creep less inside the cone).
        armature: reflected rotor inertia added to every hand joint (kg m^2).
        frictionloss: dry (Coulomb) joint friction of every hand joint (N m).
        torque_limits: 16 actuator torque caps (N m), one per joint in ``JOINT_NAMES`` order, or 4 values
            (base to tip) used for each of the three fingers and the thumb alike.

    Examples:
        >>> model = build_scene("hex45", hand_model=HandModel(cone="elliptic", armature=0.001))
        >>> int(model.opt.cone) == int(mujoco.mjtCone.mjCONE_ELLIPTIC), float(model.dof_armature[0])
        (True, 0.001)
    """

    cone: str | None = None
    impratio: float | None = None
    armature: float | None = None
    frictionloss: float | None = None
    torque_limits: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.cone is not None and self.cone not in _CONES:
            raise ValueError(f"HandModel.cone={self.cone!r} is invalid: need one of {sorted(_CONES)} or None")
        checks = dict(impratio=(1.0, 1000.0), armature=(0.0, 1.0), frictionloss=(0.0, 1.0))
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if value is not None and not (isinstance(value, (int, float)) and lo <= value <= hi):
                raise ValueError(f"HandModel.{name}={value!r} is invalid: need a number in [{lo}, {hi}] or None")
        if self.torque_limits is not None:
            limits = tuple(self.torque_limits)
            if len(limits) not in (4, 16) or not all(isinstance(v, (int, float)) and 0 < v <= 10 for v in limits):
                raise ValueError(
                    f"HandModel.torque_limits={self.torque_limits!r} is invalid: need 16 caps (one per joint, "
                    "JOINT_NAMES order) or 4 (base to tip, every finger alike), each in (0, 10] N m, or None"
                )
            object.__setattr__(self, "torque_limits", limits * 4 if len(limits) == 4 else limits)

    def apply(self, spec: mujoco.MjSpec) -> None:
        """Write the set properties into ``spec`` (before it compiles)."""
        if self.cone is not None:
            spec.option.cone = _CONES[self.cone]
        if self.impratio is not None:
            spec.option.impratio = self.impratio
        joints = {joint.name: joint for joint in spec.joints}
        for name in JOINT_NAMES:
            if self.armature is not None:
                joints[name].armature = self.armature
            if self.frictionloss is not None:
                joints[name].frictionloss = self.frictionloss
        if self.torque_limits is not None:
            caps = dict(zip(JOINT_NAMES, self.torque_limits))
            for actuator in spec.actuators:
                cap = caps[actuator.target]
                actuator.forcerange = [-cap, cap]
                actuator.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def scale_dynamics(model: mujoco.MjModel, index: "SceneIndex", *, object_mass: float, gain_scale: float = 1.0,
                   damping_scale: float = 1.0) -> None:
    """Set the object's mass (inertia scaled with it) and scale the joints' PD gains and damping, in place."""
    body = index.object_body
    model.body_inertia[body] *= object_mass / model.body_mass[body]
    model.body_mass[body] = object_mass
    model.actuator_gainprm[:, 0] *= gain_scale
    model.actuator_biasprm[:, 1] *= gain_scale
    model.dof_damping[index.joint_dof] *= damping_scale


def build_scene(
    obj: str | ObjectSpec = "hex45",
    *,
    timestep: float = 0.002,
    object_friction: float = 0.4,
    fingertip_friction: float = 0.65,
    hand_friction: float = 0.2,
    hand_model: HandModel | None = None,
) -> mujoco.MjModel:
    """Compile the hand with ``obj`` lying in it.

    Args:
        obj: an object name from :data:`torchrl_mpc.envs.objects.OBJECTS` or an :class:`ObjectSpec`.
        timestep: physics step (s); the plant uses 2 ms, a twin may use 5 ms.
        object_friction, fingertip_friction, hand_friction: sliding friction coefficients.
        hand_model: a :class:`HandModel` (cone, impratio, armature, joint friction, torque caps) applied to
            the MJCF before it compiles; ``None`` keeps the MJCF as written.
    """
    obj = get_object(obj)
    if not timestep > 0:
        raise ValueError(f"timestep must be > 0, got {timestep}")
    spec = mujoco.MjSpec.from_file(str(HAND_XML))
    spec.option.timestep = timestep
    for geom in spec.geoms:
        if geom.name.endswith("_tip"):
            geom.friction[0] = fingertip_friction
        else:
            geom.friction[0] = hand_friction
    palm_surface_z = 0.3 + 0.0111  # palm body height + inner-face offset (see the XML)
    pos, quat = object_rest_pose(obj, palm_surface_z)
    add_object(spec, obj, pos=pos, quat=quat, friction=object_friction)
    if hand_model is not None:
        hand_model.apply(spec)
    return spec.compile()


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Addresses into ``MjData`` that the tasks and the MPC use (computed once per model)."""

    joint_qpos: np.ndarray  # (16,) qpos addresses of the hand joints, in JOINT_NAMES order
    joint_dof: np.ndarray  # (16,) dof addresses of the hand joints
    object_qpos: int  # first of the object's 7 qpos (pos, quat wxyz)
    object_dof: int  # first of the object's 6 dofs (lin vel world, ang vel local)
    object_body: int
    object_geom: int
    palm_site: int
    tip_sites: np.ndarray  # (4,)
    joint_low: np.ndarray
    joint_high: np.ndarray

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> "SceneIndex":
        joints = [model.joint(name) for name in JOINT_NAMES]
        obj_joint = model.joint("object")
        return cls(
            joint_qpos=np.array([j.qposadr[0] for j in joints]),
            joint_dof=np.array([j.dofadr[0] for j in joints]),
            object_qpos=int(obj_joint.qposadr[0]),
            object_dof=int(obj_joint.dofadr[0]),
            object_body=int(model.body("object").id),
            object_geom=int(model.geom("object").id),
            palm_site=int(model.site("palm_center").id),
            tip_sites=np.array([model.site(name).id for name in FINGERTIP_SITES]),
            joint_low=np.array([j.range[0] for j in joints]),
            joint_high=np.array([j.range[1] for j in joints]),
        )


@functools.lru_cache(maxsize=1)
def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the 16 hand joints in ``JOINT_NAMES`` order, read from the hand model."""
    model = mujoco.MjModel.from_xml_path(str(HAND_XML))
    ranges = np.array([model.joint(name).range for name in JOINT_NAMES])
    ranges.setflags(write=False)
    return ranges[:, 0], ranges[:, 1]


def action_to_targets(action: np.ndarray) -> np.ndarray:
    """Map actions in [-1, 1]^16 (clipped) linearly to joint targets: -1 -> lower, +1 -> upper limit."""
    low, high = joint_limits()
    return low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def targets_to_action(targets: np.ndarray) -> np.ndarray:
    """Inverse of :func:`action_to_targets` (not clipped)."""
    low, high = joint_limits()
    return 2.0 * (np.asarray(targets) - low) / (high - low) - 1.0
