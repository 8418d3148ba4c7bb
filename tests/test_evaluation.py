"""The evaluation protocol on a scripted rig with known answers."""
import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from conftest import PALM, REST_POS, ScriptedHand, rolled, yawed
from torchrl_mpc.collectors import MPC
from torchrl_mpc.evaluation import evaluate_consecutive, evaluate_continuous, evaluate_reorientation, evaluate_rotation
from torchrl_mpc.persistence import DropLog
from torchrl_mpc.envs import make_env

HOLD = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])


def scripted_env(step_rad, n=400, drop_at=None, **kwargs):
    poses = [(REST_POS, rolled(step_rad * k)) for k in range(n)]
    if drop_at is not None:
        poses[drop_at] = (PALM - np.array([0, 0, 0.01]), rolled(0.0))
    return make_env("rotation", hand=ScriptedHand(poses), **kwargs)


def test_success_rate_and_speed():
    env = scripted_env(2 * math.pi / 20 + 1e-4)  # a full rotation in 20 steps = 2 s
    metrics = evaluate_rotation(env, HOLD, episodes=3)
    assert metrics["success_rate"] == 1.0 and metrics["eval_drops"] == 0
    assert metrics["rotation_speed_deg_s"] == pytest.approx(180.0)
    assert metrics["eval_steps"] == 60


def test_failures_count_no_speed():
    env = scripted_env(0.01, max_episode_steps=30)
    metrics = evaluate_rotation(env, HOLD, episodes=2)
    assert metrics["speeds_deg_s"] == []
    assert {k: v for k, v in metrics.items() if k not in ("speeds_deg_s", "max_rotation_deg")} == pytest.approx(dict(
        success_rate=0.0, rotation_speed_deg_s=0.0, eval_drops=0, eval_return=metrics["eval_return"],
        eval_steps=60, trials=2, successes=0))
    assert metrics["max_rotation_deg"] == pytest.approx(math.degrees(0.01 * 30), abs=1e-3)  # 30 steps of 0.01 rad
    dropping = scripted_env(0.01, drop_at=5)
    assert evaluate_rotation(dropping, HOLD, episodes=1)["eval_drops"] == 1


def test_until_successes_stops_at_the_nth_success():
    # Alternate a failing (dropping) and a succeeding episode: 3 successes take 6 trials.
    class Alternating:
        def __init__(self):
            self.envs = [scripted_env(0.01, drop_at=5), scripted_env(2 * math.pi / 20 + 1e-4)]
            self.calls = 0

        def rollout(self, *args, **kwargs):
            self.calls += 1
            return self.envs[self.calls % 2 == 0].rollout(*args, **kwargs)

    metrics = evaluate_rotation(Alternating(), HOLD, episodes=10, until_successes=3)
    assert metrics["trials"] == 6 and metrics["successes"] == 3 and metrics["success_rate"] == 0.5
    assert metrics["eval_drops"] == 3 and metrics["speeds_deg_s"] == pytest.approx([180.0] * 3)
    with pytest.raises(ValueError, match="until_successes"):
        evaluate_rotation(Alternating(), HOLD, episodes=2, until_successes=3)


def test_continuous_run_times_each_rotation():
    env = scripted_env(2 * math.pi / 10 + 1e-4, continuous=True)
    metrics = evaluate_continuous(env, HOLD, rotations=3, max_steps=1000)
    assert metrics["rotations"] == 3 and not metrics["dropped"] and metrics["steps"] == 30
    np.testing.assert_allclose(metrics["rotation_durations_s"], [1.0, 1.0, 1.0])
    assert metrics["speed_deg_s"] == pytest.approx(360.0)


