"""Task logic with a scripted rig: rewards, psi unwrapping, success, drops, observation layout, goals."""
import math

import numpy as np
import pytest

from conftest import PALM, REST_POS, ScriptedHand, rolled, yawed
from torchrl_mpc.envs import ReorientationEnv, RotationEnv
from torchrl_mpc.envs.scene import joint_limits
from torchrl_mpc.envs.task import obs_slices

HOLD = np.zeros(16)


def rotation_env(angles, positions=None, **kwargs):
    positions = positions or [REST_POS] * len(angles)
    return RotationEnv(hand=ScriptedHand(list(zip(positions, map(rolled, angles)))), **kwargs)


@pytest.mark.parametrize("step_deg", [10.0, 35.0, -20.0])
def test_reward_is_progress_minus_time_penalty(step_deg):
    angles = [math.radians(step_deg) * k for k in range(4)]
    env = rotation_env(angles)
    env.reset()
    for _ in range(3):
        _, reward, terminated, truncated, info = env.step(HOLD)
        assert reward == pytest.approx(20 * math.radians(step_deg) - 0.3, abs=1e-6)
        assert not terminated and not truncated
    assert float(info["psi"]) == pytest.approx(3 * math.radians(step_deg), abs=1e-5)


@pytest.mark.parametrize("step_deg, paid_deg", [(3.0, 3.0), (35.0, 6.0), (-20.0, -20.0)])
def test_reward_speed_cap_pays_no_rotation_beyond_it(step_deg, paid_deg):
    # cap 60 deg/s = 6 deg per 0.1 s step; slower or backward rotation is paid as without the cap
    env = rotation_env([math.radians(step_deg) * k for k in range(3)], reward_speed_cap_deg_s=60.0)
    env.reset()
    _, reward, *_ = env.step(HOLD)
    assert reward == pytest.approx(20 * math.radians(paid_deg) - 0.3, abs=1e-6)


@pytest.mark.parametrize("cap", [0.0, -5.0])
def test_reward_speed_cap_must_be_positive(cap):
    with pytest.raises(ValueError, match="reward_speed_cap_deg_s must be a positive speed"):
        rotation_env([0.0], reward_speed_cap_deg_s=cap)


def test_psi_unwraps_across_pi():
    # 40 steps of 9 deg: the raw twist angle wraps at +-pi twice, psi must not.
    angles = [math.radians(9.0) * k for k in range(41)]
    env = rotation_env(angles, continuous=True)
    env.reset()
    psis = []
    for _ in range(39):
        psis.append(float(env.step(HOLD)[4]["psi"]))
    np.testing.assert_allclose(np.diff(psis), math.radians(9.0), atol=1e-5)
    assert psis[-1] == pytest.approx(math.radians(351.0), abs=1e-4)


def test_negative_direction_counts_the_other_way():
    env = rotation_env([0.0, -0.3], direction=-1)
    env.reset()
    _, reward, *_ , info = env.step(HOLD)
    assert float(info["psi"]) == pytest.approx(0.3, abs=1e-6)
    assert reward == pytest.approx(20 * 0.3 - 0.3, abs=1e-5)


def test_success_after_full_rotation_terminates_with_bonus():
    step = 2 * math.pi / 20 + 1e-4
    env = rotation_env([step * k for k in range(25)])
    env.reset()
    rewards, done_at = [], None
    for k in range(22):
        _, reward, terminated, _, info = env.step(HOLD)
        rewards.append(reward)
        if terminated:
            done_at = k
            break
    assert done_at == 19  # psi crosses 2*pi on the 20th step
    assert bool(info["success"]) and int(info["rotations"]) == 1
    assert rewards[-1] == pytest.approx(20 * step - 0.3 + 200, abs=1e-4)
    assert all(r < 100 for r in rewards[:-1])


def test_continuous_mode_counts_rotations_and_keeps_running():
    step = 2 * math.pi / 10 + 1e-4
    env = rotation_env([step * k for k in range(32)], continuous=True)
    env.reset()
    bonuses = 0
    for _ in range(31):
        _, reward, terminated, truncated, info = env.step(HOLD)
        assert not terminated and not truncated
        bonuses += reward > 100
    assert int(info["rotations"]) == 3 and bonuses == 3


