"""The MPC: CEM and twin rollouts on a tiny point-mass model, and the hand MPC as a TorchRL policy."""
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_mpc.envs import DigitalTwin, MEASURED_STATE_DIM, make_env
from torchrl_mpc.envs.rotations import quat_from_axis_angle, quat_mul, twist_angle, axis_heading
from torchrl_mpc.modules import (CEM, GaitPrimitives, GraspCost, HeadingCost, MPCPolicy, Prediction, RotationCost,
                                 TwinRollout, heading,
                                 make_allegro_mpc, rotation_progress)

POINT_MASS = """
<mujoco>
  <option timestep="0.01"/>
  <worldbody>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom type="sphere" size="0.05" mass="1"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="1" ctrlrange="-1 1"/>
    <motor joint="y" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
GOAL = np.array([0.2, -0.15])  # reachable within 1 s at |u| <= 1 N


@pytest.fixture(scope="module")
def point_mass():
    model = mujoco.MjModel.from_xml_string(POINT_MASS)
    roll = TwinRollout(model, control_dt=0.1, nthread=2)
    yield model, roll
    roll.close()


def point_mass_cost(model, roll, horizon=10):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    state0 = roll.get_state(data)
    lay = roll.layout

    def cost(thetas):
        states, diverged = roll.rollout(state0, thetas.reshape(len(thetas), horizon, 2))
        pos = states[:, -1, lay.qpos:lay.qpos + 2]
        return np.where(diverged, np.inf, np.linalg.norm(pos - GOAL, axis=1))

    return cost


def test_state_layout_matches_mj_get_state(point_mass):
    model, roll = point_mass
    data = mujoco.MjData(model)
    data.qpos[:] = [0.1, 0.2]
    data.qvel[:] = [0.3, 0.4]
    data.time = 1.5
    state = roll.get_state(data)
    lay = roll.layout
    assert state[lay.time] == 1.5
    np.testing.assert_array_equal(state[lay.qpos:lay.qpos + 2], [0.1, 0.2])
    np.testing.assert_array_equal(state[lay.qvel:lay.qvel + 2], [0.3, 0.4])


def test_rollout_holds_controls_and_returns_control_boundaries(point_mass):
    model, roll = point_mass
    data = mujoco.MjData(model)
    state0 = roll.get_state(data)
    controls = np.zeros((2, 3, 2))
    controls[1, :, 0] = 1.0
    states, diverged = roll.rollout(state0, controls)
    assert states.shape == (2, 3, roll.layout.size) and not diverged.any()
    np.testing.assert_allclose(states[:, :, roll.layout.time], [[0.1, 0.2, 0.3]] * 2, atol=1e-9)
    assert states[1, -1, roll.layout.qpos] > 0.03 and states[0, -1, roll.layout.qpos] == 0.0


def test_diverged_rollouts_are_flagged(point_mass):
    model, roll = point_mass
    data = mujoco.MjData(model)
    state0 = roll.get_state(data)
    state0[roll.layout.qvel] = 1e12  # MuJoCo's divergence check stops this rollout
    states, diverged = roll.rollout(state0, np.zeros((1, 3, 2)))
    assert diverged.all()


def test_cem_beats_random_sampling_at_equal_budget(point_mass):
    model, roll = point_mass
    cost = point_mass_cost(model, roll)
    low, high = np.full(20, -1.0), np.full(20, 1.0)
    cem = CEM(low, high, num_samples=32, num_elites=4, iterations=6, std_init=0.5, std_min=0.02, seed=0)
    _, cem_cost, _ = cem.optimize(cost, np.zeros(20))
    rng = np.random.default_rng(0)
    random_best = cost(rng.uniform(low, high, size=(32 * 6, 20))).min()
    assert cem_cost < 0.5 * random_best


def test_cem_keeps_the_warm_start_and_rejects_non_finite_costs():
    cem = CEM(np.full(3, -1.0), np.full(3, 1.0), num_samples=8, num_elites=2, iterations=1, seed=0)
    mean = np.array([0.2, -0.1, 0.3])
    candidates = cem.sample(mean, cem.std_init)
    np.testing.assert_array_equal(candidates[0], mean)  # the warm start is always evaluated
    best, cost, _ = cem.optimize(lambda x: np.full(len(x), np.inf), mean)
    assert cost == np.inf
    best, cost, _ = cem.optimize(lambda x: np.where(np.arange(len(x)) == 0, 1.0, np.inf), mean)
    np.testing.assert_array_equal(best, mean)
    assert cost == 1.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_samples=4, num_elites=5), "num_elites"),
    (dict(num_samples=1), "num_samples"),
    (dict(iterations=0), "iterations"),
    (dict(std_min=0.5, std_init=0.1), "std_min"),
    (dict(sub_batch=0), "sub_batch"),
    (dict(sub_batch=2.5), "sub_batch"),
    (dict(cost_smoothing=0.0), "cost_smoothing"),
])
def test_cem_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CEM(np.zeros(2), np.ones(2), **kwargs)


# -- the anytime CEM: a deadline on a fake clock (exact, whatever the machine's speed) --------------
def reference_optimize(cem, cost_fn, mean, std=None):
    """The CEM's iterations as they were before deadlines existed: the fixed budget must stay bit-identical."""
    mean = np.clip(np.asarray(mean, dtype=float), cem.low, cem.high)
    std = cem.std_init.copy() if std is None else np.asarray(std, dtype=float)
    best, best_cost = mean, np.inf
    for _ in range(cem.iterations):
        candidates = cem.sample(mean, std)
        costs = np.asarray(cost_fn(candidates), dtype=float)
        finite = np.isfinite(costs)
        if not finite.any():
            continue
        order = np.argsort(np.where(finite, costs, np.inf))[: min(cem.num_elites, int(finite.sum()))]
        if costs[order[0]] < best_cost:
            best, best_cost = candidates[order[0]], float(costs[order[0]])
        elites = candidates[order]
        mean = cem.alpha * mean + (1 - cem.alpha) * elites.mean(axis=0)
        elite_std = elites.std(axis=0) if len(elites) > 1 else std
        std = np.maximum(cem.alpha * std + (1 - cem.alpha) * elite_std, cem.std_min)
    return best, best_cost, std


