"""The MuJoCo plant, its reality gap and the twin: ranges, determinism, latency, round trips, errors."""
import dataclasses

import gymnasium as gym
import mujoco
import numpy as np
import pytest

from torchrl_mpc.envs import (
    OBJECTS,
    PRESETS,
    REORIENTATION_ID,
    ROTATION_ID,
    DigitalTwin,
    MujocoPlant,
    RealityGap,
    ReorientationEnv,
    RotationEnv,
    get_preset,
    make_gym_env,
)
from conftest import needs_rendering
from torchrl_mpc.envs.scene import HAND_XML, HOME_QPOS, HandModel

HW = get_preset("hardware-like")


def test_gap_samples_stay_in_their_ranges():
    rng = np.random.default_rng(0)
    samples = [HW.sample(rng) for _ in range(500)]
    for name in ("size_scale", "object_friction", "fingertip_friction", "hand_friction", "gain_scale",
                 "damping_scale", "init_y_offset"):
        lo, hi = getattr(HW, name)
        values = np.array([getattr(s, name) for s in samples])
        assert values.min() >= lo and values.max() <= hi
        assert values.max() - values.min() > 0.8 * (hi - lo)  # the range is actually explored
    masses = np.array([s.object_mass / s.size_scale**3 for s in samples])  # mass before the volume rescale
    assert masses.min() >= 0.15 and masses.max() <= 0.20
    latencies = np.array([s.latency_steps for s in samples])
    assert set(latencies) == {0, 1} and 0.4 < latencies.mean() < 0.6


def test_nominal_preset_has_no_gap():
    sample = get_preset("nominal").sample(np.random.default_rng(0))
    assert sample.latency_steps == 0 and sample.object_pos_noise == 0 and sample.joint_pos_noise == 0
    assert sample.object_mass == pytest.approx(0.175) and sample.gain_scale == 1.0


def test_the_stress_preset_is_harsher_than_hardware_like_on_every_axis_it_changes():
    # Off-calibration checks (issue 29) need a plant no less hard anywhere: slipperier, heavier, later, noisier.
    stress = get_preset("stress")
    assert stress.object_friction[1] < HW.object_friction[1] and stress.fingertip_friction[1] < HW.fingertip_friction[1]
    assert stress.object_mass[0] > HW.object_mass[0]
    lat = lambda g: sum(i * p for i, p in enumerate(g.latency_probs))  # noqa: E731 - mean latency in steps
    assert lat(stress) > lat(HW) and len(stress.latency_probs) > len(HW.latency_probs)
    for name in ("object_pos_noise", "object_rot_noise", "joint_pos_noise"):
        assert getattr(stress, name) > getattr(HW, name)
    sample = stress.sample(np.random.default_rng(0))
    assert sample.latency_steps in (0, 1, 2) and 0.2 <= sample.object_friction <= 0.35


def test_plant_applies_the_sample_to_its_model():
    plant = MujocoPlant("hex45", "hardware-like", seed=3)
    plant.reset(HOME_QPOS)
    s, m = plant.sample, plant.model
    nominal = DigitalTwin("hex45", timestep=0.002).model
    body = m.body("object").id
    assert m.body_mass[body] == pytest.approx(s.object_mass)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], nominal.actuator_gainprm[:, 0] * s.gain_scale)
    np.testing.assert_allclose(m.actuator_biasprm[:, 1], nominal.actuator_biasprm[:, 1] * s.gain_scale)
    dofs = plant.index.joint_dof
    np.testing.assert_allclose(m.dof_damping[dofs], nominal.dof_damping[dofs] * s.damping_scale)
    assert m.geom_friction[m.geom("object").id, 0] == pytest.approx(s.object_friction)
    assert m.geom_friction[m.geom("ff_tip").id, 0] == pytest.approx(s.fingertip_friction)
    assert m.geom_friction[m.geom("palm").id, 0] == pytest.approx(s.hand_friction)


@pytest.mark.parametrize("kwargs, match", [
    (dict(object_mass=(0.2, 0.1)), "object_mass"),
    (dict(object_mass=(-1.0, 0.1)), "object_mass"),
    (dict(gain_scale=(0.0, 1.0)), "gain_scale"),
    (dict(object_friction=(0.1,)), "object_friction"),
    (dict(latency_probs=(0.5, 0.6)), "latency_probs"),
    (dict(latency_probs=(0.2, 0.2, 0.2, 0.2, 0.2)), "latency_probs"),
    (dict(joint_pos_noise=-0.1), "joint_pos_noise"),
])
def test_out_of_range_gap_parameters_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RealityGap(**kwargs)


