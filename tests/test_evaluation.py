"""The evaluation protocol on a scripted rig with known answers."""
import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from conftest import PALM, REST_POS, ScriptedHand, rolled, yawed
from torchrl_mpc.collectors import MPC
from torchrl_mpc.evaluation import (evaluate_consecutive, evaluate_continuous, evaluate_reorientation, evaluate_rotation,
                                    evaluate_time_to_fall)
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


class _Alternating:
    """Episodes from ``envs`` in turn (each ``rollout`` is one episode)."""

    def __init__(self, *envs):
        self.envs, self.calls = envs, 0

    def rollout(self, *args, **kwargs):
        self.calls += 1
        return self.envs[(self.calls - 1) % len(self.envs)].rollout(*args, **kwargs)


def test_time_to_fall_is_the_time_of_the_dropping_step_and_the_survivors_count_the_full_episode(tmp_path):
    turning = 2 * math.pi / 100 + 1e-6  # 36 deg/s: a full rotation every 10 s
    dropping = scripted_env(turning, drop_at=25, continuous=True)  # drops at its 25th step: 2.5 s
    holding = scripted_env(turning, continuous=True, max_episode_steps=300)  # never drops in 30 s
    log = DropLog(tmp_path / "drops.csv")
    metrics = evaluate_time_to_fall(_Alternating(dropping, holding, dropping), HOLD, episodes=3, drop_log=log)
    assert metrics["times_to_fall_s"] == [2.5, 30.0, 2.5] and metrics["steps"] == 25 + 300 + 25
    assert metrics["time_to_fall_mean_s"] == pytest.approx(35.0 / 3) and metrics["time_to_fall_median_s"] == 2.5
    assert (metrics["survived"], metrics["drops"], metrics["survival_rate"]) == (1, 2, pytest.approx(1 / 3))
    assert metrics["drops_by_controller"] == {"policy": 2, "mpc": 0, "hold": 0}
    assert metrics["dropped_by"] == ["policy", None, "policy"]
    assert metrics["rotations_per_episode"] == [0, 3, 0] and metrics["rotations"] == 3  # 30 s at 36 deg/s
    # speed while held: 24 steps of 3.6 deg before the drop, over 2.4 s; 300 steps over 30 s
    assert metrics["speeds_deg_s"] == pytest.approx([36.0, 36.0, 36.0], rel=1e-4)
    # the drops are rows of the log, numbered by the test's steps (the second drop after 25 + 300 + 24 steps)
    assert [int(r["online_step"]) for r in log.rows()] == [24, 349]


def test_a_policy_that_never_drops_survives_every_episode():
    env = scripted_env(0.0, continuous=True, max_episode_steps=300)
    metrics = evaluate_time_to_fall(env, HOLD, episodes=2)
    assert metrics["times_to_fall_s"] == [30.0, 30.0] and metrics["survival_rate"] == 1.0 and metrics["drops"] == 0
    assert metrics["time_to_fall_median_s"] == 30.0 and metrics["dropped_by"] == [None, None]
    assert metrics["steps"] == 600 and metrics["episode_s"] == 30.0 and metrics["speed_deg_s"] == 0.0
    shorter = evaluate_time_to_fall(scripted_env(0.0, continuous=True), HOLD, episodes=1, episode_s=1.5)
    assert shorter["times_to_fall_s"] == [1.5] and shorter["steps"] == 15


def test_time_to_fall_names_who_dropped_behind_the_shield():
    held = TensorDictModule(lambda obs: (torch.zeros(*obs.shape[:-1], 16), torch.tensor(MPC), torch.tensor(True)),
                            ["observation"], ["action", "controller", "shield_hold"])
    metrics = evaluate_time_to_fall(scripted_env(0.01, drop_at=7, continuous=True), held, episodes=1)
    assert metrics["dropped_by"] == ["hold"] and metrics["drops_by_controller"] == {"policy": 0, "mpc": 0, "hold": 1}
    assert metrics["times_to_fall_s"] == [0.7]


