"""A plant that keeps time: wall-clock ticks, missed deadlines, held targets; lockstep stays the default."""
import time

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.hardware import MujocoPlant
from torchrl_mpc.envs.scene import HOME_QPOS

TIME_SCALE = 2.0  # 50 ms ticks: sleeps of 1.5 / 2.5 ticks keep 25 ms of margin for the step's own overhead
TICK = 0.1 / TIME_SCALE


def test_a_slow_policy_misses_exactly_the_ticks_it_sleeps_through():
    env = make_env("rotation", gap="nominal", seed=0, clock="wall", time_scale=TIME_SCALE)
    check_env_specs(env)
    sleeps_in_ticks = [0, 1.5, 2.5, 0, 1.5]
    # A pause of the test process itself beyond the 25 ms margin (the 2 cores are shared) adds a tick that the
    # "policy" did not sleep through; the plant is right then too, so a run with such a pause is repeated.
    for _attempt in range(3):
        td = env.reset()
        missed, periods, flags, times = [], [], [], []
        for ticks in sleeps_in_ticks:
            time.sleep(ticks * TICK)  # the "policy" thinks for this long
            td.set("action", torch.zeros(16))
            out = env.step(td)["next"]
            missed.append(int(out["missed_ticks"]))
            periods.append(round(float(out["control_period"]), 3))
            flags.append(bool(out["deadline_missed"]))
            times.append(float(out["measured_state"][0]))  # the rig clock (simulated seconds since reset)
            td = out.clone()
        if missed == [0, 1, 2, 0, 1]:
            break
    assert missed == [0, 1, 2, 0, 1]
    assert periods == [0.1, 0.2, 0.3, 0.1, 0.2] and flags == [False, True, True, False, True]
    assert np.allclose(np.diff([0.0, *times]), periods, atol=1e-6)  # held ticks advanced the world too


def test_missed_ticks_hold_the_previous_targets():
    a, b = HOME_QPOS + 0.05, HOME_QPOS - 0.05
    wall = MujocoPlant("hex45", gap="nominal", seed=3, clock="wall", time_scale=TIME_SCALE)
    wall.reset(HOME_QPOS)
    wall.send_joint_targets(a)
    wall.wait_for_next_tick()
    time.sleep(1.5 * TICK)
    wall.send_joint_targets(b)  # late by one tick: that tick ran with a
    wall.wait_for_next_tick()
    assert wall.missed_ticks == 1
    lockstep = MujocoPlant("hex45", gap="nominal", seed=3)
    lockstep.reset(HOME_QPOS)
    lockstep.send_joint_targets(a)
    lockstep.wait_for_next_tick()
    lockstep.wait_for_next_tick()  # no command this tick: the targets hold
    lockstep.send_joint_targets(b)
    lockstep.wait_for_next_tick()
    np.testing.assert_array_equal(wall.sim_state(), lockstep.sim_state())


def test_wall_clock_steps_wait_for_their_tick_and_lockstep_never_waits():
    env = make_env("rotation", gap="nominal", seed=0, clock="wall", time_scale=TIME_SCALE)
    start = time.perf_counter()  # tick 0 starts at the end of the reset
    td = env.reset()
    for _ in range(4):
        td.set("action", torch.zeros(16))
        td = env.step(td)["next"].clone()
        assert not td["deadline_missed"]
    assert time.perf_counter() - start >= 4 * TICK - 1e-3  # the world ran on the clock, not faster
    lockstep = make_env("rotation", gap="nominal", seed=0)
    td = lockstep.reset()
    time.sleep(2 * TICK)
    td.set("action", torch.zeros(16))
    out = lockstep.step(td)["next"]
    assert int(out["missed_ticks"]) == 0 and float(out["control_period"]) == pytest.approx(0.1)


@pytest.mark.parametrize("kwargs, message", [
    (dict(clock="realtime"), "clock must be one of"),
    (dict(clock="wall", time_scale=0), "time_scale must be a number > 0"),
    (dict(clock="wall", time_scale="fast"), "time_scale must be a number > 0"),
])
def test_bad_clock_settings_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MujocoPlant("hex45", gap="nominal", **kwargs)


