"""The simulated Allegro world: plant with a reality gap, digital twin, tasks and the TorchRL factory.

Registered gymnasium ids: ``torchrl_mpc/AllegroRotation-v0`` and ``torchrl_mpc/AllegroReorientation-v0``.
"""
import gymnasium as gym

from torchrl_mpc.envs.factory import TASKS, info_spec, make_env, make_gym_env
from torchrl_mpc.envs.hardware import CONTROL_DT, HandInterface, MujocoPlant
from torchrl_mpc.envs.identification import identify
from torchrl_mpc.envs.measured_state import (
    MEASURED_STATE_DIM,
    MEASURED_STATE_KEY,
    MEASURED_STATE_LAYOUT,
    pack_measured_state,
    unpack_measured_state,
)
from torchrl_mpc.envs.plant_tag import PLANT_ID_KEY, PlantTag
from torchrl_mpc.envs.objects import OBJECTS, ObjectSpec, get_object
from torchrl_mpc.envs.recording import HandRecorder, HandRecording
from torchrl_mpc.envs.reality_gap import CALIBRATED_PRESET, PRESETS, GapSample, RealityGap, get_preset
from torchrl_mpc.envs.reorientation import ReorientationEnv
from torchrl_mpc.envs.rotation import RotationEnv
from torchrl_mpc.envs.scene import HandModel
from torchrl_mpc.envs.twin import DigitalTwin
from torchrl_mpc.envs.video import write_video
from torchrl_mpc.envs.wrappers import PAPER_OBS_NOISE, ActionEMA, ActionNoise, ObservationNoise

ROTATION_ID = "torchrl_mpc/AllegroRotation-v0"
REORIENTATION_ID = "torchrl_mpc/AllegroReorientation-v0"

for _id, _entry in ((ROTATION_ID, "torchrl_mpc.envs.rotation:RotationEnv"),
                    (REORIENTATION_ID, "torchrl_mpc.envs.reorientation:ReorientationEnv")):
    if _id not in gym.registry:
        # The tasks truncate themselves (90 s / 10 s), so no TimeLimit wrapper is added.
        gym.register(id=_id, entry_point=_entry)

__all__ = [
    "ActionEMA",
    "ActionNoise",
    "CALIBRATED_PRESET",
    "CONTROL_DT",
    "DigitalTwin",
    "GapSample",
    "get_object",
    "get_preset",
    "HandInterface",
    "HandModel",
    "HandRecorder",
    "HandRecording",
    "identify",
    "info_spec",
    "make_env",
    "make_gym_env",
    "MEASURED_STATE_DIM",
    "MEASURED_STATE_KEY",
    "MEASURED_STATE_LAYOUT",
    "MujocoPlant",
    "OBJECTS",
    "ObjectSpec",
    "ObservationNoise",
    "pack_measured_state",
    "PAPER_OBS_NOISE",
    "PLANT_ID_KEY",
    "PlantTag",
    "PRESETS",
    "RealityGap",
    "REORIENTATION_ID",
    "ReorientationEnv",
    "ROTATION_ID",
    "RotationEnv",
    "TASKS",
    "unpack_measured_state",
    "write_video",
]