def test_consecutive_rotations_go_on_after_a_drop_and_count_it():
    # Each run: rotations at steps 10 and 20, a drop at step 25; then the rig is reset and goes on.
    env = scripted_env(2 * math.pi / 10 + 1e-4, drop_at=25, continuous=True)
    metrics = evaluate_consecutive(env, HOLD, rotations=5, max_steps=1000)
    assert (metrics["rotations"], metrics["drops"], metrics["runs"], metrics["steps"]) == (5, 2, 3, 60)
    assert metrics["rotations_per_run"] == [2, 2, 1]  # the last run stops at the 5th rotation
    np.testing.assert_allclose(metrics["rotation_durations_s"], [1.0, 1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(metrics["rotation_completed_at_s"], [1.0, 2.0, 3.0, 4.0, 5.0])
    assert metrics["speed_while_rotating_deg_s"] == pytest.approx(360.0)
    assert metrics["speed_deg_s"] == pytest.approx(5 * 360.0 / 6.0)  # the 2 x 0.5 s before the drops count


def test_consecutive_drops_are_logged_with_who_was_in_charge(tmp_path):
    env = scripted_env(2 * math.pi / 10 + 1e-4, drop_at=25, continuous=True)
    log = DropLog(tmp_path / "drops.csv")
    metrics = evaluate_consecutive(env, HOLD, rotations=5, max_steps=1000, drop_log=log)
    rows = log.rows()
    assert metrics["drops_by_controller"] == {"policy": 2, "mpc": 0, "hold": 0} and len(rows) == metrics["drops"]
    # numbered by the test's steps: each run drops at its 25th step, and the second run starts after the first's 25
    assert [int(r["online_step"]) for r in rows] == [24, 49] and {r["controller"] for r in rows} == {"policy"}
    assert [r["rotations"] for r in rows] == ["2", "2"]  # each run dropped after its 2 rotations
    # A policy that says the MPC acted (as the safety shield does on its MPC steps): its drops are the MPC's.
    shielded = TensorDictModule(lambda obs: (torch.zeros(*obs.shape[:-1], 16), torch.tensor(MPC)),
                                ["observation"], ["action", "controller"])
    env = scripted_env(2 * math.pi / 10 + 1e-4, drop_at=25, continuous=True)
    log = DropLog(tmp_path / "shielded.csv")
    metrics = evaluate_consecutive(env, shielded, rotations=5, max_steps=1000, drop_log=log)
    assert metrics["drops_by_controller"] == {"policy": 0, "mpc": 2, "hold": 0}
    assert [r["controller"] for r in log.rows()] == ["mpc", "mpc"] and log.rows()[0]["steps_since_mpc"] == "0"
    # ... and where it says it held the last command instead (the shield's hold), they are the hold's.
    held = TensorDictModule(lambda obs: (torch.zeros(*obs.shape[:-1], 16), torch.tensor(MPC), torch.tensor(True)),
                            ["observation"], ["action", "controller", "shield_hold"])
    env = scripted_env(2 * math.pi / 10 + 1e-4, drop_at=25, continuous=True)
    log = DropLog(tmp_path / "held.csv")
    metrics = evaluate_consecutive(env, held, rotations=5, max_steps=1000, drop_log=log)
    assert metrics["drops_by_controller"] == {"policy": 0, "mpc": 0, "hold": 2}
    assert [r["controller"] for r in log.rows()] == ["hold", "hold"]


def test_evaluation_drops_are_logged_at_the_online_step_of_the_evaluation(tmp_path):
    log = DropLog(tmp_path / "eval_drops.csv")
    metrics = evaluate_rotation(scripted_env(0.01, drop_at=5), HOLD, episodes=2, drop_log=log, online_step=600)
    rows = log.rows()
    assert metrics["eval_drops"] == 2 == len(rows)
    # every row at the evaluation's online step; where in the episode it fell is its episode_step
    assert [r["online_step"] for r in rows] == ["600", "600"] and [r["episode_step"] for r in rows] == ["5", "5"]
    # an evaluation without a drop logs nothing
    evaluate_rotation(scripted_env(2 * math.pi / 20 + 1e-4), HOLD, episodes=1, drop_log=log, online_step=1200)
    assert len(log.rows()) == 2


def test_a_stalled_run_is_reset_and_counted():
    # Rotations at steps 10 and 20, then the object is held still: after 15 steps without a rotation
    # the run stops as a stall and a fresh one starts.
    angles = [min(k, 20) * (2 * math.pi / 10 + 1e-4) for k in range(400)]
    env = make_env("rotation", hand=ScriptedHand([(REST_POS, rolled(a)) for a in angles]), continuous=True)
    metrics = evaluate_consecutive(env, HOLD, rotations=3, max_steps=1000, stall_steps=15)
    assert (metrics["rotations"], metrics["stalls"], metrics["drops"], metrics["runs"]) == (3, 1, 0, 2)
    assert metrics["rotations_per_run"] == [2, 1]
    assert metrics["steps"] == 35 + 10


def test_consecutive_rotations_stop_when_a_run_neither_rotates_nor_drops():
    env = scripted_env(0.0, continuous=True, max_episode_steps=30)
    metrics = evaluate_consecutive(env, HOLD, rotations=5, max_steps=1000)
    assert (metrics["rotations"], metrics["drops"], metrics["runs"], metrics["steps"]) == (0, 0, 1, 30)
    assert metrics["speed_deg_s"] == 0.0


def reorientation_env(headings_deg, **kwargs):
    poses = [(REST_POS, yawed(math.radians(h))) for h in headings_deg]
    return make_env("reorientation", hand=ScriptedHand(poses), goal_range_deg=0.0, **kwargs)  # goal 0


def test_reorientation_error_success_and_reaching_speed():
    # 10 deg off, then within tolerance from step 2: success after 5 steps in tolerance, at step 6 (0.6 s).
    reaching = reorientation_env([10.0, 7.0] + [0.0] * 50)
    metrics = evaluate_reorientation(reaching, HOLD, episodes=2)
    assert metrics["success_rate"] == 1.0 and metrics["eval_steps"] == 12 and metrics["eval_drops"] == 0
    assert metrics["heading_error_deg"] == pytest.approx(0.0, abs=1e-4)
    assert metrics["reaching_speed_deg_s"] == pytest.approx(10.0 / 0.6, rel=1e-4)
    stuck = reorientation_env([10.0] * 50, max_episode_steps=20)
    metrics = evaluate_reorientation(stuck, HOLD, episodes=1)
    assert metrics["success_rate"] == 0.0 and metrics["reaching_speed_deg_s"] == 0.0
    assert metrics["heading_error_deg"] == pytest.approx(10.0, rel=1e-4) and metrics["eval_steps"] == 20


def test_bad_arguments():
    env = scripted_env(0.1)
    with pytest.raises(ValueError, match="episodes"):
        evaluate_rotation(env, HOLD, episodes=0)
    with pytest.raises(ValueError, match="rotations"):
        evaluate_continuous(env, HOLD, rotations=0, max_steps=10)