class FakeClock:
    """A clock that moves only when a cost is evaluated: by ``durations[k]`` s at the k-th call (or a constant)."""

    def __init__(self, durations):
        self.now, self.durations, self.batches = 0.0, durations, []

    def __call__(self):
        return self.now

    def cost(self, x):
        k = len(self.batches)
        self.now += self.durations[k] if isinstance(self.durations, list) else self.durations
        self.batches.append(x.copy())
        return ((x - 0.5) ** 2).sum(axis=1)


def test_cem_without_deadline_is_the_fixed_budget_bit_for_bit(point_mass):
    model, roll = point_mass
    cost = point_mass_cost(model, roll)
    kwargs = dict(num_samples=16, num_elites=4, iterations=4, std_init=0.5, std_min=0.02, sub_batch=3, seed=7)
    cem, ref = CEM(np.full(20, -1.0), np.full(20, 1.0), **kwargs), CEM(np.full(20, -1.0), np.full(20, 1.0), **kwargs)
    for mean in (np.zeros(20), np.full(20, 0.3)):  # two calls: the generator's state carries over alike
        got, want = cem.optimize(cost, mean), reference_optimize(ref, cost, mean)
        np.testing.assert_array_equal(got[0], want[0])
        assert got[1] == want[1]
        np.testing.assert_array_equal(got[2], want[2])
        assert (cem.last_iterations, cem.last_samples) == (4, 64)
    # A deadline that leaves room for everything, in sub-batches of 3, finds exactly the same.
    far, ref = CEM(np.full(20, -1.0), np.full(20, 1.0), **kwargs), CEM(np.full(20, -1.0), np.full(20, 1.0), **kwargs)
    got, want = far.optimize(cost, np.zeros(20), deadline=1e18), reference_optimize(ref, cost, np.zeros(20))
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[2], want[2])
    assert far.last_samples == 64 and far.batch_s is not None


def test_cem_stops_before_the_sub_batch_that_would_end_past_its_deadline():
    clock = FakeClock(0.01)  # every sub-batch of 2 takes 10 ms
    cem = CEM(np.full(3, -1.0), np.full(3, 1.0), num_samples=8, num_elites=2, iterations=3, sub_batch=2, seed=0)
    _, cost, _ = cem.optimize(clock.cost, np.zeros(3), deadline=0.055, clock=clock)
    # 4 sub-batches fill iteration 1 (to 40 ms), a 5th starts iteration 2 (to 50 ms); a 6th would end at 60 ms.
    assert clock.now <= 0.055 and len(clock.batches) == 5
    assert (cem.last_iterations, cem.last_samples) == (2, 10) and np.isfinite(cost)
    # Past its deadline it still scores the first sub-batch, which holds the warm start, and no more.
    clock = FakeClock(0.01)
    clock.now = 1.0
    mean = np.full(3, 0.2)
    cem.optimize(clock.cost, mean, deadline=0.5, clock=clock)
    assert len(clock.batches) == 1 and (cem.last_iterations, cem.last_samples) == (1, 2)
    np.testing.assert_array_equal(clock.batches[0][0], mean)
    # With sub_batch=None a sub-batch is an iteration: at least one full iteration runs.
    whole = CEM(np.full(3, -1.0), np.full(3, 1.0), num_samples=8, num_elites=2, iterations=3, seed=0)
    whole.optimize(clock.cost, np.zeros(3), deadline=0.0, clock=clock)
    assert (whole.last_iterations, whole.last_samples) == (1, 8)


