"""The plants the calibration compares: one factor at a time against hardware-like, values from public figures.

Each :class:`Variant` is a plant (a :class:`~torchrl_mpc.envs.RealityGap`) and, for a few, a twin that shares the
changed hand property. The figures and their sources are those of ``shared/notes/allegro-hand-facts.md``
("Fidelity"); ``mpc_sensitivity.py`` and ``gait_speed.py`` run them.
"""
from __future__ import annotations

import dataclasses
import json

from torchrl_mpc.envs import reality_gap
from torchrl_mpc.envs.reality_gap import PRESETS, V4_TORQUE_LIMITS, RealityGap, get_preset
from torchrl_mpc.envs.scene import HandModel

SEED_BASE = 70000  # calibration seeds: no reported result uses 70000-89999

HW = PRESETS["hardware-like"]


def _hw(**changes) -> RealityGap:
    return dataclasses.replace(HW, **changes)


def _hw_model(**model) -> RealityGap:
    return _hw(model=HandModel(**model))


@dataclasses.dataclass(frozen=True)
class Variant:
    """A plant, and the hand model the MPC's twin is built with (``None``: the nominal twin, as the examples)."""

    name: str
    factor: str
    plant: RealityGap | str
    twin_model: HandModel | None = None
    source: str = ""

    def describe(self) -> dict:
        # A preset by name is stored with its parameters, so that a changed preset is seen as a changed variant.
        plant = dict(preset=self.plant, **dataclasses.asdict(get_preset(self.plant))) if isinstance(self.plant, str) \
            else dataclasses.asdict(self.plant)
        twin = None if self.twin_model is None else dataclasses.asdict(self.twin_model)
        return json.loads(json.dumps(dict(plant=plant, twin_model=twin)))  # tuples -> lists, as stored


def variants() -> list[Variant]:
    """The sensitivity table's rows (values only within allegro-hand-facts.md's public figures)."""
    out = [
        Variant("nominal", "no gap (plant = twin, 2 ms)", "nominal", source="the twin's own parameters"),
        Variant("hardware-like", "the current plant", "hardware-like", source="reality_gap.py"),
        Variant("elliptic", "cone elliptic, impratio 1", _hw_model(cone="elliptic"),
                source="Menagerie wonik_allegro scene: elliptic cone"),
        Variant("elliptic-imp10", "cone elliptic, impratio 10", _hw_model(cone="elliptic", impratio=10.0),
                source="MuJoCo XML reference: impratio > 1 prevents slip with elliptic cones"),
        Variant("elliptic-imp100", "cone elliptic, impratio 100", _hw_model(cone="elliptic", impratio=100.0),
                source="Menagerie leap_hand right_hand.xml: elliptic, impratio 100"),
        Variant("torque-v4", "V4 driver torque caps per joint (plant only)", _hw_model(torque_limits=V4_TORQUE_LIMITS),
                source="allegro_hand_ros_v4 AllegroHandDrv.cpp (PWM limits / 1200)"),
        Variant("torque-v4-twin", "V4 torque caps, plant and twin", _hw_model(torque_limits=V4_TORQUE_LIMITS),
                twin_model=HandModel(torque_limits=V4_TORQUE_LIMITS), source="as above; a lab's twin would know them"),
        Variant("armature-0.001", "armature 0.001 (plant only)", _hw_model(armature=0.001),
                source="HORA, IsaacGymEnvs allegro_hand.py"),
        Variant("armature-0.002", "armature 0.002 (plant only)", _hw_model(armature=0.002), source="DeXtreme"),
        Variant("frictionloss-0.02", "joint frictionloss 0.02 (plant only)", _hw_model(frictionloss=0.02),
                source="mujoco_playground leap_hand ('rough guess')"),
        Variant("frictionloss-0.05", "joint frictionloss 0.05 (plant only)", _hw_model(frictionloss=0.05),
                source="2.5x the LEAP guess: the upper end of the brief's range; no measurement found"),
        Variant("latency-1", "command latency always 1 step", _hw(latency_probs=(0.0, 1.0)),
                source="DeXtreme ADR latency up to 15 physics steps"),
        Variant("latency-2", "command latency always 2 steps", _hw(latency_probs=(0.0, 0.0, 1.0)),
                source="upper end of the brief's range"),
        Variant("gain-0.6", "position gain scale 0.6 (fixed)", _hw(gain_scale=(0.6, 0.6)),
                source="paper DR table U[0.6, 1.2]: its low end"),
        Variant("gain-1.2", "position gain scale 1.2 (fixed)", _hw(gain_scale=(1.2, 1.2)),
                source="paper DR table: its high end; V4 driver kp 4000/1200 = 1.1x ours"),
        Variant("objfric-0.3", "object friction 0.3 (fixed)", _hw(object_friction=(0.3, 0.3)),
                source="paper DR table U[0.3, 0.5]: its low end"),
        Variant("objfric-0.8", "object friction 0.8 (fixed)", _hw(object_friction=(0.8, 0.8)),
                source="DeXtreme object 0.4-0.8; rubber on PLA 0.62-0.76"),
        Variant("mass-0.25", "object mass 0.25 kg (fixed)", _hw(object_mass=(0.25, 0.25)),
                source="HORA object mass 0.01-0.25 kg: its high end"),
    ]
    calibrated = getattr(reality_gap, "CALIBRATED_PRESET", None)  # the preset this experiment chose, once it exists
    if calibrated is not None:
        out.append(Variant(calibrated, "the new preset (all of its changes)", calibrated, source="reality_gap.py"))
        out.append(Variant(f"{calibrated}-twin", "the new preset, its hand model shared by the twin", calibrated,
                           twin_model=get_preset(calibrated).model, source="a twin identified on that hand"))
    return out