def test_continuous_mode_measures_psi_from_the_last_rotation():
    # psi (observation entries 23, 24) restarts after each full rotation, the reward does not jump.
    step = 2 * math.pi / 10 + 1e-3
    env = rotation_env([step * k for k in range(25)], continuous=True)
    env.reset()
    outcomes = [env.step(HOLD) for _ in range(24)]
    psi = np.array([o[0][23] for o in outcomes])
    assert psi.max() < 2 * math.pi and psi.min() >= 0.0
    np.testing.assert_allclose(psi[9:11], [step * 10 - 2 * math.pi, step * 11 - 2 * math.pi], atol=1e-4)
    rewards = np.array([o[1] for o in outcomes])
    np.testing.assert_allclose(rewards[[9, 19]], 20 * step - 0.3 + 200, atol=1e-3)
    np.testing.assert_allclose(np.delete(rewards, [9, 19]), 20 * step - 0.3, atol=1e-3)


def test_drop_below_palm_terminates_with_penalty_and_is_counted():
    fallen = PALM + np.array([0.0, 0.0, -0.005])
    env = rotation_env([0.0, 0.1, 0.2], positions=[REST_POS, REST_POS, fallen])
    env.reset()
    _, reward, terminated, _, info = env.step(HOLD)
    assert not terminated and not bool(info["dropped"])
    _, reward, terminated, truncated, info = env.step(HOLD)
    assert terminated and not truncated and bool(info["dropped"])
    assert reward == -50.0
    assert int(info["drops"]) == 1 and env.drops == 1
    env.reset()  # drops are cumulative over episodes, like manual resets on a rig
    assert env.drops == 1


def test_drop_when_object_leaves_the_hand_sideways():
    away = PALM + np.array([0.0, 0.11, 0.02])
    env = rotation_env([0.0, 0.0], positions=[REST_POS, away])
    env.reset()
    _, reward, terminated, *_ = env.step(HOLD)
    assert terminated and reward == -50.0


def test_truncation_at_horizon():
    env = rotation_env([0.0] * 10, max_episode_steps=5)
    env.reset()
    flags = [env.step(HOLD)[2:4] for _ in range(5)]
    assert flags[-1] == (False, True)
    assert all(f == (False, False) for f in flags[:-1])


def test_observation_layout():
    angles = [0.0, 0.2]
    pos1 = REST_POS + np.array([0.01, 0.0, 0.0])
    env = rotation_env(angles, positions=[REST_POS, pos1])
    obs0, _ = env.reset()
    action = np.linspace(-0.5, 0.5, 16)
    obs, *_, info = env.step(action)
    s = obs_slices()
    assert obs.shape == (60,) and sum(v.stop - v.start for v in s.values()) == 60
    np.testing.assert_allclose(obs[s["joint_pos"]], np.full(16, 0.1), atol=1e-6)
    np.testing.assert_allclose(obs[s["object_pos_rel_palm"]], pos1 - PALM, atol=1e-6)
    np.testing.assert_allclose(obs[s["object_quat"]], rolled(0.2), atol=1e-6)
    assert obs[s["psi"]][0] == pytest.approx(0.2, abs=1e-6)
    assert obs[s["psi_prev"]][0] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(obs[s["joint_vel"]], np.full(16, 1.0), atol=1e-5)  # 0.1 rad in 0.1 s
    np.testing.assert_allclose(obs[s["object_linvel"]], [0.1, 0.0, 0.0], atol=1e-5)
    np.testing.assert_allclose(obs[s["prev_action"]], action, atol=1e-6)
    np.testing.assert_allclose(obs0[s["joint_vel"]], 0.0)


def test_measured_state_fields_match_readings():
    from torchrl_mpc.envs import unpack_measured_state

    env = rotation_env([0.0, 0.3])
    env.reset()
    action = np.zeros(16)
    *_, info = env.step(action)
    fields = unpack_measured_state(info["measured_state"])
    assert fields["time"][0] == pytest.approx(0.1)
    np.testing.assert_allclose(fields["object_quat"], rolled(0.3), atol=1e-6)
    np.testing.assert_allclose(fields["last_command"], env.action_to_targets(action), atol=1e-5)
    # Rolling 0.3 rad about local z, which points along world -y at rest: omega = -3 rad/s along world y.
    np.testing.assert_allclose(fields["object_angvel"], [0.0, -3.0, 0.0], atol=1e-4)