def test_cem_estimates_the_next_sub_batch_by_an_exponential_average():
    # One slow sub-batch (50 ms) among 10 ms ones: the average (30 ms after it), not the last duration, decides.
    clock = FakeClock([0.01, 0.01, 0.05, 0.01, 0.01, 0.01])
    cem = CEM(np.full(2, -1.0), np.full(2, 1.0), num_samples=8, num_elites=2, iterations=2, sub_batch=2,
              cost_smoothing=0.5, seed=0)
    cem.optimize(clock.cost, np.zeros(2), deadline=0.1025, clock=clock)
    # at 70 ms: 70 + 30 <= 102.5 runs (the last duration alone, 50, would stop); at 80: 80 + 20 runs; at 90 ms
    # the estimate is 15 ms and 105 > 102.5: stop.
    assert len(clock.batches) == 5 and (cem.last_iterations, cem.last_samples) == (2, 10)
    assert cem.batch_s == pytest.approx(0.015)
    # The estimate carries to the next call: a 102.5 ms budget from 0 now fits 6 sub-batches (the 6th from 75 ms).
    clock2 = FakeClock(0.015)
    cem.optimize(clock2.cost, np.zeros(2), deadline=0.1025, clock=clock2)
    assert len(clock2.batches) == 6 and clock2.now <= 0.1025 + 1e-12


def test_vectorised_angles_match_the_task_definitions():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q0 = rng.normal(size=4)
        q0 /= np.linalg.norm(q0)
        q = quat_mul(q0, quat_from_axis_angle(rng.normal(size=3) * 0.5))
        assert rotation_progress(q0, q[None, None])[0, 0] == pytest.approx(twist_angle(q0, q), abs=1e-9)
        assert heading(q[None])[0] == pytest.approx(axis_heading(q), abs=1e-9)


def test_primitives_shapes_bounds_and_shift():
    prim = GaitPrimitives(horizon=5, num_knots=3)
    theta = np.random.default_rng(0).uniform(prim.low, prim.high, size=(4, prim.dim))
    q = prim.targets(theta, phase=0.3)
    assert q.shape == (4, 5, 16)
    assert (q >= prim.joint_low - 1e-12).all() and (q <= prim.joint_high + 1e-12).all()
    shifted = prim.shift(theta[0])
    # Shifting by one step re-samples the residual trajectory one step later.
    res = theta[0, prim.num_gait:].reshape(3, 16)
    new = shifted[prim.num_gait:].reshape(3, 16)
    np.testing.assert_allclose(new[0], 0.5 * res[0] + 0.5 * res[1])  # knot 0 at step 0 -> step 1 of 2
    np.testing.assert_allclose(new[-1], res[-1])  # the last knot is held
    np.testing.assert_array_equal(shifted[:prim.num_gait], theta[0, :prim.num_gait])
    with pytest.raises(ValueError, match="horizon"):
        GaitPrimitives(horizon=0)


# -- the hand MPC as a TorchRL policy -------------------------------------------------------------
TINY = dict(horizon=2, num_samples=4, num_elites=2, iterations=1)


@pytest.fixture(scope="module")
def twin():
    return DigitalTwin("hex45")


@pytest.fixture(scope="module")
def measured():
    env = make_env("rotation", gap="nominal", seed=0)
    return env.reset()


def call(mpc, td):
    return mpc(td.clone())


def test_mpc_action_in_spec_and_foreign_keys_untouched(twin, measured):
    mpc = make_allegro_mpc(twin, seed=0, **TINY)
    td = measured.clone()
    td["my_key"] = torch.arange(3.0)
    out = mpc(td)
    assert mpc.spec["action"].is_in(out["action"])
    assert torch.equal(out["my_key"], torch.arange(3.0))
    assert torch.equal(out["observation"], measured["observation"])
    assert not out["mpc_safe_action"].item() and out["mpc_plan_ms"].item() > 0


