"""The reality gap: how the plant differs from the nominal twin the MPC plans with.

A :class:`RealityGap` holds ranges; :meth:`RealityGap.sample` draws one :class:`GapSample` per episode
from a seeded generator, the way a real rig differs a little every time the object is put back.
Ranges start from the paper's published domain-randomisation table:

==========================  ======================  ===============================================
quantity                    ``hardware-like``       note
==========================  ======================  ===============================================
object size scale           U[1.00, 1.05]           mass rescaled with volume (paper table)
object mass                 U[0.15, 0.20] kg        the real object (paper table)
object sliding friction     U[0.3, 0.5]             paper table
fingertip sliding friction  U[0.5, 0.8]             paper table
other hand geoms friction   U[0.1, 0.3]             paper table
joint position-gain scale   U[0.6, 1.2]             paper table (Allegro PD gains)
joint damping scale         U[0.7, 1.3]             ours: the table randomises gains only
command latency             0 or 1 control step     ours: P(1 step) = 0.5
initial object y offset     U[-0.01, 0.01] m        paper table
object position noise       sigma 0.002 m           ours: motion capture is mm-accurate
object orientation noise    sigma 0.01 rad          ours: axis-angle perturbation
joint position noise        sigma 0.005 rad         ours: encoder + calibration error
==========================  ======================  ===============================================

The paper's observation-noise sigmas (0.01 m, 0.05 rad, ...) are inflated on purpose for sim-to-real
robustness of its PPO baseline; they are far above what a mocap rig measures, so the plant uses the
smaller sensor-level values above (the PPO baseline keeps the paper's table for its own randomisation).
Velocities are not noised separately: they are finite differences of the noisy readings, as on a rig.

The ``sim-dr`` preset is the domain randomisation of the paper's sim-to-real PPO baseline: the table's
ranges on a simulator with nominal damping and no latency (those two are part of the gap the policy
must cross). Its observation and action noise are the paper's per-entry sigmas, applied to the
observation by :class:`~torchrl_mpc.envs.wrappers.ObservationNoise` rather than to the sensors here.

The ``nominal`` preset has every range collapsed to the twin's value and no noise or latency.

The ``hardware-v2`` preset draws as ``hardware-like`` does, on a hand model (:class:`~torchrl_mpc.envs.scene.HandModel`:
friction cone, impratio, armature, joint friction, per-joint torque caps) moved to public figures for an Allegro
hand; each value's source is beside it below. Presets are versioned: a new calibration is a new preset, and the
earlier ones keep the MJCF as written, so results measured on them stay comparable.
"""
from __future__ import annotations

import dataclasses
from typing import Tuple

import numpy as np

from torchrl_mpc.envs.scene import HandModel

__all__ = ["RealityGap", "GapSample", "PRESETS", "get_preset", "NOMINAL_PARAMS", "CALIBRATED_PRESET", "V4_TORQUE_LIMITS"]

Range = Tuple[float, float]

# The twin's parameters (the centre of the hardware-like ranges where the paper gives one).
NOMINAL_PARAMS = dict(
    size_scale=1.0,
    object_mass=0.175,
    object_friction=0.4,
    fingertip_friction=0.65,
    hand_friction=0.2,
    gain_scale=1.0,
    damping_scale=1.0,
)

# Physically meaningful bounds: ranges outside them are rejected (they would be typos, not gaps).
_ALLOWED: dict[str, Range] = dict(
    size_scale=(0.5, 2.0),
    object_mass=(0.01, 2.0),
    object_friction=(0.0, 3.0),
    fingertip_friction=(0.0, 3.0),
    hand_friction=(0.0, 3.0),
    gain_scale=(0.1, 10.0),
    damping_scale=(0.1, 10.0),
    init_y_offset=(-0.03, 0.03),
)
_MAX_LATENCY_STEPS = 3


@dataclasses.dataclass(frozen=True)
class GapSample:
    """One episode's plant parameters (all fields plain floats / ints)."""

    size_scale: float
    object_mass: float
    object_friction: float
    fingertip_friction: float
    hand_friction: float
    gain_scale: float
    damping_scale: float
    latency_steps: int
    init_y_offset: float
    object_pos_noise: float
    object_rot_noise: float
    joint_pos_noise: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: The fields of a :class:`GapSample`, in order (the ``gap_draw`` info entry of the tasks).