@pytest.mark.parametrize("kwargs, match", [
    (dict(episodes=0), "episodes must be an integer >= 1"),
    (dict(episodes=2.0), "episodes must be an integer >= 1"),
    (dict(episodes=1, episode_s=0.0), "episode_s must be a duration > 0 s"),
    (dict(episodes=1, episode_s=float("inf")), "episode_s must be a duration > 0 s"),
    (dict(episodes=1, episode_s=30.05), r"whole number of control steps \(0.1 s each\)"),
])
def test_time_to_fall_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate_time_to_fall(scripted_env(0.0, continuous=True), HOLD, **kwargs)


def test_time_to_fall_needs_episodes_that_full_rotations_and_the_horizon_do_not_end():
    with pytest.raises(ValueError, match=r"ended after 20 of its 300 steps without a drop: .*continuous=True"):
        evaluate_time_to_fall(scripted_env(2 * math.pi / 20 + 1e-4), HOLD, episodes=1)  # a rotation ends it
    with pytest.raises(ValueError, match="max_episode_steps >= 300"):
        evaluate_time_to_fall(scripted_env(0.0, continuous=True, max_episode_steps=100), HOLD, episodes=1)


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


# -- the rotation example's evaluate.py: the time-to-fall test, off by default ---------------------------------
def _evaluate_script(monkeypatch):
    """``examples/rotation/evaluate.py`` as a module, its folder's ``utils`` and a composer of its config."""
    import importlib
    import sys
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    folder = Path(__file__).parents[1] / "examples" / "rotation"
    monkeypatch.syspath_prepend(str(folder))
    for name in ("utils", "evaluate"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    script = importlib.import_module("evaluate")

    def config(*overrides):
        with initialize_config_dir(config_dir=str(folder / "config"), version_base="1.3"):
            return compose("evaluate", overrides=["network.num_cells=[16]", "mpc.horizon=2", "mpc.num_samples=4",
                                                  "mpc.num_elites=2", "env.max_steps=5", "evaluate.episodes=1",
                                                  *overrides])

    return script, sys.modules["utils"], config


def test_the_example_runs_the_time_to_fall_test_for_the_policy_and_behind_the_shield(monkeypatch, tmp_path):
    script, utils, config = _evaluate_script(monkeypatch)
    assert config().evaluate.time_to_fall_episodes == 0  # off by default: committed evaluations are unchanged
    cfg = config(f"run_dir={tmp_path}", "evaluate.time_to_fall_episodes=2", "evaluate.time_to_fall_s=0.4",
                 "shield.enabled=true", "shield.lookahead=2", "shield.chunk_length=2")
    actor, _ = utils.make_learner(cfg)
    shield = utils.make_shield(cfg, actor)
    shield(utils.make_train_env(cfg).reset())  # a step counted before the test (as the consecutive test's would be)
    result = script._evaluate(cfg, tmp_path, actor, shield, None)
    for name in ("time_to_fall", "time_to_fall_shield"):
        test = result[name]
        assert test["episodes"] == 2 and test["episode_s"] == 0.4 and 2 <= test["steps"] <= 8
        assert len(test["times_to_fall_s"]) == 2 and all(0 < t <= 0.4 for t in test["times_to_fall_s"])
        assert sum(test["drops_by_controller"].values()) == test["drops"] == 2 - test["survived"]
    shielded = result["time_to_fall_shield"]
    # the shield's counters are this test's alone: the step before it is not counted
    assert shielded["policy_steps"] + shielded["mpc_steps"] == shielded["steps"] and shielded["shield"]["lookahead"] == 2
    assert "consecutive" not in result and (tmp_path / "final.json").exists()


@pytest.mark.parametrize("overrides, message", [
    (["evaluate.time_to_fall_episodes=-1"], "evaluate.time_to_fall_episodes=-1 is not allowed"),
    (["evaluate.time_to_fall_episodes=2", "evaluate.time_to_fall_s=0"], "evaluate.time_to_fall_s=0 is not allowed"),
    (["evaluate.time_to_fall_episodes=2", "evaluate.time_to_fall_s=2.55"], "in whole control steps (0.1 s)"),
    (["shield.enabled=true"], "set evaluate.consecutive_rotations (e.g. 1000) or evaluate.time_to_fall_episodes"),
])
def test_the_examples_time_to_fall_settings_fail_before_any_test(monkeypatch, tmp_path, overrides, message):
    import re

    script, _, config = _evaluate_script(monkeypatch)
    with pytest.raises(ValueError, match=re.escape(message)):
        script.evaluate(config(f"run_dir={tmp_path}", *overrides))
