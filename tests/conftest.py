import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import numpy as np
import pytest

from torchrl_mpc.envs.hardware import HandInterface
from torchrl_mpc.envs.rotations import quat_from_axis_angle, quat_mul

PALM = np.array([0.045, 0.0, 0.3111])
# The object's rest orientation: local z along world -y (see torchrl_mpc/envs/scene.py).
REST_QUAT = np.array([np.sqrt(0.5), np.sqrt(0.5), 0.0, 0.0])


@functools.cache
def can_render() -> bool:
    """Whether MuJoCo can open an offscreen context here (``MUJOCO_GL``: egl by default in the tests)."""
    import mujoco

    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception:  # no EGL/OSMesa context on this machine
        return False
    return True


@pytest.fixture
def rendering():
    """Skips the test where MuJoCo cannot render (checked when a test needs it, not when tests are collected)."""
    if not can_render():
        pytest.skip("no MuJoCo rendering backend (MUJOCO_GL=egl)")


needs_rendering = pytest.mark.usefixtures("rendering")


class ScriptedHand(HandInterface):
    """A fake rig that replays scripted readings: tests task logic with known answers, no physics."""

    def __init__(self, poses, joints=None):
        self.poses = list(poses)  # [(pos, quat)] for reset and each tick
        self.joints = joints
        self.tick = 0
        self.sent = []

    def reset(self, home):
        self.tick = 0
        self.sent = []

    def send_joint_targets(self, targets):
        self.sent.append(np.array(targets))

    def wait_for_next_tick(self):
        self.tick += 1

    def read_joints(self):
        if self.joints is None:
            return np.full(16, 0.1 * self.tick)
        return np.array(self.joints[self.tick])

    def read_object_pose(self):
        pos, quat = self.poses[min(self.tick, len(self.poses) - 1)]
        return np.array(pos, dtype=float), np.array(quat, dtype=float)

    @property
    def palm_center(self):
        return PALM.copy()

    @property
    def time(self):
        return 0.1 * self.tick


def rolled(angle: float) -> np.ndarray:
    """Rest orientation rotated by ``angle`` about the object's local z (the primary axis)."""
    return quat_mul(REST_QUAT, quat_from_axis_angle(np.array([0.0, 0.0, angle])))


def yawed(angle: float) -> np.ndarray:
    """Rest orientation turned by ``angle`` about world z (a heading change)."""
    return quat_mul(quat_from_axis_angle(np.array([0.0, 0.0, angle])), REST_QUAT)


REST_POS = PALM + np.array([-0.02, 0.0, 0.0225])


@pytest.fixture
def scripted_hand():
    return ScriptedHand


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny")
    from example_runs import run

    run("run_all.py", "--scale", "tiny", "--run-dir", str(run_dir))
    return run_dir