GAP_FIELDS = tuple(f.name for f in dataclasses.fields(GapSample))


@dataclasses.dataclass(frozen=True)
class RealityGap:
    """Ranges (low, high) sampled uniformly per episode, plus sensor-noise sigmas and latency odds.

    Keyword Args:
        size_scale, object_mass, object_friction, fingertip_friction, hand_friction, gain_scale,
            damping_scale, init_y_offset: ``(low, high)`` uniform ranges.
        latency_probs: probabilities of a command latency of 0, 1, ... control steps.
        object_pos_noise (m), object_rot_noise (rad), joint_pos_noise (rad): Gaussian sigmas per reading.
        model: a :class:`~torchrl_mpc.envs.scene.HandModel`: hand-model properties (cone, impratio, armature,
            joint friction, torque caps) the plant builds with, fixed for every episode; the default keeps the
            MJCF as written (as every preset but ``hardware-v2`` does). The twin does not read it.

    Examples:
        >>> gap = get_preset("hardware-like")
        >>> sample = gap.sample(np.random.default_rng(0))
        >>> 0.15 <= sample.object_mass <= 0.20
        True
    """

    size_scale: Range = (1.0, 1.0)
    object_mass: Range = (0.175, 0.175)
    object_friction: Range = (0.4, 0.4)
    fingertip_friction: Range = (0.65, 0.65)
    hand_friction: Range = (0.2, 0.2)
    gain_scale: Range = (1.0, 1.0)
    damping_scale: Range = (1.0, 1.0)
    init_y_offset: Range = (0.0, 0.0)
    latency_probs: Tuple[float, ...] = (1.0,)
    object_pos_noise: float = 0.0
    object_rot_noise: float = 0.0
    joint_pos_noise: float = 0.0
    model: HandModel = HandModel()

    def __post_init__(self):
        if not isinstance(self.model, HandModel):
            raise ValueError(f"RealityGap.model={self.model!r} is invalid: need a HandModel")
        for name, (lo_ok, hi_ok) in _ALLOWED.items():
            value = getattr(self, name)
            if not isinstance(value, (tuple, list)) or len(value) != 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value
            ):
                raise ValueError(
                    f"RealityGap.{name}={value!r} is invalid: need a (low, high) pair of numbers within "
                    f"[{lo_ok}, {hi_ok}] (a fixed value v is (v, v))"
                )
            if not (lo_ok <= value[0] <= value[1] <= hi_ok):
                raise ValueError(
                    f"RealityGap.{name}={value!r} is invalid: need low <= high within [{lo_ok}, {hi_ok}]"
                )
        probs = np.asarray(self.latency_probs, dtype=float)
        if (
            probs.ndim != 1
            or not 1 <= len(probs) <= _MAX_LATENCY_STEPS + 1
            or (probs < 0).any()
            or abs(probs.sum() - 1) > 1e-6
        ):
            raise ValueError(
                f"RealityGap.latency_probs={self.latency_probs!r} is invalid: need 1 to "
                f"{_MAX_LATENCY_STEPS + 1} non-negative probabilities (latency 0, 1, ... steps) summing to 1"
            )
        for name in ("object_pos_noise", "object_rot_noise", "joint_pos_noise"):
            if not 0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"RealityGap.{name}={getattr(self, name)!r} is invalid: need a sigma in [0, 1]")

    def sample(self, rng: np.random.Generator) -> GapSample:
        """Draw one episode's parameters; the mass is drawn, then rescaled with the size (volume)."""
        draw = {name: float(rng.uniform(*getattr(self, name))) for name in _ALLOWED}
        draw["object_mass"] *= draw["size_scale"] ** 3
        latency = int(rng.choice(len(self.latency_probs), p=np.asarray(self.latency_probs) / sum(self.latency_probs)))
        return GapSample(
            latency_steps=latency,
            object_pos_noise=self.object_pos_noise,
            object_rot_noise=self.object_rot_noise,
            joint_pos_noise=self.joint_pos_noise,
            **draw,
        )


