"""Smoke runs of the example scripts on the wall clock: the lockstep loop's missed ticks and the asynchronous
runner (plants in worker processes, the learner beside them), as subprocesses or in-process with tiny sizes."""
import json
import shutil

import pytest
import torch

from example_runs import EXAMPLES, TINY_TRAIN, run, with_tiny_inputs


def test_on_a_wall_clock_plant_the_loop_counts_missed_ticks_per_controller(tiny_run, tmp_path):
    shutil.copytree(tiny_run / "mpc_data", tmp_path / "mpc_data")
    shutil.copytree(tiny_run / "pretrain", tmp_path / "pretrain")
    # 5 ms ticks: the updates and the evaluation between two batches of one checkpoint interval always
    # outlast one, so the next command is late (a new interval starts with a reset: nothing is late there).
    tiny = [a for a in TINY_TRAIN if not a.startswith("checkpoint_every_steps")] + ["checkpoint_every_steps=40"]
    run("train_online.py", f"run_dir={tmp_path}", "online.total_steps=40", "env.clock=wall", "env.time_scale=20",
        *tiny)
    summary = json.loads((tmp_path / "online" / "full_seed0" / "summary.json").read_text())
    assert summary["misses_policy"] + summary["misses_mpc"] >= 1
    header = (tmp_path / "online" / "full_seed0" / "evaluations.csv").read_text().splitlines()[0].split(",")
    assert {"misses_policy", "misses_mpc"} <= set(header)


# -- the asynchronous runner: plants on the clock in worker processes, the learner beside them --------------
TINY_ASYNC = [a for a in TINY_TRAIN if not a.startswith("checkpoint_every_steps")] + [
    "checkpoint_every_steps=40", "env.clock=wall", "env.time_scale=10", "async_learning.frames_per_batch=10",
    "async_learning.publish_every_updates=2"]


def test_two_plants_on_the_clock_feed_the_async_learner_the_same_replay_rows_as_lockstep(tiny_run, tmp_path):
    from torchrl_mpc.persistence import CheckpointStore

    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    # Publish after every update: on a busy machine the learner may make only one in the plants' 80 steps.
    every_update = [a for a in TINY_ASYNC if not a.startswith("async_learning.publish_every_updates")]
    run("train_async.py", f"run_dir={run_dir}", "online.total_steps=80", "async_learning.plants=2", *every_update,
        "async_learning.publish_every_updates=1")
    out = run_dir / "online" / "full_seed0"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runner"] == "async" and summary["online_steps"] >= 80
    assert summary["updates"] >= 1 and summary["publishes"] >= 1
    realtime = json.loads((out / "realtime.json").read_text())
    assert {"deadline_miss_pct", "achieved_utd", "mpc_plan_ms_p95", "staleness_updates_p50", "cpu_share"} <= set(realtime)
    assert realtime["achieved_utd"] <= 1.0 + 1e-9  # online.utd=1 caps the learner
    assert set(realtime["cpu_share"]) == {"learner", "plant0", "plant1"}
    plants = {row["plant"]: row for row in realtime["plants_table"]}
    assert set(plants) == {0, 1} and all(row["steps"] > 0 for row in plants.values())  # both plants fed it
    assert sum(row["steps"] for row in plants.values()) == summary["online_steps"]
    header = (out / "plants.csv").read_text().splitlines()[0].split(",")
    assert {"plant", "drops", "mpc_fraction", "misses_policy", "misses_mpc"} <= set(header)
    async_keys = CheckpointStore(out / "checkpoint").load().meta["replay"]["keys"]
    lockstep = with_tiny_inputs(tiny_run, tmp_path / "lockstep")
    run("train_online.py", f"run_dir={lockstep}", "online.total_steps=40", *TINY_TRAIN)
    lockstep_keys = CheckpointStore(lockstep / "online" / "full_seed0" / "checkpoint").load().meta["replay"]["keys"]
    assert async_keys == lockstep_keys


@pytest.mark.slow  # a local Ray instance and two plant actors start in tens of seconds on two cores
def test_two_plants_on_ray_feed_the_async_learner(tiny_run, tmp_path):
    pytest.importorskip("ray")
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    # utils.py reaches the Ray workers through train_async.py's runtime_env (the plant constructor uses it).
    run("train_async.py", f"run_dir={run_dir}", "online.total_steps=60", "async_learning.plants=2", *TINY_ASYNC,
        "async_learning.backend=ray", "async_learning.ray_plant_resources={num_cpus:1}")
    out = run_dir / "online" / "full_seed0"
    realtime = json.loads((out / "realtime.json").read_text())
    assert realtime["backend"] == "ray" and realtime["online_steps"] >= 60 and realtime["publishes"] >= 1
    plants = {row["plant"]: row for row in realtime["plants_table"]}
    assert set(plants) == {0, 1} and all(row["steps"] > 0 for row in plants.values())  # both plants fed it
    assert set(realtime["cpu_share"]) == {"learner", "plant0", "plant1"}  # all on this node


@pytest.mark.parametrize("overrides, message", [
    (["env.clock=lockstep"], "env.clock must be wall"),
    (["ablation=no_guidance"], "has no guidance"),
    (["async_learning.plants=0"], "async_learning.plants"),
    (["async_learning.backend=threads"], "async_learning.backend"),
    (["async_learning.ray_plant_resources={num_cpus:1}"], "async_learning.ray_plant_resources"),  # process plants
    (["async_learning.mpc_deadline=1.5"], "async_learning.mpc_deadline=1.5 is not allowed"),
])
def test_async_bad_settings_fail_before_any_work(tiny_run, tmp_path, overrides, message):
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    proc = run("train_async.py", f"run_dir={run_dir}", *TINY_ASYNC, *overrides, check=False)
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout
    assert not (run_dir / "online").exists() or not any((run_dir / "online").rglob("evaluations.csv"))