def test_mpc_seeded_determinism(twin, measured):
    def two_steps(seed):
        mpc = make_allegro_mpc(twin, seed=seed, w_prior=0.0, **{**TINY, "num_samples": 8})
        return torch.stack([call(mpc, measured)["action"] for _ in range(2)]), mpc

    a, mpc_a = two_steps(3)
    b, _ = two_steps(3)
    assert torch.equal(a, b)
    # Another seed draws other candidates.
    other = make_allegro_mpc(twin, seed=4, **TINY)
    mean, std = mpc_a.primitives.default_mean(), mpc_a.cem.std_init
    assert not np.allclose(make_allegro_mpc(twin, seed=3, **TINY).cem.sample(mean, std), other.cem.sample(mean, std))


def test_mpc_warm_start_and_reset_on_is_init(twin, measured):
    mpc = make_allegro_mpc(twin, seed=0, **TINY)
    calls = []
    optimize = mpc.cem.optimize

    def recording(cost_fn, mean, std=None, **kwargs):
        out = optimize(cost_fn, mean, std, **kwargs)
        calls.append((mean.copy(), out[0].copy()))
        return out

    mpc.cem.optimize = recording
    td = measured.clone()
    td["is_init"] = torch.tensor([True])
    mpc(td)
    state = mpc._states[0]
    assert state.phase > 0 and state.std is not None
    np.testing.assert_array_equal(calls[0][0], mpc.primitives.default_mean())
    np.testing.assert_array_equal(state.mean, mpc.primitives.shift(calls[0][1]))
    td["is_init"] = torch.tensor([False])
    mpc(td)
    assert mpc._states[0] is state
    np.testing.assert_array_equal(calls[1][0], mpc.primitives.shift(calls[0][1]))  # warm start
    td["is_init"] = torch.tensor([True])
    mpc(td)
    assert mpc._states[0] is not state  # a new episode starts a fresh plan


def test_mpc_batched_envs_keep_separate_plans(twin):
    env = make_env("rotation", gap="nominal", seed=0, num_envs=2)
    mpc = make_allegro_mpc(twin, seed=0, **TINY)
    td = env.rollout(2, mpc)
    assert td["action"].shape == (2, 2, 16) and len(mpc._states) == 2


def test_mpc_all_diverged_holds_the_current_targets(twin, measured, monkeypatch):
    mpc = make_allegro_mpc(twin, seed=0, **TINY)
    monkeypatch.setattr(mpc.rollout, "rollout", lambda s, c: (np.zeros((len(c), c.shape[1], s.shape[0])), np.ones(len(c), bool)))
    out = call(mpc, measured)
    assert out["mpc_safe_action"].item() and out["mpc_diverged"].item() == 1.0
    held = measured["measured_state"][-16:].double().numpy()
    from torchrl_mpc.envs.scene import targets_to_action
    np.testing.assert_allclose(out["action"].numpy(), np.clip(targets_to_action(held), -1, 1), atol=1e-6)


def slow_rollout(mpc, monkeypatch, seconds):
    """Make each twin rollout take ``seconds`` (the object stays where it is): a slow machine, on any machine."""
    import time

    def rollout(state0, controls):
        time.sleep(seconds)
        return np.broadcast_to(state0, (len(controls), controls.shape[1], state0.shape[0])).copy(), np.zeros(
            len(controls), bool)

    monkeypatch.setattr(mpc.rollout, "rollout", rollout)


def test_mpc_with_a_deadline_returns_in_time_on_a_slow_rollout(twin, measured, monkeypatch):
    # 3 iterations x 8 candidates in sub-batches of 2 = 12 rollouts of 50 ms: 600 ms of work for a 200 ms budget.
    settings = dict(horizon=2, num_samples=8, num_elites=2, iterations=3, sub_batch=2, seed=0)
    full = make_allegro_mpc(twin, **settings)
    slow_rollout(full, monkeypatch, 0.05)
    out = call(full, measured)
    assert (out["mpc_iterations"].item(), out["mpc_samples"].item()) == (3, 24)  # no deadline: the fixed budget
    mpc = make_allegro_mpc(twin, deadline_s=0.2, **settings)
    slow_rollout(mpc, monkeypatch, 0.05)
    for _ in range(3):
        out = call(mpc, measured)
        plan_ms, work = out["mpc_plan_ms"].item(), (out["mpc_iterations"].item(), out["mpc_samples"].item())
        # Stated tolerance: the budget plus one sub-batch (a rollout that ran longer than its estimate, as on a
        # loaded machine) plus 100 ms for the Python around it; the full budget would take 600 ms or more.
        assert plan_ms <= 200 + 50 + 100, (plan_ms, work)
        assert 1 <= work[0] < 3 and 2 <= work[1] < 24, work
        assert mpc.spec["mpc_samples"].is_in(out["mpc_samples"]) and mpc.spec["action"].is_in(out["action"])
    assert mpc.cem.batch_s >= 0.05  # the estimate learnt the rollout's time (50 ms of sleep and the cost)