@pytest.mark.parametrize("factory, match", [
    (lambda: MujocoPlant("cube"), "valid objects"),
    (lambda: MujocoPlant("hex45", gap="realistic"), "valid presets"),
    (lambda: make_gym_env("juggling"), "valid tasks"),
    (lambda: MujocoPlant("hex45", timestep=0.003), "divide"),
    (lambda: RotationEnv(direction=0), "direction"),
    (lambda: RotationEnv(render_mode="human"), "render_mode"),
])
def test_bad_names_and_settings_raise_with_the_valid_choices(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()


def rollout(env, seed, steps=15):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(123)
    out = [obs]
    for _ in range(steps):
        out.append(env.step(rng.uniform(-0.3, 0.3, size=16))[0])
    return np.stack(out)


def test_seeded_determinism():
    a = rollout(RotationEnv(), seed=7)
    b = rollout(RotationEnv(), seed=7)
    c = rollout(RotationEnv(), seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_latency_delays_commands_by_one_tick():
    gap = dataclasses.replace(get_preset("nominal"), latency_probs=(0.0, 1.0))
    plant = MujocoPlant("hex45", gap, seed=0)
    plant.reset(HOME_QPOS)
    first, second = HOME_QPOS + 0.1, HOME_QPOS + 0.2
    plant.send_joint_targets(first)
    plant.wait_for_next_tick()
    np.testing.assert_allclose(plant.data.ctrl, HOME_QPOS)  # still tracking the previous command
    plant.send_joint_targets(second)
    plant.wait_for_next_tick()
    np.testing.assert_allclose(plant.data.ctrl, first)
    no_delay = MujocoPlant("hex45", "nominal", seed=0)
    no_delay.reset(HOME_QPOS)
    no_delay.send_joint_targets(first)
    no_delay.wait_for_next_tick()
    np.testing.assert_allclose(no_delay.data.ctrl, first)


def test_sensor_noise_on_readings_only():
    plant = MujocoPlant("hex45", "hardware-like", seed=0)
    plant.reset(HOME_QPOS)
    true_q = plant.data.qpos[plant.index.joint_qpos].copy()
    readings = np.stack([plant.read_joints() for _ in range(400)])
    assert readings.std(axis=0).mean() == pytest.approx(plant.sample.joint_pos_noise, rel=0.15)
    np.testing.assert_allclose(readings.mean(axis=0), true_q, atol=3e-3)
    np.testing.assert_array_equal(plant.data.qpos[plant.index.joint_qpos], true_q)


def test_object_rests_in_the_hand_after_reset():
    for name in OBJECTS:
        env = RotationEnv(obj=name, gap="hardware-like")
        env.reset(seed=0)
        a, v = env.hand.index.object_qpos, env.hand.index.object_dof
        start = env.hand.data.qpos[a:a + 3].copy()
        for _ in range(20):
            *_, terminated, truncated, info = env.step(env.targets_to_action(HOME_QPOS))
            assert not terminated, name
        # Hidden state (test only): the object has settled and stays put while the hand holds still.
        assert np.linalg.norm(env.hand.data.qvel[v:v + 6]) < 0.01, name
        assert np.linalg.norm(env.hand.data.qpos[a:a + 3] - start) < 0.003, name


def test_twin_round_trip_from_the_plant_measurement():
    env = RotationEnv(gap="nominal")
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(env.targets_to_action(HOME_QPOS) + 0.05)
    measured = info["measured_state"].astype(np.float64)
    twin = DigitalTwin("hex45", timestep=0.005)
    data = twin.make_data()
    twin.set_state(data, measured)
    np.testing.assert_allclose(twin.measure(data), measured, atol=1e-6)
    # With no sensor noise the twin's pose equals the plant's hidden one.
    plant = env.hand
    idx = plant.index
    np.testing.assert_allclose(data.qpos[twin.index.joint_qpos], plant.data.qpos[idx.joint_qpos], atol=1e-6)
    a = idx.object_qpos
    np.testing.assert_allclose(data.qpos[twin.index.object_qpos:][:7], plant.data.qpos[a:a + 7], atol=1e-6)


def test_twin_rejects_states_that_do_not_fit():
    twin = DigitalTwin("hex45")
    data = twin.make_data()
    with pytest.raises(ValueError, match="62 values"):
        twin.set_state(data, np.zeros(60))
    bad = twin.measure(data)
    bad[36:40] = 0.0  # object quaternion of norm 0
    with pytest.raises(ValueError, match="quaternion"):
        twin.set_state(data, bad)
    bad = twin.measure(data)
    bad[5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        twin.set_state(data, bad)


def test_twin_timestep_and_object_are_parameters():
    twin = DigitalTwin("cylinder55", timestep=0.005)
    assert twin.model.opt.timestep == 0.005
    assert twin.model.geom_type[twin.index.object_geom] == mujoco.mjtGeom.mjGEOM_MESH
    assert twin.model.mesh_vertnum[twin.model.geom_dataid[twin.index.object_geom]] == 64  # 32 facets


def test_sim_state_is_the_full_physics_state():
    plant = MujocoPlant("hex45", "nominal", seed=0)
    plant.reset(HOME_QPOS)
    size = mujoco.mj_stateSize(plant.model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    assert plant.sim_state().shape == (size,)


@pytest.mark.parametrize("env_id", [ROTATION_ID, REORIENTATION_ID])
def test_gymnasium_check_env_passes(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, gap="nominal")
    with pytest.warns(UserWarning, match="infinity"):  # unbounded velocities are expected
        check_env(env.unwrapped, skip_render_check=True)


@needs_rendering
def test_render_rgb_array_and_video(tmp_path):
    from torchrl_mpc.envs.video import record_episode

    env = ReorientationEnv(gap="nominal", render_mode="rgb_array", render_size=(48, 64), max_episode_steps=4)
    frame = (env.reset(seed=0), env.render())[1]
    # lit, over a floor: a black frame (the old view was a dark hand on a black background) fails
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.mean() > 40 and frame.std() > 10
    home = env.targets_to_action(HOME_QPOS)
    metrics = record_episode(env, lambda obs, info: home, tmp_path / "ep.mp4", seed=0)
    assert metrics["steps"] == 4 and metrics["episodes"] == 1 and (tmp_path / "ep.mp4").stat().st_size > 0
    assert "rotations" not in metrics and metrics["strip"] is None  # the reorientation task counts no rotations
    env.close()


def test_a_copy_of_the_plant_replays_it_exactly():
    # scripts/fallback_oracle.py replays drops from copies of the plant: its state, latency queue and noise
    # generators must all travel with the copy
    import copy

    env = RotationEnv(obj="hex45", gap="hardware-like", continuous=True, max_episode_steps=100)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.uniform(-1, 1, 16).astype(np.float32))
    twin = copy.deepcopy(env)
    for _ in range(20):
        action = rng.uniform(-1, 1, 16).astype(np.float32)
        (a, *_), (b, *_) = env.step(action), twin.step(action)
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(env.step(np.ones(16, np.float32))[0], twin.step(-np.ones(16, np.float32))[0])


def _hand_model_of(model: mujoco.MjModel, index) -> dict:
    dofs = index.joint_dof
    return dict(cone=int(model.opt.cone), impratio=float(model.opt.impratio),
                armature=model.dof_armature[dofs].copy(), frictionloss=model.dof_frictionloss[dofs].copy(),
                forcerange=model.actuator_forcerange.copy(), forcelimited=model.actuator_forcelimited.copy())


def test_hardware_v2_applies_its_hand_model_to_the_plant():
    from torchrl_mpc.envs.reality_gap import CALIBRATED_PRESET, V4_TORQUE_LIMITS

    assert CALIBRATED_PRESET == "hardware-v2" and "hardware-v2" in PRESETS
    gap = get_preset("hardware-v2")
    plant = MujocoPlant("hex45", "hardware-v2", seed=3)
    plant.reset(HOME_QPOS)
    got = _hand_model_of(plant.model, plant.index)
    assert got["cone"] == int(mujoco.mjtCone.mjCONE_ELLIPTIC) and got["impratio"] == pytest.approx(gap.model.impratio)
    np.testing.assert_allclose(got["armature"], gap.model.armature)
    np.testing.assert_allclose(got["frictionloss"], gap.model.frictionloss)
    # actuators are declared in JOINT_NAMES order: one cap per joint, the V4 driver's
    np.testing.assert_allclose(got["forcerange"][:, 1], V4_TORQUE_LIMITS)
    np.testing.assert_allclose(got["forcerange"][:, 0], -np.asarray(V4_TORQUE_LIMITS))
    assert got["forcelimited"].all()
    # its per-episode draws are hardware-like's: the same seed draws the same sample
    hw = MujocoPlant("hex45", "hardware-like", seed=3)
    hw.reset(HOME_QPOS)
    assert plant.sample == hw.sample


def test_hardware_like_and_the_twin_keep_the_mjcf_hand_model():
    # a new preset must not move the plants earlier results were measured on, nor the MPC's twin
    assert HW.model == get_preset("nominal").model == get_preset("sim-dr").model
    mjcf = mujoco.MjModel.from_xml_path(str(HAND_XML))
    expected = dict(cone=int(mjcf.opt.cone), impratio=float(mjcf.opt.impratio), armature=mjcf.dof_armature[:16],
                    frictionloss=mjcf.dof_frictionloss[:16], forcerange=mjcf.actuator_forcerange)
    assert expected["cone"] == int(mujoco.mjtCone.mjCONE_PYRAMIDAL) and expected["impratio"] == 1.0
    np.testing.assert_allclose(expected["forcerange"], np.tile([-0.7, 0.7], (16, 1)))
    plant = MujocoPlant("hex45", "hardware-like", seed=3)
    plant.reset(HOME_QPOS)
    twin = DigitalTwin("hex45")
    for model, index in ((plant.model, plant.index), (twin.model, twin.index)):
        got = _hand_model_of(model, index)
        assert got["cone"] == expected["cone"] and got["impratio"] == expected["impratio"]
        for key in ("armature", "frictionloss", "forcerange"):
            np.testing.assert_allclose(got[key], expected[key])


def test_a_twin_can_share_a_hand_model():
    twin = DigitalTwin("hex45", hand_model=HandModel(armature=0.002, torque_limits=(0.3, 0.5, 0.4, 0.2)))
    got = _hand_model_of(twin.model, twin.index)
    np.testing.assert_allclose(got["armature"], 0.002)
    np.testing.assert_allclose(got["forcerange"][:, 1], [0.3, 0.5, 0.4, 0.2] * 4)  # 4 caps: every finger alike
    assert got["cone"] == int(mujoco.mjtCone.mjCONE_PYRAMIDAL)  # unset fields keep the MJCF's


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cone="soft"), "cone"),
        (dict(impratio=0.5), "impratio"),
        (dict(armature=-0.001), "armature"),
        (dict(frictionloss=2.0), "frictionloss"),
        (dict(torque_limits=(0.3, 0.5)), "torque_limits"),
        (dict(torque_limits=(0.3, 0.5, 0.4, -0.2)), "torque_limits"),
    ],
)
def test_bad_hand_model_settings_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HandModel(**kwargs)
    with pytest.raises(ValueError, match="HandModel"):
        RealityGap(model=dict(armature=0.001))