def _compose(run_dir, *overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(EXAMPLES / "config"), version_base="1.3"):
        return compose("train", overrides=[f"run_dir={run_dir}", *TINY_ASYNC, *overrides])


@pytest.mark.parametrize("preset, start_std, target_entropy", [(None, None, -16), ("paper", None, -16),
                                                                ("low_noise", 0.05, -32)])
def test_the_exploration_presets_set_the_online_std_and_entropy_target(tmp_path, preset, start_std, target_entropy):
    cfg = _compose(tmp_path, *([f"exploration={preset}"] if preset else []))
    assert cfg.online.start_std == start_std and cfg.sac.target_entropy == target_entropy
    # A command-line override still wins over the preset (the demo's scale sets online.start_std alone).
    assert _compose(tmp_path, "exploration=low_noise", "online.start_std=0.1").online.start_std == 0.1


def test_the_plants_mpc_plans_against_the_tick_unless_told_otherwise(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import train_async

    # A share of the wall-clock tick (0.1 s / time_scale), so a faster clock gets a shorter budget...
    share = _compose(tmp_path).async_learning.mpc_deadline
    assert train_async.plant_mpc_deadline_s(_compose(tmp_path)) == pytest.approx(share * 0.1 / 10)  # time_scale 10
    assert train_async.plant_mpc_deadline_s(_compose(tmp_path, "env.time_scale=1")) == pytest.approx(share * 0.1)
    # ... an explicit mpc.deadline_s wins, and null keeps the MPC's fixed budget.
    assert train_async.plant_mpc_deadline_s(_compose(tmp_path, "mpc.deadline_s=0.05")) == 0.05
    assert train_async.plant_mpc_deadline_s(_compose(tmp_path, "async_learning.mpc_deadline=null")) is None


def test_a_failing_learner_stops_the_plants_and_commits_its_checkpoint(tiny_run, tmp_path, monkeypatch):
    import multiprocessing

    from torchrl_mpc.persistence import CheckpointStore

    monkeypatch.syspath_prepend(str(EXAMPLES))
    import train_async
    import utils

    make_learner = utils.make_learner
    calls = {"n": 0}

    def failing_learner(cfg, *args, **kwargs):
        actor, loss = make_learner(cfg, *args, **kwargs)
        qvalue_loss = loss.qvalue_loss

        def fail_on_the_third(batch):
            calls["n"] += 1
            if calls["n"] == 3:
                raise RuntimeError("injected learner fault")
            return qvalue_loss(batch)

        loss.qvalue_loss = fail_on_the_third
        return actor, loss

    monkeypatch.setattr(utils, "make_learner", failing_learner)
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    # The fault comes with the third update; the total only bounds a run whose learner a busy machine starves.
    with pytest.raises(RuntimeError, match="injected learner fault"):
        train_async.train(_compose(run_dir, "online.total_steps=2000"))
    assert not multiprocessing.active_children()  # the plant processes were stopped
    generation = CheckpointStore(run_dir / "online" / "full_seed0" / "checkpoint").load()
    assert generation.meta["counters"]["updates"] == 2  # what the learner did before the fault, committed
    assert generation.meta["replay"]["length"] == generation.meta["counters"]["online_steps"] > 0


def test_a_plant_that_dies_stops_the_run_with_the_learner_checkpoint_consistent(tiny_run, tmp_path, monkeypatch):
    import os
    import signal

    from torchrl_mpc.persistence import CheckpointStore

    monkeypatch.syspath_prepend(str(EXAMPLES))
    import train_async

    from torchrl_mpc.trainers import asynchronous

    class DyingPlant(asynchronous.ScaffoldedCollector):
        def __iter__(self):
            for i, batch in enumerate(super().__iter__()):
                if i == 2:
                    os.kill(self.collector.procs[0].pid, signal.SIGKILL)
                yield batch

    monkeypatch.setattr(asynchronous, "ScaffoldedCollector", DyingPlant)
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    with pytest.raises(RuntimeError, match="a plant stopped"):
        train_async.train(_compose(run_dir, "online.total_steps=400"))
    generation = CheckpointStore(run_dir / "online" / "full_seed0" / "checkpoint").load()
    counters = generation.meta["counters"]
    assert 0 < counters["online_steps"] < 400
    assert generation.meta["replay"]["length"] == counters["online_steps"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_an_async_cuda_learner_without_cuda_fails_before_any_work(tiny_run, tmp_path):
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    proc = run("train_async.py", f"run_dir={run_dir}", *TINY_ASYNC, "learner.device=cuda", check=False)
    assert proc.returncode != 0 and "no usable CUDA device" in proc.stderr + proc.stdout
    assert not (run_dir / "online").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_an_async_cuda_learner_feeds_cpu_plants(tiny_run, tmp_path):
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    run("train_async.py", f"run_dir={run_dir}", "online.total_steps=40", *TINY_ASYNC, "learner.device=cuda")
    summary = json.loads((run_dir / "online" / "full_seed0" / "summary.json").read_text())
    assert summary["online_steps"] >= 40 and summary["updates"] >= 1 and summary["publishes"] >= 1