def test_mpc_deadline_counts_from_the_published_tick_start(twin, measured, monkeypatch):
    import time
    mpc = make_allegro_mpc(twin, deadline_s=0.5, **{**TINY, "iterations": 3, "sub_batch": 2})
    slow_rollout(mpc, monkeypatch, 0.01)
    td = measured.clone()
    td["tick_start"] = torch.tensor(time.monotonic() - 1.0, dtype=torch.float64)  # the tick's budget is spent
    out = mpc(td)
    assert (out["mpc_iterations"].item(), out["mpc_samples"].item()) == (1, 2)  # only the warm start's sub-batch
    td["tick_start"] = torch.tensor(time.monotonic(), dtype=torch.float64)
    assert mpc(td)["mpc_samples"].item() == 12  # a fresh tick: 0.5 s is ample for 6 rollouts of 10 ms
    td["tick_start"] = torch.tensor(time.monotonic(), dtype=torch.float32)
    with pytest.raises(TypeError, match="float64"):
        mpc(td)


def test_mpc_far_deadline_plans_exactly_as_without_one(twin, measured):
    settings = dict(horizon=2, num_samples=6, num_elites=2, iterations=2, sub_batch=4, seed=3)
    plain, timed = make_allegro_mpc(twin, **settings), make_allegro_mpc(twin, deadline_s=1e3, **settings)
    a = torch.stack([call(plain, measured)["action"] for _ in range(3)])
    outs = [call(timed, measured) for _ in range(3)]
    assert torch.equal(a, torch.stack([o["action"] for o in outs]))
    assert all(o["mpc_samples"].item() == 12 and o["mpc_iterations"].item() == 2 for o in outs)


@pytest.mark.parametrize("deadline_s", [0.0, -0.1, float("inf"), float("nan"), True, "0.05"])
def test_mpc_rejects_bad_deadlines(twin, deadline_s):
    with pytest.raises(ValueError, match="deadline_s"):
        make_allegro_mpc(twin, deadline_s=deadline_s, **TINY)