def test_out_of_range_actions_are_clipped_to_joint_limits():
    env = rotation_env([0.0, 0.0])
    env.reset()
    env.step(np.full(16, 5.0))
    np.testing.assert_allclose(env.hand.sent[-1], joint_limits()[1])
    np.testing.assert_allclose(env.targets_to_action(env.action_to_targets(np.linspace(-1, 1, 16))), np.linspace(-1, 1, 16))


@pytest.mark.parametrize("bad", [np.zeros(15), np.zeros((2, 16)), np.full(16, np.nan), np.r_[np.zeros(15), np.inf]])
def test_bad_actions_raise(bad):
    env = rotation_env([0.0, 0.0])
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def reorientation_env(headings, **kwargs):
    hand = ScriptedHand([(REST_POS, yawed(h)) for h in headings])
    return ReorientationEnv(hand=hand, **kwargs)


def test_reorientation_goal_range_and_observation():
    env = reorientation_env([0.0])
    goals = []
    for seed in range(300):
        obs, info = env.reset(seed=seed)
        goals.append(float(info["goal"]))
        assert obs.shape == (61,) and obs[-1] == pytest.approx(goals[-1])
    goals = np.degrees(goals)
    assert goals.min() >= -20 and goals.max() <= 20
    # Uniform on [-20, 20]: sd 11.5 deg, so the mean of 300 draws is within 2.7 deg (4 sigma).
    assert goals.min() < -18 and goals.max() > 18 and abs(goals.mean()) < 2.7


def test_reorientation_reward_and_hold_success():
    env = reorientation_env([0.0] * 40)
    seed = 0
    while abs(env.reset(seed=seed)[1]["goal"]) < np.radians(12):  # half-way must be outside 5 deg
        seed += 1
    goal = env.goal
    headings = [0.0, goal / 2] + [goal + math.radians(1)] * 10
    env.hand.poses = [(REST_POS, yawed(h)) for h in headings]
    _, reward, terminated, _, info = env.step(HOLD)
    assert reward == pytest.approx(20 * abs(goal) / 2 - 0.3, abs=1e-5)
    assert float(info["heading_error"]) == pytest.approx(-goal / 2, abs=1e-5)
    outcomes = [env.step(HOLD) for _ in range(5)]
    # Within 5 deg from the 2nd step on: success on the 5th consecutive step (0.5 s), with the bonus.
    assert [o[2] for o in outcomes] == [False, False, False, False, True]
    assert outcomes[-1][1] == pytest.approx(-0.3 + 200, abs=1e-5)
    assert bool(outcomes[-1][4]["success"])


def test_reorientation_times_out_after_10_s():
    env = reorientation_env([0.0] * 200, goal_range_deg=20.0)
    env.reset(seed=1)
    env.goal = math.radians(15)  # unreachable with a static object
    flags = [env.step(HOLD)[2:4] for _ in range(100)]
    assert flags[-1] == (False, True) and not any(any(f) for f in flags[:-1])


def test_no_step_after_the_episode_ended_until_reset():
    env = rotation_env([0.0] * 10, max_episode_steps=2)
    with pytest.raises(RuntimeError, match="no episode has started"):
        env.step(HOLD)
    env.reset()
    assert env.step(HOLD)[2:4] == (False, False) and env.step(HOLD)[2:4] == (False, True)
    with pytest.raises(RuntimeError, match="truncated at max_episode_steps=2; call reset"):
        env.step(HOLD)
    env.reset()
    assert env.step(HOLD)[2:4] == (False, False)  # a reset starts the next episode as usual
    fallen = PALM + np.array([0.0, 0.0, -0.005])
    env = rotation_env([0.0, 0.1, 0.2], positions=[REST_POS, fallen, REST_POS])
    env.reset()
    assert env.step(HOLD)[2]  # terminated by the drop
    with pytest.raises(RuntimeError, match="dropped at step 1"):
        env.step(HOLD)


def test_a_closed_env_takes_no_step_and_no_reset():
    env = rotation_env([0.0] * 4)
    env.reset()
    env.step(HOLD)
    env.close()
    with pytest.raises(RuntimeError, match=r"RotationEnv.step\(\) after close\(\)"):
        env.step(HOLD)
    with pytest.raises(RuntimeError, match=r"RotationEnv.reset\(\) after close\(\)"):
        env.reset()