def test_check_env_specs_passes_on_hardware_v2():
    from torchrl.envs.utils import check_env_specs

    from torchrl_mpc.envs import make_env

    env = make_env("rotation", gap="hardware-v2", seed=0)
    check_env_specs(env)
    td = env.rollout(5)
    assert td["next", "observation"].shape == (5, 60) and not td["next", "dropped"].any()
    env.close()


def test_torchrl_rollouts_and_collectors_reset_the_task_after_each_episode():
    # The task refuses a step after truncation without a reset; TorchRL's own flow resets after done.
    from torchrl.collectors import Collector

    from torchrl_mpc.envs import make_env

    env = make_env("rotation", gap="nominal", seed=0, max_episode_steps=3)
    td = env.rollout(9, break_when_any_done=False)
    assert td["next", "truncated"].squeeze(-1).tolist() == [False, False, True] * 3
    assert td["is_init"].squeeze(-1).tolist() == [True, False, False] * 3
    collector = Collector(make_env("rotation", gap="nominal", seed=0, max_episode_steps=3), policy=None,
                                  frames_per_batch=7, total_frames=14)
    batches = list(collector)
    collector.shutdown()
    assert sum(int(b["next", "done"].sum()) for b in batches) == 4
    with pytest.raises(RuntimeError, match="truncated at max_episode_steps=3"):
        env.base_env._env.step(np.zeros(16, np.float32))  # the bare task after the rollout's last truncation


def test_a_plant_whose_physics_diverges_ends_the_episode_as_a_drop_instead_of_handing_the_object_back():
    # MuJoCo resets a diverged MjData to the model's defaults on its own (the object back in place, all finite): the
    # plant must not run on as if nothing happened. A blow-up is forced by a velocity past MuJoCo's bound.
    from torchrl_mpc.envs import make_env

    plant = MujocoPlant("hex45", "nominal", seed=0)
    env = make_env("rotation", gap="nominal", seed=0, hand=plant)
    td = env.reset()
    assert not plant.object_lost
    plant.data.qvel[plant.index.object_dof : plant.index.object_dof + 3] = 1e12  # past mjMAXVAL: MuJoCo resets the state
    td.set("action", env.action_spec.zero())
    with pytest.warns(RuntimeWarning, match="physics diverged"):
        out = env.step(td)["next"]
    assert np.isfinite(plant.data.qpos).all()  # MuJoCo's reset: nothing but the counter tells
    assert plant.object_lost and plant.divergences == 1
    assert bool(out["dropped"]) and bool(out["done"])
    env.reset()
    assert not plant.object_lost and plant.divergences == 1  # the next episode starts clean; the count stays