PRESETS: dict[str, RealityGap] = {
    "nominal": RealityGap(),
    "hardware-like": RealityGap(
        size_scale=(1.0, 1.05),
        object_mass=(0.15, 0.20),
        object_friction=(0.3, 0.5),
        fingertip_friction=(0.5, 0.8),
        hand_friction=(0.1, 0.3),
        gain_scale=(0.6, 1.2),
        damping_scale=(0.7, 1.3),
        init_y_offset=(-0.01, 0.01),
        latency_probs=(0.5, 0.5),
        object_pos_noise=0.002,
        object_rot_noise=0.01,
        joint_pos_noise=0.005,
    ),
}
# The PPO baseline's simulator: the same randomisation table, with nominal damping, no latency and no
# sensor noise (its observation noise is applied by the ObservationNoise wrapper instead).
PRESETS["sim-dr"] = dataclasses.replace(PRESETS["hardware-like"], damping_scale=(1.0, 1.0), latency_probs=(1.0,),
                                        object_pos_noise=0.0, object_rot_noise=0.0, joint_pos_noise=0.0)


# The Allegro V4 driver's per-joint torque caps (N m): its PWM limits (roll, near, middle, far: 250, 450, 300, 190 x 1.5
# for the fingers, 350, 270, 180, 180 x 1.5 for the thumb) over its torque-to-PWM factor for a V4 hand (1200), each
# finger base -> tip, then the thumb (simlabrobotics/allegro_hand_ros_v4, src/allegro_hand_driver/src/AllegroHandDrv.cpp).
V4_TORQUE_LIMITS = (0.3125, 0.5625, 0.375, 0.2375) * 3 + (0.4375, 0.3375, 0.225, 0.225)

# hardware-v2: hardware-like's per-episode ranges (the paper's table) on a hand model moved, property by property, to
# the public figures for an Allegro hand (shared/notes/allegro-hand-facts.md, "Fidelity"; the choice and its
# measurements: experiments/plant_fidelity/calibration). The twin keeps the MJCF as written: none of these is
# something the paper's twin is said to know, so each is part of the gap.
PRESETS["hardware-v2"] = dataclasses.replace(
    PRESETS["hardware-like"],
    model=HandModel(
        # Real dry friction is isotropic: the elliptic cone of Menagerie's wonik_allegro scene, with impratio 10
        # (MuJoCo's XML reference: impratio > 1 with an elliptic cone stops contacts creeping inside the cone;
        # 10 as in Menagerie's gripper scenes, below the 100 of its LEAP hand).
        cone="elliptic",
        impratio=10.0,
        # Reflected rotor inertia: 0.001 in HORA and IsaacGymEnvs' Allegro task, 0.002 in DeXtreme's; the middle.
        armature=0.0015,
        # Joint dry friction: no Allegro measurement is public; 0.02 is mujoco_playground's LEAP-hand figure.
        frictionloss=0.02,
        # The V4 driver's torque caps per joint instead of the one 0.7 N m of the older velocity-saturation node.
        torque_limits=V4_TORQUE_LIMITS,
    ),
)
# stress: a plant harsher than any other preset, for robustness checks only (issue 29: "off the calibration plant");
# no setting of the project is chosen on it. From hardware-like: a more slippery prism and fingertips (the low ends of
# PLA on silicone-rubber tips), a prism a third heavier, up to two steps of latency, twice the sensor noise.
PRESETS["stress"] = dataclasses.replace(
    PRESETS["hardware-like"],
    object_mass=(0.20, 0.27),
    object_friction=(0.2, 0.35),
    fingertip_friction=(0.35, 0.6),
    latency_probs=(0.25, 0.5, 0.25),
    object_pos_noise=0.004,
    object_rot_noise=0.02,
    joint_pos_noise=0.01,
)
#: The newest calibrated preset (the one experiments/plant_fidelity/calibration measures).
CALIBRATED_PRESET = "hardware-v2"


def get_preset(name_or_gap: str | RealityGap) -> RealityGap:
    """Look a preset up by name (``nominal``, ``hardware-like``, ``sim-dr``, ``hardware-v2``, ``stress``) or pass a
    :class:`RealityGap` through."""
    if isinstance(name_or_gap, RealityGap):
        return name_or_gap
    try:
        return PRESETS[name_or_gap]
    except KeyError:
        raise ValueError(
            f"unknown reality-gap preset {name_or_gap!r}; valid presets: {sorted(PRESETS)} (or pass a RealityGap)"
        ) from None