def test_an_episode_ticks_from_the_first_command_after_a_reset():
    # A rig holds its home pose until its controller starts: the time between a reset and the first
    # command (a run starting its workers, an evaluation) is no missed tick; the clock runs from there.
    env = make_env("rotation", gap="nominal", seed=0, clock="wall", time_scale=TIME_SCALE)
    td = env.reset()
    time.sleep(3 * TICK)
    td.set("action", torch.zeros(16))
    first = env.step(td)["next"]
    assert int(first["missed_ticks"]) == 0 and not bool(first["deadline_missed"])
    time.sleep(1.5 * TICK)
    td = first.clone()
    td.set("action", torch.zeros(16))
    assert int(env.step(td)["next"]["missed_ticks"]) == 1  # from then on the clock runs


def test_a_plant_too_slow_for_the_clock_falls_behind_it_instead_of_catching_up_without_end():
    # A command 12 ticks late on a plant that may simulate 3 of them: the world runs those 3 with the targets held
    # (missed_ticks, what a recording replays) and the command's own tick; the other 9 or more are counted as
    # slipped, once warned, and the next on-time command misses nothing. A pause of the test process itself
    # (the cores are shared) can make that next command late: such an attempt is repeated.
    for _attempt in range(3):
        plant = MujocoPlant("hex45", gap="nominal", seed=0, clock="wall", time_scale=TIME_SCALE, max_catch_up_ticks=3)
        plant.reset(HOME_QPOS)
        plant.send_joint_targets(HOME_QPOS)
        plant.wait_for_next_tick()
        t0 = plant.time
        time.sleep(12.5 * TICK)
        with pytest.warns(RuntimeWarning, match="could not keep up with the wall clock"):
            plant.send_joint_targets(HOME_QPOS)
        missed, slipped = plant.missed_ticks, plant.slipped_ticks
        plant.wait_for_next_tick()
        ran = plant.time - t0
        plant.send_joint_targets(HOME_QPOS)
        if plant.missed_ticks == 0:
            break
    assert missed == 3 and slipped >= 9
    assert ran == pytest.approx((missed + 1) * 0.1)  # the world ran what missed_ticks says, and no more
    assert plant.missed_ticks == 0  # back on the clock: the slipped ticks are not owed


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_a_bad_catch_up_cap_is_refused(bad):
    with pytest.raises(ValueError, match="max_catch_up_ticks must be an integer >= 1"):
        MujocoPlant("hex45", gap="nominal", clock="wall", max_catch_up_ticks=bad)


def test_the_ticks_a_busy_plant_never_ran_are_a_step_output_the_learner_counts():
    # The env's step reports the ticks its command slipped (only those: the next step on time reports 0), and the
    # learner's counters sum them (realtime.json's slipped_ticks). A pause of the test process can make the
    # second step late as well: such an attempt is repeated.
    from torchrl_mpc.trainers.asynchronous import PlantStats

    for _attempt in range(3):
        plant = MujocoPlant("hex45", gap="nominal", seed=0, clock="wall", time_scale=TIME_SCALE, max_catch_up_ticks=3)
        env = make_env("rotation", gap="nominal", seed=0, hand=plant)
        td = env.reset()
        td.set("action", torch.zeros(16))
        td = env.step(td)["next"].clone()
        time.sleep(12.5 * TICK)
        td.set("action", torch.zeros(16))
        with pytest.warns(RuntimeWarning, match="could not keep up with the wall clock"):
            late = env.step(td)["next"].clone()
        late.set("action", torch.zeros(16))
        on_time = env.step(late)["next"]
        if int(on_time["missed_ticks"]) == 0:
            break
    assert int(late["missed_ticks"]) == 3 and int(late["slipped_ticks"]) >= 9
    assert int(on_time["slipped_ticks"]) == 0
    assert int(late["slipped_ticks"]) == plant.slipped_ticks
    stats = PlantStats(plants=1)
    keys = ("dropped", "deadline_missed", "missed_ticks", "slipped_ticks")
    steps = torch.stack([late.select(*keys), on_time.select(*keys)])  # a collector batch's ("next", ...) entries
    batch = TensorDict({"controller": torch.zeros(2, dtype=torch.int64), "is_init": torch.zeros(2, 1, dtype=torch.bool),
                        "mpc_plan_ms": torch.zeros(2),
                        "next": steps}, [2])
    stats.add(batch, updates_now=0)
    assert stats.table(online_steps=2)[0]["slipped_ticks"] == plant.slipped_ticks
