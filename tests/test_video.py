"""Videos a viewer can follow: lit frames with a floor, the overlay, the frame strip and honest metrics."""
import math

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

from conftest import PALM, REST_POS, ScriptedHand, needs_rendering, rolled
from torchrl_mpc.envs import RotationEnv
from torchrl_mpc.envs.scene import HOME_QPOS
from torchrl_mpc.envs.video import frame_strip, overlay_text, record_episode, status_lines


@needs_rendering
def test_frames_are_lit_with_a_floor_and_a_view_of_the_hand():
    env = RotationEnv(gap="nominal", render_mode="rgb_array", render_size=(60, 80))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (60, 80, 3) and frame.dtype == np.uint8
    # The old view was a dark hand on a black background; a lit hand over a grey floor is far brighter.
    assert frame.mean() > 40 and frame.std() > 10
    floor = frame[-5:, :5]  # the bottom-left corner: floor, not background
    assert floor.mean() > 40 and np.ptp(floor.reshape(-1, 3).mean(0)) < 40  # grey
    assert (frame[..., 0] > frame[..., 2] + 60).mean() > 0.01  # the orange prism is in view
    named = RotationEnv(gap="nominal", render_mode="rgb_array", render_size=(60, 80), render_camera="side")
    named.reset(seed=0)
    assert named.render().mean() > 40 and not np.array_equal(named.render(), frame)
    bad = RotationEnv(gap="nominal", render_mode="rgb_array", render_camera="top")
    bad.reset(seed=0)
    with pytest.raises(ValueError, match="render_camera='top' is not a camera of the model: use None"):
        bad.render()
    for env_ in (env, named, bad):
        env_.close()


def test_render_size_is_checked():
    with pytest.raises(ValueError, match=r"render_size must be \(height, width\) in pixels"):
        RotationEnv(gap="nominal", render_size=(0, 64))


@needs_rendering
def test_a_recording_runs_past_rotations_and_writes_its_strip(tmp_path):
    env = RotationEnv(gap="nominal", render_mode="rgb_array", render_size=(48, 64), continuous=True,
                      max_episode_steps=6)
    home = env.targets_to_action(HOME_QPOS)
    metrics = record_episode(env, lambda obs, info: home, tmp_path / "ep.mp4", seed=0, max_steps=6,
                             reset_on_end=True, strip_path=tmp_path / "strip.png", strip_frames=3, strip_scale=0.5)
    env.close()
    assert metrics["steps"] == 6 and metrics["sim_time_s"] == pytest.approx(0.6)
    assert metrics["frame_size"] == [48, 64] and (tmp_path / "ep.mp4").stat().st_size > 0
    strip = np.asarray(Image.open(tmp_path / "strip.png"))
    assert strip.shape == (24, 3 * 32 + 2 * 4, 3) and strip.mean() > 40  # three half-size frames, 4 px apart
    assert metrics["strip"] == str(tmp_path / "strip.png") and metrics["rotations"] == 0 and metrics["drops"] == 0


def test_the_overlay_writes_in_its_corner_only():
    frame = np.full((120, 160, 3), 90, np.uint8)
    stamped = overlay_text(frame, status_lines(3.0, "shield", rotations=1, speed_deg_s=90.0, drops=0))
    changed = (stamped != frame).any(-1)
    assert stamped.shape == frame.shape and frame.max() == 90  # a new frame: the input is untouched
    assert changed[:20, :20].mean() > 0.9 and not changed[-30:, -30:].any()
    assert stamped[changed].min() < 50 and stamped[changed].max() > 200  # white text on a darkened box
    with pytest.raises(ValueError, match=r"needs an RGB frame of shape \(H, W, 3\)"):
        overlay_text(frame[..., 0], ["x"])


def test_the_strip_shows_evenly_spaced_frames_first_and_last_included():
    frames = [np.full((10, 20, 3), i, np.uint8) for i in range(11)]
    strip = frame_strip(frames, 3, gap=2)
    assert strip.shape == (10, 3 * 20 + 2 * 2, 3)
    assert [int(strip[0, x, 0]) for x in (0, 22, 44)] == [0, 5, 10] and strip[0, 20, 0] == 255  # white gap
    assert frame_strip(frames[:2], 6, gap=0).shape == (10, 40, 3)  # fewer frames than asked: all of them
    with pytest.raises(ValueError, match="frames of one shape"):
        frame_strip([frames[0], np.zeros((5, 5, 3), np.uint8)])


class _Filmed(gym.Wrapper):
    """A scripted rig (no physics) whose frames are a flat grey: what record_episode counts, without rendering."""

    metadata = {"render_fps": 10}

    def render(self):
        return np.full((24, 32, 3), 128, np.uint8)


def test_the_metrics_count_rotations_drops_and_resets_across_episodes(tmp_path):
    # 50 degrees a step: full rotations at steps 8 and 15; the object leaves the hand at step 16 (a drop, then a
    # reset); the second episode replays the script for 4 steps (200 degrees, no rotation).
    poses = [(REST_POS, rolled(math.radians(50.0) * k)) for k in range(30)]
    poses[16] = (PALM - np.array([0, 0, 0.01]), rolled(0.0))
    env = _Filmed(RotationEnv(hand=ScriptedHand(poses), continuous=True, max_episode_steps=100))
    names = iter(["policy", "mpc"] * 20)
    metrics = record_episode(env, lambda obs, info: np.zeros(16, np.float32), tmp_path / "ep.mp4", seed=0,
                             max_steps=20, reset_on_end=True, controller=lambda: next(names),
                             strip_path=tmp_path / "strip.png", strip_frames=4, strip_scale=1.0)
    assert {k: metrics[k] for k in ("steps", "episodes", "drops", "dropped", "success", "rotations")} == dict(
        steps=20, episodes=2, drops=1, dropped=True, success=True, rotations=2)
    assert metrics["sim_time_s"] == pytest.approx(2.0) and metrics["speed_deg_s"] == pytest.approx(720 / 2.0)
    assert metrics["psi_deg"] == pytest.approx(200.0, abs=1e-3)
    strip = np.asarray(Image.open(tmp_path / "strip.png"))
    assert strip.shape == (24, 4 * 32 + 3 * 4, 3) and (strip[:, :32] != 128).any()  # the overlay is on the frames
    # Without reset_on_end the recording ends with the episode, at the drop.
    ended = record_episode(env, lambda obs, info: np.zeros(16, np.float32), tmp_path / "one.mp4", seed=0, max_steps=20)
    assert (ended["steps"], ended["episodes"], ended["drops"], ended["rotations"]) == (16, 1, 1, 2)
    with pytest.raises(ValueError, match="needs max_steps"):
        record_episode(env, lambda obs, info: None, tmp_path / "x.mp4", reset_on_end=True)
