"""The sim-to-real interface of the PPO baseline: noise and smoothing wrappers, the sim-dr preset."""
import functools

import gymnasium as gym
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from torchrl_mpc.envs import (
    PAPER_OBS_NOISE,
    ActionEMA,
    ActionNoise,
    ObservationNoise,
    RotationEnv,
    get_preset,
    make_env,
)
from torchrl_mpc.envs.task import obs_slices


class Recorder(gym.Env):
    """A stand-in task: zero observations of the rotation layout (+2 extra entries); records actions."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(62,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, shape=(16,), dtype=np.float32)

    def __init__(self):
        self.actions = []
        self.prev_action = np.full(16, 0.25)  # the "home pose" action

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(62, dtype=np.float32), {}

    def step(self, action):
        self.actions.append(np.array(action))
        return np.zeros(62, dtype=np.float32), 0.0, False, False, {}


def test_observation_noise_has_the_sigma_of_each_field():
    env = ObservationNoise(Recorder())
    env.reset(seed=0)
    obs = np.stack([env.step(np.zeros(16))[0] for _ in range(4000)])
    std = obs.std(axis=0)
    for name, sl in obs_slices().items():
        np.testing.assert_allclose(std[sl], PAPER_OBS_NOISE[name], rtol=0.1, err_msg=name)
    assert np.all(obs[:, 60:] == 0.0)  # entries past the rotation layout (a goal) are never noised


def test_noise_is_reproducible_by_seed():
    def first(seed):
        env = ObservationNoise(Recorder())
        return env.reset(seed=seed)[0]

    np.testing.assert_array_equal(first(3), first(3))
    assert not np.array_equal(first(3), first(4))


def test_action_noise_sigma():
    inner = Recorder()
    env = ActionNoise(inner, sigma=0.02)
    env.reset(seed=0)
    for _ in range(3000):
        env.step(np.zeros(16))
    assert np.std(inner.actions) == pytest.approx(0.02, rel=0.05)


def test_action_ema_restarts_from_the_home_action_each_episode():
    inner = Recorder()
    env = ActionEMA(inner, alpha=0.5)
    env.reset(seed=0)
    env.step(np.ones(16))
    env.step(np.ones(16))
    np.testing.assert_allclose(inner.actions[0], 0.5 + 0.5 * 0.25)
    np.testing.assert_allclose(inner.actions[1], 0.5 + 0.5 * 0.625)
    env.reset()
    env.step(-np.ones(16))
    np.testing.assert_allclose(inner.actions[2], -0.5 + 0.5 * 0.25)


@pytest.mark.parametrize("make, message", [
    (lambda: ObservationNoise(Recorder(), sigmas={"yaw": 0.1}), "unknown observation fields"),
    (lambda: ObservationNoise(Recorder(), sigmas={"psi": -1.0}), "sigmas"),
    (lambda: ActionNoise(Recorder(), sigma=float("nan")), "sigma"),
    (lambda: ActionEMA(Recorder(), alpha=0.0), "alpha"),
])
def test_bad_wrapper_settings(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_sim_dr_is_the_paper_table_without_latency_or_damping_changes():
    sim, hw = get_preset("sim-dr"), get_preset("hardware-like")
    for name in ("size_scale", "object_mass", "object_friction", "fingertip_friction", "hand_friction",
                 "gain_scale", "init_y_offset"):
        assert getattr(sim, name) == getattr(hw, name), name
    assert sim.damping_scale == (1.0, 1.0) and sim.latency_probs == (1.0,)
    assert sim.object_pos_noise == sim.object_rot_noise == sim.joint_pos_noise == 0.0


def test_simulator_env_runs_at_the_twins_physics_step_with_the_wrappers():
    task = RotationEnv(gap="sim-dr", physics_timestep=0.005)
    assert task.hand.timestep == 0.005 and task.hand.n_substeps == 20
    env = make_env("rotation", gap="sim-dr", physics_timestep=0.005, seed=0, num_envs=2,
                   wrappers=[ObservationNoise, ActionNoise, functools.partial(ActionEMA, alpha=0.5)])
    check_env_specs(env)
    td = env.rollout(3)
    assert td["observation"].shape == (2, 3, 60)