@pytest.mark.parametrize("kwargs, match", [
    (dict(num_samples=4, num_elites=8), "num_elites"),
    (dict(horizon=0), "horizon"),
    (dict(task="juggle"), "task"),
])
def test_mpc_rejects_bad_settings(twin, kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_allegro_mpc(twin, **{**TINY, **kwargs})


def test_mpc_rejects_missing_or_misfit_measured_state(twin, measured):
    mpc = make_allegro_mpc(twin, seed=0, **TINY)
    with pytest.raises(KeyError, match="measured_state"):
        mpc(TensorDict({"observation": torch.zeros(60)}, []))
    with pytest.raises(ValueError, match=str(MEASURED_STATE_DIM)):
        mpc(TensorDict({"measured_state": torch.zeros(50)}, []))
    bad = measured.clone()
    bad["measured_state"][36:40] = 0.0  # not a quaternion
    with pytest.raises(ValueError, match="quaternion"):
        mpc(bad)


def test_reorientation_mpc_needs_the_goal(twin, measured):
    mpc = make_allegro_mpc(twin, task="reorientation", seed=0, **TINY)
    with pytest.raises(KeyError, match="goal"):
        mpc(measured.clone())
    env = make_env("reorientation", gap="nominal", seed=0)
    td = env.rollout(2, mpc)
    assert td["action"].shape == (2, 16)


def test_mpc_is_composed_from_parts_and_takes_a_users_cost(twin, measured):
    primitives = GaitPrimitives(horizon=2)
    seen = []

    def stay_still(p):  # a user's own cost: the least predicted object speed
        seen.append(p.pos.shape)
        return (p.linvel ** 2).sum(axis=(1, 2))

    mpc = MPCPolicy(twin, CEM(primitives.low, primitives.high, num_samples=4, num_elites=2, seed=0), primitives,
                    stay_still, w_prior=0.0)
    out = call(mpc, measured)
    assert seen and set(seen) == {(4, 2, 3)} and mpc.direction == 1.0 and not mpc.needs_goal
    assert mpc.spec["action"].is_in(out["action"])
    # the factory's rotation MPC is the same composition
    built = make_allegro_mpc(twin, seed=0, **TINY)
    assert isinstance(built.cost, RotationCost) and isinstance(built.cem, CEM)
    assert built.cost.max_progress == pytest.approx(np.radians(10.0) * TINY["horizon"] * 0.1)
    assert isinstance(make_allegro_mpc(twin, task="reorientation", **TINY).cost, HeadingCost)


def test_the_pace_weight_makes_progress_beyond_the_cap_cost():
    grasp = GraspCost(palm_center=np.zeros(3), rest_offset=np.array([0.0, 0.0, 0.03]))
    angles = np.array([0.0, 0.05, 0.1, 0.3])  # predicted rotation over the horizon (rad); the cap is 0.1
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (4, 3, 1))
    quat[:, -1] = np.stack([np.cos(angles / 2), 0 * angles, 0 * angles, np.sin(angles / 2)], axis=-1)
    p = Prediction(thetas=np.zeros((4, 1)), pos=np.tile([0.0, 0.0, 0.03], (4, 3, 1)), quat=quat,
                   linvel=np.zeros((4, 3, 3)), quat0=quat[0, 0])
    capped = RotationCost(grasp, w_rotation=10.0, max_progress=0.1)(p)
    paced = RotationCost(grasp, w_rotation=10.0, max_progress=0.1, w_overspeed=5.0)(p)
    # up to the cap both pay the same; beyond it the capped cost is flat, the paced one charges the excess
    np.testing.assert_allclose(capped, [0.0, -0.5, -1.0, -1.0], atol=1e-9)
    np.testing.assert_allclose(paced, [0.0, -0.5, -1.0, -1.0 + 5.0 * 0.2], atol=1e-9)
    assert np.argmin(paced) == 2  # the planner's best is the cap's pace, not the fastest turn
    with pytest.raises(ValueError, match="w_overspeed must be >= 0"):
        RotationCost(grasp, max_progress=0.1, w_overspeed=-1.0)
    with pytest.raises(ValueError, match="finite max_progress"):
        RotationCost(grasp, w_overspeed=1.0)
    with pytest.raises(ValueError, match="finite max_progress"):
        make_allegro_mpc("hex45", target_speed_deg_s=None, w_overspeed=1.0, **TINY)
    assert make_allegro_mpc("hex45", w_overspeed=2.0, **TINY).cost.w_overspeed == 2.0


@pytest.mark.parametrize("parts, error, match", [
    (dict(twin="hex45"), TypeError, "twin must be a DigitalTwin"),
    (dict(cost=3.0), TypeError, "cost must be a callable"),
    (dict(optimizer=CEM(np.zeros(2), np.ones(2))), ValueError, "the optimizer searches"),
])
def test_mpc_rejects_parts_that_do_not_fit(twin, parts, error, match):
    primitives = GaitPrimitives(horizon=2)
    kwargs = dict(twin=twin, optimizer=CEM(primitives.low, primitives.high), primitives=primitives,
                  cost=lambda p: np.zeros(len(p.thetas)))
    with pytest.raises(error, match=match):
        MPCPolicy(**{**kwargs, **parts})


def test_the_mpc_config_instantiates_the_factory_with_every_setting():
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(Path(__file__).parents[1] / "examples" / "rotation" / "config" / "mpc" / "cem_gait.yaml")
    mpc = instantiate(cfg, twin="hex45", task="rotation", seed=0)
    assert isinstance(mpc, MPCPolicy) and mpc.primitives.horizon == cfg.horizon
    assert mpc.cem.num_samples == cfg.num_samples and mpc.twin.timestep == cfg.twin_timestep
    import inspect
    settings = set(inspect.signature(make_allegro_mpc).parameters) - {"twin", "task", "seed", "keys"}
    assert settings <= set(cfg.keys()), f"settings the config does not expose: {sorted(settings - set(cfg.keys()))}"


@pytest.mark.slow
def test_one_rotation_attempt_on_the_hand():
    env = make_env("rotation", gap="hardware-like", seed=0)
    td = env.rollout(900, make_allegro_mpc("hex45", seed=0), break_when_any_done=True)
    assert bool(td["next", "success"][-1]) and not td["next", "dropped"].any()
