"""Smoke runs of the rotation pipeline's stage scripts, as subprocesses with tiny sizes."""
import hashlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from example_runs import EXAMPLES, RESULTS, RESULTS_CONFIG, TINY_PPO, TINY_TRAIN, run, with_tiny_inputs


def test_every_stage_runs_and_writes_its_outputs(tiny_run):
    summary = json.loads((tiny_run / "mpc_data" / "summary.json").read_text())
    assert summary["trajectories"] == 1 and summary["successes"] == 1
    assert (tiny_run / "pretrain" / "learner.pt").exists()
    online = tiny_run / "online" / "full_seed0"
    rows = (online / "evaluations.csv").read_text().splitlines()
    assert rows[0].startswith("online_steps,online_minutes,wall_s") and len(rows) == 1 + 3  # steps 0, 20, 40
    assert json.loads((online / "summary.json").read_text())["online_steps"] == 40
    assert "policy" in json.loads((online / "final.json").read_text())
    snapshot = torch.load(online / "snapshot_step20.pt", weights_only=True)  # tiny scale: snapshot_steps=[20]
    assert snapshot["counters"]["online_steps"] == 20 and "actor" in snapshot
    assert (tiny_run / "curves.png").stat().st_size > 0


def test_training_and_the_consecutive_test_behind_the_safety_shield(tiny_run, tmp_path):
    run_dir = tmp_path / "shielded"
    run_dir.mkdir()
    for part in ("mpc_data", "pretrain"):
        shutil.copytree(tiny_run / part, run_dir / part)
    run("train_online.py", f"run_dir={run_dir}", "online.total_steps=40", *TINY_TRAIN, "shield.enabled=true",
        "shield.lookahead=2", "shield.chunk_length=3")
    rows = (run_dir / "online" / "full_seed0" / "evaluations.csv").read_text().splitlines()
    assert "shield_interventions" in rows[0].split(",") and len(rows) == 1 + 3  # steps 0, 20, 40
    run("evaluate.py", f"run_dir={run_dir}", "evaluate.episodes=1", "env.max_steps=10", "network.num_cells=[32,32]",
        "mpc.horizon=2", "mpc.num_samples=4", "mpc.num_elites=2", "evaluate.consecutive_rotations=1",
        "evaluate.consecutive_max_steps=20", "shield.enabled=true", "shield.lookahead=2")
    final = json.loads((run_dir / "online" / "full_seed0" / "final.json").read_text())
    shielded = final["consecutive_shield"]
    assert shielded["steps"] >= 1 and shielded["policy_steps"] + shielded["mpc_steps"] == shielded["steps"]
    assert shielded["decision_ms_p95"] >= shielded["decision_ms_p50"] > 0 and 0 <= shielded["intervention_rate"] <= 1
    assert final["consecutive"]["steps"] >= 1  # the same test without the shield ran first


@pytest.mark.parametrize("overrides, message", [
    (["shield.lookahead=0"], "lookahead must be a positive number"),
    (["shield.enabled=true"], "set evaluate.consecutive_rotations"),
    (["shield.drop_predictor=missing.pt"], "no drop predictor at"),
])
def test_bad_shield_settings_fail_before_any_test(tiny_run, overrides, message):
    extra = [] if "shield.enabled=true" in overrides else ["shield.enabled=true", "evaluate.consecutive_rotations=1"]
    proc = run("evaluate.py", f"run_dir={tiny_run}", "network.num_cells=[32,32]", *extra, *overrides, check=False)
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout


def test_fitting_a_drop_predictor_checks_its_settings_and_its_data(tiny_run, tmp_path):
    tiny = ["network.num_cells=[32,32]", "fit.steps_per_mode=200", "fit.episode_steps=100", "fit.iterations=5"]
    proc = run("fit_drop_predictor.py", f"run_dir={tmp_path}", *tiny, check=False)
    assert proc.returncode != 0 and "no checkpoint at" in proc.stderr + proc.stdout
    proc = run("fit_drop_predictor.py", f"run_dir={tiny_run}", *tiny, "fit.false_alarm_rate=1.5", check=False)
    assert proc.returncode != 0 and "fit.false_alarm_rate must lie in (0, 1)" in proc.stderr + proc.stdout
    # the tiny learner holds the prism through its rollouts: too few drops to learn from, said after collecting
    proc = run("fit_drop_predictor.py", f"run_dir={tiny_run}", *tiny, check=False)
    assert proc.returncode != 0 and "needs at least 4 episodes that drop" in proc.stderr + proc.stdout
    assert not (tiny_run / "online" / "full_seed0" / "drop_predictor.pt").exists()


def test_training_resumes_from_its_checkpoint(tiny_run):
    run("train_online.py", f"run_dir={tiny_run}", "online.total_steps=60", *TINY_TRAIN)
    online = tiny_run / "online" / "full_seed0"
    summary = json.loads((online / "summary.json").read_text())
    assert summary["online_steps"] == 60 and summary["updates"] == 60 and summary["actor_updates"] == 60
    steps = [int(line.split(",")[0]) for line in (online / "evaluations.csv").read_text().splitlines()[1:]]
    assert steps == [0, 20, 40, 60]  # one continuous curve across the stop
    header = (online / "eval_drops.csv").read_text().splitlines()[0]
    assert header.startswith("online_step,plant,episode_id,episode_step,controller")  # the evaluations' drop rows


def test_incompatible_checkpoint_is_refused(tiny_run):
    proc = run("train_online.py", f"run_dir={tiny_run}", "online.total_steps=80",
               *[a for a in TINY_TRAIN if not a.startswith("network")], check=False)
    assert proc.returncode != 0 and "checkpoint was written with network" in proc.stderr + proc.stdout


@pytest.mark.parametrize("overrides, message", [
    (["schedule.chunk_length=0"], "chunk_length"),
    (["schedule.p0=1.5"], "p0"),
    (["online.offline_ratio=1.0"], "offline_ratio"),
    (["snapshot_steps=[12025]"], "snapshot_steps"),
    (["env.continuous=true", "env.task=reorientation"], "env.continuous"),
    (["online.offline_ratio=abc"], "online.offline_ratio='abc' is not allowed: it must be a number in [0, 1)"),
    (["checkpoint_every_steps=0"], "checkpoint_every_steps=0 is not allowed: it must be an integer >= 1"),
    (["eval.every_steps=-1"], "eval.every_steps=-1 is not allowed"),
    (["checkpoint_every_steps=610"], "must be a multiple of online.frames_per_batch"),
    (["optim.actor_lr=0"], "optim.actor_lr=0 is not allowed: it must be a number > 0"),
])
def test_bad_settings_fail_before_any_work(tmp_path, overrides, message):
    proc = run("train_online.py", f"run_dir={tmp_path}", *overrides, check=False)
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout


def test_missing_mpc_dataset_is_a_clear_error(tmp_path):
    proc = run("train_online.py", f"run_dir={tmp_path}", "ablation=no_pretrain", check=False)
    assert proc.returncode != 0 and "collect_mpc_data.py" in proc.stderr + proc.stdout


def test_results_doc_is_generated_from_the_logged_runs(tiny_run, tmp_path):
    run("make_results.py", "--run-dir", str(tiny_run), "--root", str(tmp_path))
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert "| full_seed0 |" in doc and "7.4" in doc  # our row beside the paper's figure
    assert (tmp_path / "experiments" / "report" / "runs" / "runs" / "full_seed0" / "evaluations.csv").exists()
    assert (tmp_path / "docs" / "results" / "curves_runs.png").stat().st_size > 0
    # Regenerating from the copied files alone gives the same document.
    (tmp_path / "docs" / "results.md").unlink()
    run("make_results.py", "--from-committed", "--run-dir", str(tiny_run), "--root", str(tmp_path))
    assert (tmp_path / "docs" / "results.md").read_text() == doc


def test_the_committed_results_doc_is_what_the_committed_run_files_give():
    # The rebuild check: docs/results.md (and each drops.md) from experiments/report/ alone, byte for byte.
    proc = run("make_results.py", "--check", check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_the_fidelity_doc_is_what_the_committed_result_files_give():
    # docs/fidelity.md is generated from the calibration's and the report's committed files, never typed.
    script = Path(__file__).parents[1] / "experiments" / "plant_fidelity" / "fidelity_table.py"
    proc = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_a_long_test_that_ended_short_of_its_target_says_so_in_the_fidelity_table(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "experiments" / "plant_fidelity"))
    from fidelity_table import long_test

    done = dict(drops=0, rotations=1000, target_rotations=1000, speed_deg_s=55.0, steps=65000, stalls=0)
    assert long_test(done) == "0 drops in 1000 at 55.0 deg/s"
    short = dict(done, drops=5, rotations=4, speed_deg_s=0.4, steps=36000, stalls=57)
    assert long_test(short) == ("5 drops in 4 at 0.4 deg/s (ended after 36,000 steps, 1.0 simulated h, short of 1000; "
                                "57 stalls of 60 s without a rotation)")


def test_results_doc_reports_the_extended_evaluation_and_the_ppo_baseline(tiny_run, tmp_path):
    tiny_run = Path(shutil.copytree(tiny_run, tmp_path / "run"))  # a second seed is added below
    shutil.copytree(tiny_run / "online" / "full_seed0", tiny_run / "online" / "full_seed1")
    tiny = ["evaluate.checkpoint=snapshot_step20.pt", "env.max_steps=10", "network.num_cells=[32,32]"]
    run("evaluate.py", f"run_dir={tiny_run}", *tiny, "evaluate.output=extended.json", "evaluate.episodes=2",
        "evaluate.until_successes=1", "evaluate.mpc_episodes=1", "mpc.horizon=2", "mpc.num_samples=4", "mpc.num_elites=2")
    run("evaluate.py", f"run_dir={tiny_run}", "seed=1", *tiny, "evaluate.output=extended.json", "evaluate.episodes=1")
    for seed in (0, 1):
        run("evaluate.py", f"run_dir={tiny_run}", f"seed={seed}", *tiny, "evaluate.output=consecutive.json",
            "evaluate.episodes=1", "evaluate.consecutive_rotations=2", "evaluate.consecutive_max_steps=15")
    online = tiny_run / "online" / "full_seed0"
    assert json.loads((online / "extended.json").read_text())["checkpoint"] == "snapshot_step20.pt"
    assert json.loads((online / "consecutive.json").read_text())["consecutive"]["steps"] <= 15
    run("../ppo_baseline/train_ppo.py", f"run_dir={tmp_path / 'ppo'}", "ppo.total_frames=16", *TINY_PPO)
    config = tmp_path / "results.yaml"
    config.write_text(json.dumps(dict(
        experiments=dict(tiny=dict(run_dir=str(tiny_run), title="Tiny", commands=["run tiny"]),
                         # an experiment of some runs of a shared run_dir
                         tiny_one=dict(run_dir=str(tiny_run), runs=["full_seed1"], title="Tiny one", commands=[])),
        extended=dict(experiment="tiny", run="full_seed0", file="extended.json", command="evaluate tiny",
                      other_seeds=dict(runs=["full_seed1"], command="evaluate seed 1"),
                      consecutive=[dict(label="snapshot", file="consecutive.json", command="long test tiny"),
                                   dict(label="seed 1", experiment="tiny", run="full_seed1", file="consecutive.json",
                                        command="long 1")]),
        ppo=dict(run_dir=str(tmp_path / "ppo"), command="train ppo"),
    )))  # JSON is YAML
    run("make_results.py", "--config", str(config), "--root", str(tmp_path))
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert "## Extended evaluation" in doc and "| PPO sim-to-real (0.00M sim steps) | plant |" in doc
    assert "## Consecutive rotations" in doc and "| snapshot | " in doc and "20/28 at 31.5 deg/s" in doc
    assert "| learned policy (SAC + MPC scaffolding), full_seed1 | plant |" in doc and "| seed 1 | " in doc
    assert re.search(r"\| snapshot \|.*\| \d+ of \d+ \|\n", doc)  # failures before a run's first rotation
    assert (doc.index("run tiny") < doc.index("train ppo") < doc.index("evaluate tiny") < doc.index("evaluate seed 1")
            < doc.index("long test tiny") < doc.index("long 1"))
    copied = tmp_path / "experiments" / "report" / "runs"
    assert sorted(p.name for p in (copied / "tiny_one").glob("*_seed*")) == ["full_seed1"]
    assert sorted(p.name for p in (copied / "tiny").glob("*_seed*")) == ["full_seed0", "full_seed1"]
    assert "## Tiny one" in doc
    for png in ("curves_tiny.png", "ppo_training.png", "consecutive.png"):
        assert (tmp_path / "docs" / "results" / png).stat().st_size > 0


def test_ppo_baseline_trains_resumes_and_evaluates_in_sim_and_on_the_plant(tmp_path):
    run("../ppo_baseline/train_ppo.py", f"run_dir={tmp_path}", "ppo.total_frames=16", *TINY_PPO)
    run("../ppo_baseline/train_ppo.py", f"run_dir={tmp_path}", "ppo.total_frames=32", *TINY_PPO)
    final = json.loads((tmp_path / "final.json").read_text())
    assert final["training"]["frames"] == 32 and final["training"]["updates"] == 2
    for where in ("sim", "plant"):
        assert 1 <= final[where]["trials"] <= 2 and final[where]["eval_steps"] >= 1
    rows = (tmp_path / "training.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [16, 32]  # one curve across the stop


def test_ppo_bad_settings_fail_before_any_work(tmp_path):
    proc = run("../ppo_baseline/train_ppo.py", f"run_dir={tmp_path}", "evaluate.until_successes=50", check=False)
    assert proc.returncode != 0 and "until_successes" in proc.stderr + proc.stdout


def tiny_overrides(**extra):
    """The tiny scale of config/scales.yaml as stage:key=value overrides, plus ``extra[stage]``."""
    import yaml

    scales = yaml.safe_load((EXAMPLES / "config" / "scales.yaml").read_text())["tiny"]
    return [f"{stage}:{o}" for stage in scales for o in scales[stage] + extra.get(stage, [])]


@pytest.fixture(scope="module")
def tiny_reorientation(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reorientation")
    run("../reorientation/run_reorientation.py", "--run-dir", str(run_dir), *tiny_overrides(
        collect=["collect.max_minutes=null"], evaluate=["evaluate.until_successes=null", "evaluate.mpc_episodes=0"]))
    return run_dir


@pytest.fixture(scope="module")
def tiny_adaptation(tiny_run, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("adaptation")
    source = tiny_run / "online" / "full_seed0" / "checkpoint"
    run("../adaptation/run_adaptation.py", "--run-dir", str(run_dir), "--source", str(source), "--objects", "hex35",
        *[f"train:{o}" for o in TINY_TRAIN], "train:online.total_steps=20",
        *[f"evaluate:{o}" for o in ("evaluate.episodes=1", "evaluate.until_successes=1", "env.max_steps=10",
                                    "network.num_cells=[32,32]", "evaluate.consecutive_max_steps=10")])
    return run_dir, source


def test_a_bad_reorientation_tag_fails_before_any_work(tmp_path):
    proc = run("../reorientation/run_reorientation.py", "--run-dir", str(tmp_path), "--tag", "a/b", check=False)
    assert proc.returncode != 0 and "--tag 'a/b' is not allowed" in proc.stderr and not any(tmp_path.iterdir())


def test_reorientation_pipeline_runs_every_stage(tiny_reorientation):
    online = tiny_reorientation / "online" / "full_seed0"
    header = (online / "evaluations.csv").read_text().splitlines()[0].split(",")
    assert "heading_error_deg" in header and "rotation_speed_deg_s" not in header
    final = json.loads((online / "final.json").read_text())["policy"]
    assert final["trials"] == 1 and 0.0 <= final["heading_error_deg"] <= 180.0
    learner = torch.load(tiny_reorientation / "pretrain" / "learner.pt", weights_only=True)
    first_layer = next(v for k, v in learner["actor"].items() if k.endswith("weight"))
    assert first_layer.shape[-1] == 61  # the goal is in the observation
    dataset = json.loads((tiny_reorientation / "mpc_data" / "summary.json").read_text())
    assert "speed_deg_s" not in dataset and 0.0 <= dataset["final_heading_error_deg"] <= 180.0


def test_adaptation_starts_from_the_source_learner_without_offline_data(tiny_adaptation):
    run_dir, source = tiny_adaptation
    out = run_dir / "online" / "adapt_hex35_seed0"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["obj"] == "hex35" and summary["ablation"]["replay"] is False and summary["ablation"]["pretrain"] is False
    assert summary["init_checkpoint"] == str(source) and not (run_dir / "mpc_data").exists()
    assert {"transfer.json", "final.json", "evaluations.csv"} <= {p.name for p in out.iterdir()}
    assert json.loads((out / "final.json").read_text())["consecutive"]["target_rotations"] == 100


def test_results_doc_reports_adaptation_and_reorientation(tiny_run, tiny_adaptation, tiny_reorientation, tmp_path):
    # A second reorientation run of another setting in its own run_dir, named apart by --tag.
    tagged = Path(shutil.copytree(tiny_reorientation, tmp_path / "tagged", ignore=shutil.ignore_patterns("online")))
    run("../reorientation/run_reorientation.py", "--run-dir", str(tagged), "--tag", "other", *tiny_overrides(
        collect=["collect.max_minutes=null"], evaluate=["evaluate.until_successes=null", "evaluate.mpc_episodes=0"]))
    assert sorted(p.name for p in (tagged / "online").iterdir()) == ["full_other_seed0"]
    config = tmp_path / "results.yaml"
    config.write_text(json.dumps(dict(
        experiments=dict(tiny=dict(run_dir=str(tiny_run), title="Tiny", commands=[])),
        adaptation=dict(run_dir=str(tiny_adaptation[0]), command="adapt tiny"),
        reorientation=dict(run_dir=str(tiny_reorientation), command="reorient tiny",
                           also=[dict(run_dir=str(tagged), command="reorient other")]),
        extended=dict(experiment="tiny", run="full_seed0", file="none.json", command="-"),  # the targets table
    )))
    run("make_results.py", "--config", str(config), "--root", str(tmp_path))
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert "## Geometry adaptation" in doc and "| hex35 |" in doc and "51.0 -> 74.1" in doc
    assert "## Goal-conditioned reorientation" in doc and doc.count("| paper (learned policy) | 100/103 | 0.971 |") == 2
    copied = tmp_path / "experiments" / "report" / "reorientation"
    assert (copied / "full_seed0" / "final.json").exists() and (copied / "full_other_seed0" / "mpc_summary.json").exists()
    assert "MPC data of `full_other_seed0` (its own run_dir)" in doc and "reorient other" in doc
    target = next(line for line in doc.splitlines() if line.startswith("| reorientation: at least 97 % success"))
    assert re.search(r"\| best [\d.]+ % \(2 runs\) \|", target)  # the short cell counts both runs ...
    assert re.search(r"full_other_seed0: \d/1 \([\d.]+ %\); full_seed0: \d/1 \(", doc)  # ... the section names each
    for png in ("curves_adaptation.png", "curves_reorientation.png"):
        assert (tmp_path / "docs" / "results" / png).stat().st_size > 0



def test_pretraining_is_skipped_when_its_learner_exists(tiny_run):
    tiny = ["pretrain.bc_steps=20", "pretrain.sarsa_steps=20", "pretrain.batch_size=32", "network.num_cells=[32,32]"]
    proc = run("pretrain.py", f"run_dir={tiny_run}", *tiny)
    assert "pretraining skipped" in proc.stdout
    proc = run("pretrain.py", f"run_dir={tiny_run}", *tiny[:-1], "network.num_cells=[16,16]", check=False)
    assert proc.returncode != 0  # the setting that differs is named
    named = "written with network.num_cells=[32, 32], this run has network.num_cells=[16, 16]"
    assert named in proc.stderr + proc.stdout, proc.stderr


def test_pretraining_refines_a_saved_learner(tiny_run, tmp_path):
    """``pretrain.init_from`` starts from a saved learner (BC skipped with bc_steps=0: the actor is the file's) and
    fits its critics to this run's data; bad values fail before any work, and a fresh pretraining records no
    init_from, as before the setting existed."""
    from torchrl_mpc.persistence import load_learner_file

    tiny = ["pretrain.batch_size=32", "network.num_cells=[32,32]"]
    source = tiny_run / "pretrain" / "learner.pt"
    refined = ["pretrain.bc_steps=0", "pretrain.sarsa_steps=10", f"pretrain.init_from={source}",
               "pretrain_dir=pretrain_refined"]
    proc = run("pretrain.py", f"run_dir={tiny_run}", *tiny, *refined)
    assert f"pretraining starts from {source}" in proc.stdout
    before, after = load_learner_file(source), load_learner_file(tiny_run / "pretrain_refined" / "learner.pt")
    assert all(torch.equal(before["actor"][k], v) for k, v in after["actor"].items())  # no BC: the file's actor
    critic = [k for k in after["sac_loss"] if k.startswith("qvalue_network_params")]
    assert critic and any(not torch.equal(before["sac_loss"][k], after["sac_loss"][k]) for k in critic)
    assert after["settings"]["pretrain.init_from_sha256"] == hashlib.sha256(source.read_bytes()).hexdigest()
    assert not any(k.startswith("pretrain.init_from") for k in before["settings"])
    for bad, named in ((f"pretrain.init_from={tmp_path / 'none.pt'}", "is not a file"),
                       ("network.num_cells=[16,16]", "holds networks of")):
        proc = run("pretrain.py", f"run_dir={tiny_run}", *tiny, *refined, "pretrain_dir=pretrain_bad", bad,
                   "resume=false", check=False)
        assert proc.returncode != 0 and named in proc.stderr + proc.stdout, (bad, proc.stderr[-2000:])


def test_resuming_with_other_env_settings_is_refused(tiny_run):
    proc = run("train_online.py", f"run_dir={tiny_run}", "online.total_steps=80", *TINY_TRAIN, "env.continuous=true",
               check=False)
    assert proc.returncode != 0 and "checkpoint was written with env" in proc.stderr + proc.stdout


def test_a_resumed_table_drops_the_rows_logged_after_its_checkpoint(tmp_path):
    from torchrl_mpc.persistence import MetricsTable

    table = MetricsTable(tmp_path / "t.csv")
    for frames in (10, 20, 30):
        table.append(dict(frames=frames, value=frames / 10))
    MetricsTable(tmp_path / "t.csv", resume=True, keep_until=("frames", 20)).append(dict(frames=30, value=9.0))
    assert (tmp_path / "t.csv").read_text().splitlines() == ["frames,value", "10,1.0", "20,2.0", "30,9.0"]


@pytest.mark.parametrize("start_std, target_entropy", [(None, -16), (0.135, -16), (0.05, -32)])
def test_the_online_stage_starts_from_the_pretrained_std_or_from_start_std(monkeypatch, tmp_path, start_std,
                                                                           target_entropy):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from omegaconf import OmegaConf
    from tensordict import TensorDict
    from utils import fingerprint, make_learner, start_learner

    from torchrl_mpc.persistence import save_learner_state
    from torchrl_mpc.modules import set_constant_std

    cfg = OmegaConf.create(dict(seed=0, env=dict(task="rotation"), network=dict(num_cells=[32, 32], ensemble_size=2),
                                sac=dict(gamma=0.99, tau=0.01, alpha_init=0.05, target_entropy=-16, sub_sample_len=2),
                                ablation=dict(pretrain=False), online=dict(start_std=start_std),
                                init_checkpoint=str(tmp_path / "learner.pt")))
    pretrained, loss = make_learner(cfg)
    set_constant_std(pretrained, 0.3)
    save_learner_state(tmp_path / "learner.pt", actor=pretrained, sac_loss=loss, config=fingerprint(cfg))
    cfg.sac.target_entropy = target_entropy  # the online stage's own: a starting learner may differ there
    actor, sac_loss = make_learner(cfg)
    start_learner(cfg, tmp_path, actor, sac_loss)
    scale = actor(TensorDict({"observation": torch.randn(8, 60)}, [8]))["scale"]
    assert torch.allclose(scale, torch.full_like(scale, 0.3 if start_std is None else start_std))
    assert float(sac_loss.target_entropy) == target_entropy
    cfg.sac.gamma = 0.9  # what the critics learned does depend on it
    with pytest.raises(ValueError, match="checkpoint was written with sac"):
        start_learner(cfg, tmp_path, *make_learner(cfg))


def test_targets_table_is_computed_from_the_figures(monkeypatch):
    monkeypatch.syspath_prepend(str(RESULTS))
    from result_tables import readme_targets_lines, targets, targets_lines

    def figures(first, drops):
        return dict(first_5of5_min=first, drops_total=drops)

    grid = {"full_seed0": figures(2.0, 2), "full_seed1": figures(6.0, 3), "no_pretrain_seed0": figures(15.0, 20)}
    speeds = lambda v: dict(policy=dict(rotation_speed_deg_s=v))  # noqa: E731
    ext = dict(speeds(60.0), mpc=dict(rotation_speed_deg_s=10.0))
    long_test = {"a": dict(rotations=1000, drops=0, steps=36000),  # 1000 rotations in 3600 s: 100 deg/s
                 "b": dict(rotations=1000, drops=2, steps=60000, shield={}, intervention_rate=0.05)}
    safety = dict(cylinder={"adapt_cylinder55_seed0": dict(drops=9, successes=20, trials=20)},
                  reorientation={"full_seed0": dict(successes=100, trials=103, success_rate=100 / 103)})
    rows = targets({"grid": ("", grid)}, ext, {"full_seed1": speeds(40.0)}, long_test, safety=safety, ext_run="full_seed0")
    notes = {"speed_ratio": dict(limit="MPC too fast", why="Our MPC is faster than the paper's."),
             "consecutive": dict(limit="never shown", why="Never shown either.")}
    doc = "\n".join(targets_lines(rows, notes))
    assert "| first 5/5 of online learning, minute 0 not counted | 7.4 min | 4.0 min (2/2 seeds) | yes |  |" in doc
    assert "| 3 | 2.5 (2, 3) | yes |" in doc
    # A missed target: a short cell and its one-line limit in the table; the reasoning and every figure below it.
    assert "| 5.6x | 4.00x to 6.00x (1 of 2 seeds at 5x) | no | MPC too fast |" in doc
    assert "**learned policy at least 5x the MPC's speed over 20 rotations.** Our MPC is faster" in doc
    assert "Ours: full_seed0 6.00x, full_seed1 4.00x." in doc
    assert "| 0 drops | fewest 0 drops (1 learner) | yes |  |" in doc and "Never shown" not in doc  # met: no note
    assert "| fewest at 55 deg/s or more: 0 drops at 100.0 deg/s | yes |" in doc  # at most 5 drops at 55 deg/s or more
    assert "| - (no shield) | fewest 2 drops, at 60.0 deg/s (1 test) | no |" in doc  # the shield: 0 drops
    assert "| fewest 9 drops, 20/20 (1 run) | no |" in doc and "| best 97.1 % (1 run) | yes |" in doc
    assert "| full first, no_pretrain last | the same | yes |" in doc
    assert "Minute 0 is the pretrained learner's evaluation" in doc
    # The README's table: the same rows, claim / paper / ours / met.
    readme = readme_targets_lines(rows)
    assert readme[0] == "| claim | paper | ours | met |" and len(readme) == 2 + len(rows)
    assert "| learned policy at least 5x the MPC's speed over 20 rotations | 5.6x | 4.00x to 6.00x " in readme[2 + 2]
    grid["full_seed1"] = figures(None, 40)  # a seed that never reaches 5/5 fails the time target
    assert "| 2.0 min (1/2 seeds) | no |" in "\n".join(targets_lines(targets({"grid": ("", grid)}, None, {}, {})))
    # A second experiment (another setting) gets rows of its own, labelled, with its own note where one is given.
    low = {"full_seed0": figures(3.0, 1), "full_seed1": figures(5.0, 2)}
    doc = "\n".join(targets_lines(targets({"grid": ("paper", grid), "low": ("low noise", low)}, None, {}, {}),
                                   {"drops": dict(limit="noise", why="N."), "drops:low": dict(limit="other", why="O.")}))
    assert "| training drops in the 45-minute window, mean of seeds (paper) | 3 | 21.0 (2, 40) | no | noise |" in doc
    assert "| training drops in the 45-minute window, mean of seeds (low noise) | 3 | 1.5 (1, 2) | yes |  |" in doc
    assert "| first 5/5 of online learning, minute 0 not counted (low noise) | 7.4 min | 4.0 min" in doc
    # <experiment>/<ablation>: the window targets on another group of that experiment's runs.
    low["shielded_seed0"] = figures(4.0, 9)
    doc = "\n".join(targets_lines(targets({"low/shielded": ("behind the shield", low)}, None, {}, {})))
    assert "| training drops in the 45-minute window, mean of seeds (behind the shield) | 3 | 9.0 (9) | no |" in doc
    doc = "\n".join(targets_lines(targets({}, ext, {"full_seed1": speeds(40.0), "low/full_seed0": speeds(70.0)}, {})))
    assert "| 4.00x to 7.00x (2 of 3 seeds at 5x) | no |" in doc and "low/full_seed0 7.00x" in doc


def test_first_5of5_of_online_learning_does_not_count_minute_0(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(RESULTS))
    from result_tables import run_figures

    # Minute 0 is the pretrained learner's evaluation, before any online step: 5/5 there is not online learning's.
    (tmp_path / "evaluations.csv").write_text("online_minutes,success_rate,drops,rotation_speed_deg_s,wall_s\n"
                                              "0.0,1.0,0,90.0,0\n1.0,0.6,1,40.0,60\n2.0,1.0,2,80.0,120\n")
    f = run_figures(tmp_path)
    assert f["first_5of5_min"] == 2.0 and f["drops_at_first_5of5"] == 2


def test_a_target_note_needs_a_one_line_limit(monkeypatch, tmp_path):
    import yaml

    cfg = yaml.safe_load(RESULTS_CONFIG.read_text())
    cfg["target_notes"]["ordering"] = "a paragraph without its one-line limit"
    config = tmp_path / "results.yaml"
    config.write_text(yaml.safe_dump(cfg))
    proc = run("make_results.py", "--config", str(config), "--root", str(tmp_path / "out"), check=False)
    assert proc.returncode != 0 and "target_notes.ordering must be a mapping with limit" in proc.stderr
    cfg["target_notes"]["ordering"] = dict(limit="x" * 101, why="the reasoning")
    config.write_text(yaml.safe_dump(cfg))
    proc = run("make_results.py", "--config", str(config), "--root", str(tmp_path / "out"), check=False)
    assert proc.returncode != 0 and "limit must be one line of at most 100 characters" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_the_readme_results_table_is_written_between_its_markers(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(RESULTS))
    from make_results import README_BEGIN, README_END, write_readme_table
    from result_tables import Target

    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\n{README_BEGIN}\nstale\n{README_END}\n\nafter\n")
    write_readme_table(readme, [Target("drops", "drops", "3", "41.7", False)])
    assert readme.read_text() == (f"# x\n\n{README_BEGIN}\n| claim | paper | ours | met |\n|---|---|---|---|\n"
                                  f"| drops | 3 | 41.7 | no |\n{README_END}\n\nafter\n")
    readme.write_text("# no markers\n")
    with pytest.raises(SystemExit, match="expected one results table between the lines"):
        write_readme_table(readme, [])


def test_the_shield_table_says_which_fallback_took_over_and_who_dropped(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES.parent / "results"))
    from result_tables import shield_lines

    def test(fallback=None, by=None, drop_radius=None, predictor=None):
        shield = dict(lookahead=10, chunk_length=10, drop_radius=drop_radius, drop_predictor=predictor,
                      **({"fallback": fallback} if fallback else {}))
        return dict(shield=shield, rotations=1000, target_rotations=1000, drops=3, steps=60000,
                    rotation_durations_s=[6.0] * 1000, interventions=50, intervention_rate=0.01, mpc_share=0.1,
                    decision_ms_p50=10.0, decision_ms_p95=50.0, decision_ms_max=90.0,
                    **({"drops_by_controller": by} if by else {}))

    learned = test("safer", {"policy": 0, "mpc": 1, "hold": 0}, predictor="drop_predictor.pt")
    learned.update(predictor_interventions=20, drop_predictor_report=dict(
        run="learned_seed0", rollouts={"deterministic": dict(steps=100, drops=3), "sampled": dict(steps=100, drops=5)},
        seed_offset=50000,
        roc_auc=0.97, horizon=10, false_alarm_rate=0.005, held_out_drops=4, warned_ahead={"5": 0.75, "10": 0.5}))
    doc = "\n".join(shield_lines({"old": test(), "mpc": test("mpc", {"policy": 1, "mpc": 2}),
                                  "hold": test("hold", {"policy": 0, "mpc": 1, "hold": 2}, 0.08), "learned": learned,
                                  "learned again": dict(learned)}))
    assert "| old | 10; 0.10 | twin | mpc | 10 | 1000 of 1000 | 3 | - |" in doc  # before fallbacks and drop logging
    assert "| mpc | 10; 0.10 | twin | mpc | 10 | 1000 of 1000 | 3 | 1 / 2 / 0 |" in doc
    assert "| hold | 10; 0.08 | twin | hold | 10 | 1000 of 1000 | 3 | 0 / 1 / 2 |" in doc
    assert "| learned | 10; 0.10 | twin + drop predictor | safer | 10 | 1000 of 1000 | 3 | 0 / 1 / 0 |" in doc
    assert "| 50 (1.0 %; 20) |" in doc and "| 50 (1.0 %) |" in doc
    assert ("The drop predictor of learned_seed0: fitted by `examples/rotation/fit_drop_predictor.py` on 200 plant steps"
            in doc and "8 drops" in doc and "ROC AUC 0.970" in doc and "of 4 held-out drops 75 % warned" in doc)
    assert doc.count("The drop predictor of") == 1  # the tests that share a predictor report it once


def test_the_demo_writes_its_plot_report_and_video(tiny_run):
    report = (tiny_run / "report.md").read_text()
    assert "| learned policy |" in report and "| MPC (CEM on the twin) |" in report
    assert "![training curves](curves.png)" in report and "(final_policy.mp4)" in report
    assert (tiny_run / "curves.png").stat().st_size > 0 and (tiny_run / "final_policy.mp4").stat().st_size > 0
    final = json.loads((tiny_run / "online" / "full_seed0" / "final.json").read_text())
    video = final["video"]
    assert video["steps"] == 3 and video["frame_size"] == [480, 640]  # tiny scale: a few frames only
    assert video["episodes"] == 1 + video["drops"] and video["rotations"] == 0  # 0.3 s is too short for a turn
    said = f"({video['sim_time_s']:.0f} s (3 steps) of the policy alone: {video['rotations']} full rotation"
    assert said in report and "![evenly spaced frames of final_policy.mp4](final_policy_strip.png)" in report
    from PIL import Image

    strip = np.asarray(Image.open(tiny_run / "final_policy_strip.png"))  # all 4 frames (3 steps), half size
    assert strip.shape == (240, 4 * 320 + 3 * 4, 3) and strip.mean() > 40


@pytest.mark.parametrize("override, message", [
    ("evaluate.video_size=[600,800]", "evaluate.video_size=[600, 800] is not allowed: it must be [height, width]"),
    ("evaluate.video_strip_frames=-1", "evaluate.video_strip_frames=-1 is not allowed"),
])
def test_bad_video_settings_fail_before_any_test(tmp_path, override, message):
    proc = run("evaluate.py", f"run_dir={tmp_path}", "evaluate.video=v.mp4", override, check=False)  # no run needed
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout


def test_the_main_job_is_the_small_scale_from_the_shipped_learner(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import hashlib

    from run_all import PRETRAINED, build_parser, install_pretrained, load_scales

    scales = load_scales()
    assert build_parser(scales).get_default("scale") == "small" and "small" in scales
    # The demo collects at a low std (the plant drops the object under the paper's 0.3: experiments/collapse).
    assert "online.start_std=0.05" in scales["small"]["train"] and "online.total_steps=2400" in scales["small"]["train"]
    meta = json.loads((PRETRAINED / f"{scales['small']['start_from']}.json").read_text())
    shipped = PRETRAINED / meta["file"]
    assert shipped.stat().st_size <= 10 * 2**20 and hashlib.sha256(shipped.read_bytes()).hexdigest() == meta["sha256"]
    install_pretrained(scales["small"]["start_from"], tmp_path)
    learner = torch.load(tmp_path / "learner.pt", weights_only=True)
    assert {"actor", "sac_loss", "config"} <= set(learner) and learner["config"]["network"]["num_cells"] == [256, 256]
    fake = tmp_path / "pretrained"
    fake.mkdir()
    (fake / "x.json").write_text(json.dumps(dict(meta, file="x.pt")))
    (fake / "x.pt").write_bytes(b"not the shipped learner")
    monkeypatch.setattr("run_all.PRETRAINED", fake)
    with pytest.raises(SystemExit, match="damaged or was changed"):
        install_pretrained("x", tmp_path / "other")


@pytest.mark.parametrize("override", ["+train:online.utdd=3", "train:+online.utdd=3", "+seeed=1"])
def test_the_main_job_refuses_added_keys_before_any_stage(tmp_path, override):
    proc = run("run_all.py", "--scale", "tiny", "--run-dir", str(tmp_path / "r"), override, check=False)
    assert proc.returncode != 0 and "set existing keys without '+'" in proc.stderr
    assert not (tmp_path / "r" / "mpc_data").exists()


def test_a_stage_in_the_main_jobs_process_is_the_scripts_run(tmp_path, monkeypatch):
    # run_all.py composes each stage's config as its command line would: a bad value fails with the script's error
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from run_all import run_stage

    with pytest.raises(ValueError, match="online.utd"):
        run_stage("train_online.py", "train", [f"run_dir={tmp_path}", "online.utd=-1"])
    assert not (tmp_path / "online").exists()


def test_without_mpc_episodes_the_mpc_level_comes_from_its_own_collection(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.syspath_prepend(str(EXAMPLES.parent / "results"))
    from plots import mpc_level
    from run_all import mpc_reference

    evaluated = dict(mpc=dict(successes=2, trials=2, success_rate=1.0, rotation_speed_deg_s=30.0), mpc_decision_ms=45.0)
    assert mpc_reference(tmp_path, evaluated) == (evaluated["mpc"], 45.0)  # MPC episodes ran: they are the level
    assert mpc_reference(tmp_path, {}) == ({}, pytest.approx(float("nan"), nan_ok=True))  # neither: no MPC row
    (tmp_path / "mpc_data").mkdir()
    collection = dict(trajectories=5, attempts=6, successes=5, drops=1, speed_deg_s=25.0, plan_ms_p50=40.0)
    (tmp_path / "mpc_data" / "summary.json").write_text(json.dumps(collection))
    mpc, ms = mpc_reference(tmp_path, {})
    assert mpc == dict(successes=5, trials=6, success_rate=5 / 6, rotation_speed_deg_s=25.0, eval_drops=1,
                       source="collection") and ms == 40.0
    assert mpc_level(tmp_path / "mpc_data" / "summary.json") == dict(
        label="MPC", note="its collection", success_rate=5 / 6, rotation_speed_deg_s=25.0)


def test_the_curves_cli_writes_only_where_it_is_told(tiny_run, tmp_path):
    # examples/results/plots.py RUN_DIR --out FILE: the figure at FILE, with the MPC's level, and nothing else
    before = (tiny_run / "curves.png").read_bytes()
    proc = run("plots.py", str(tiny_run), "--out", str(tmp_path / "c.png"), "--reference",
               str(tiny_run / "mpc_data" / "summary.json"))
    assert proc.stdout.strip().splitlines() == [str(tmp_path / "c.png")] and (tmp_path / "c.png").stat().st_size > 0
    assert (tiny_run / "curves.png").read_bytes() == before


def test_the_report_names_the_runs_own_overrides_beside_the_scales(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from run_all import load_scales, settings_line

    import doctest

    import run_all

    assert doctest.testmod(run_all).failed == 0  # settings_line's Examples run as written
    plain = settings_line("small", [])
    assert " ".join(load_scales()["small"]["train"]) in plain and "own overrides" not in plain
    assert settings_line("small", ["env.gap=hardware-v2", "train:online.total_steps=6000"]).endswith(
        "this run's own overrides, applied after them: `env.gap=hardware-v2 train:online.total_steps=6000`.")


def test_the_report_states_the_starting_learners_level_beside_the_later_ones(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from run_all import learning_lines

    header = "online_minutes,success_rate,successes,trials,rotation_speed_deg_s\n"
    (tmp_path / "evaluations.csv").write_text(header + "0.0,0.333,1,3,10.1\n1.0,1.0,3,3,40.8\n2.0,0.667,2,3,\n3.0,0.0,0,3,0.0\n")
    [line, _] = learning_lines(tmp_path)
    assert "1/3 successes at 10.1 deg/s at minute 0" in line
    assert "0/3 successes at the last evaluation (minute 3)" in line  # no successful episode: no speed
    assert "best later evaluation 3/3 successes at 40.8 deg/s (minute 1)" in line
    (tmp_path / "evaluations.csv").write_text(header + "1.0,1.0,3,3,40.8\n")
    assert learning_lines(tmp_path) == []  # no minute-0 evaluation: nothing to compare with


def test_the_report_says_when_the_best_evaluations_learner_was_deployed(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from run_all import deployed_lines

    assert deployed_lines(tmp_path, dict(checkpoint="checkpoint")) == []  # the last learner: nothing to add
    best = dict(online_step=1800, online_minutes=3.0, scores=dict(success_rate=1.0, rotation_speed_deg_s=71.5))
    (tmp_path / "best.json").write_text(json.dumps(best))
    [line, _] = deployed_lines(tmp_path, dict(checkpoint="best.pt"))
    assert "online minute 3's: success_rate 1, rotation_speed_deg_s 71.5" in line and "not necessarily its last" in line
    (tmp_path / "best.json").write_text(json.dumps(dict(best, online_step=0, online_minutes=0.0)))
    assert "the starting learner's" in deployed_lines(tmp_path, dict(checkpoint="best.pt"))[0]


def test_keep_best_keeps_the_best_evaluations_learner_and_evaluate_deploys_it(tiny_run, tmp_path):
    import csv

    run_dir = with_tiny_inputs(tiny_run, tmp_path / "r")
    run("train_online.py", f"run_dir={run_dir}", "online.total_steps=40", *TINY_TRAIN, "eval.keep_best=true")
    online = run_dir / "online" / "full_seed0"
    rows = list(csv.DictReader((online / "evaluations.csv").open()))
    ranked = [(float(r["success_rate"]), float(r["rotation_speed_deg_s"] or "nan")) for r in rows]
    ranked = [tuple(-float("inf") if v != v else v for v in r) for r in ranked]
    expected = int(rows[ranked.index(max(ranked))]["online_steps"])  # the first of the highest
    best = json.loads((online / "best.json").read_text())
    assert best["online_step"] == expected and torch.load(online / "best.pt", weights_only=True)["best"] == dict(
        online_step=expected, scores=best["scores"], ranked_by=["success_rate", "rotation_speed_deg_s"])
    run("evaluate.py", f"run_dir={run_dir}", "network.num_cells=[32,32]", "evaluate.episodes=1", "env.max_steps=10",
        "evaluate.checkpoint=best.pt")
    assert json.loads((online / "final.json").read_text())["checkpoint"] == "best.pt"


def test_keep_best_must_be_a_bool(tmp_path):
    proc = run("train_online.py", f"run_dir={tmp_path}", "eval.keep_best=3", check=False)
    assert proc.returncode != 0 and "eval.keep_best=3 is not allowed: it must be true or false" in proc.stderr + proc.stdout
    assert not (tmp_path / "online").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_a_cuda_learner_without_cuda_fails_before_any_work(tmp_path):
    proc = run("train_online.py", f"run_dir={tmp_path}", "learner.device=cuda", check=False)
    assert proc.returncode != 0 and "no usable CUDA device" in proc.stderr + proc.stdout
    assert not (tmp_path / "online").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_cuda_learner_trains_and_resumes(tiny_run, tmp_path):
    shutil.copytree(tiny_run / "mpc_data", tmp_path / "mpc_data")
    shutil.copytree(tiny_run / "pretrain", tmp_path / "pretrain")
    for total in (40, 60):
        run("train_online.py", f"run_dir={tmp_path}", f"online.total_steps={total}", "learner.device=cuda", *TINY_TRAIN)
    summary = json.loads((tmp_path / "online" / "full_seed0" / "summary.json").read_text())
    assert summary["online_steps"] == 60 and summary["updates"] == 60


@pytest.mark.parametrize("change, message", [
    (lambda c: c["hypotheses"].update(shield="a note indented one level too far"), "['shield'] in hypotheses"),
    (lambda c: c["target_notes"].update(drop="misspelt"), "['drop'] in target_notes"),
    (lambda c: c["target_notes"].update({"drops:nowhere": "no such experiment"}), "['nowhere'] in target_notes"),
    (lambda c: c["experiments"]["grid_utd2"].update(run="full_seed0"), "['run'] in experiments.grid_utd2"),
])
def test_a_results_config_with_an_unknown_key_fails_before_any_copy(tmp_path, change, message):
    import yaml

    cfg = yaml.safe_load(RESULTS_CONFIG.read_text())
    change(cfg)
    config = tmp_path / "results.yaml"
    config.write_text(yaml.safe_dump(cfg))
    proc = run("make_results.py", "--config", str(config), "--root", str(tmp_path / "out"), check=False)
    assert proc.returncode != 0 and message in proc.stderr and not (tmp_path / "out").exists()


def test_the_shipped_results_config_is_well_formed(monkeypatch):
    import yaml

    monkeypatch.syspath_prepend(str(RESULTS))
    from make_results import check_config

    check_config(yaml.safe_load(RESULTS_CONFIG.read_text()))  # raises SystemExit otherwise


def test_the_drop_report_groups_scripted_drops(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(RESULTS))
    from drop_report import report

    from torchrl_mpc.persistence.drop_log import DROP_FIELDS

    fields = ("online_step", "controller", "steps_since_mpc", "speed_deg_s_1s", "psi_deg", "episode_step",
              "rotations", "tip_contacts")
    assert set(fields) <= set(DROP_FIELDS)  # the columns the report reads are the ones DropLog writes
    drops = [(10, "policy", 10, 80.0, 310.0, 30, 10, 3), (20, "mpc", 0, -5.0, 20.0, 40, 2, 2),
             (30, "policy", 50, 130.0, 350.0, 60, 2, 4)]
    with (tmp_path / "drops.csv").open("w") as f:
        f.write(",".join(fields) + "\n" + "".join(",".join(map(str, d)) + "\n" for d in drops))
    (tmp_path / "summary.json").write_text(json.dumps(dict(online_steps=1000, mpc_steps=200)))
    text = report([tmp_path])
    assert "3 training drops." in text and "policy 2.50 (2 in 800 steps), MPC 5.00 (1 in 200 steps)" in text
    psi = text.split("### Rotation reached")[1].split("###")[0]
    assert "| 300-360 | 2 | 67% |" in psi and "| 0-60 | 1 | 33% |" in psi
    assert "| < 0 | 1 | 33% |" in text.split("### Rotation speed")[1].split("###")[0]
    rotations = text.split("### Full rotations")[1].split("###")[0]
    assert rotations.index("| 2 | 2 | 67% |") < rotations.index("| 10 | 1 | 33% |")  # in numeric order
    # a run still going (no summary.json) adds its drops to the groups but not to the rates
    going = tmp_path / "going"
    going.mkdir()
    (going / "drops.csv").write_text(",".join(fields) + "\n" + ",".join(map(str, drops[0])) + "\n")
    both = report([tmp_path, going])
    assert "4 training drops." in both and "policy 2.50 (2 in 800 steps)" in both
    assert "without going (no summary.json: not finished)." in both


@pytest.mark.parametrize("overrides, message", [
    (["+chekpoint_every_steps=5"], "adds a key that config/train.yaml does not have: chekpoint_every_steps "
                                   "(did you mean checkpoint_every_steps?)"),
    (["+online.foo=1"], "adds a key that config/train.yaml does not have: online.foo"),
    (["run_name=nan"], "run_name=nan is not allowed"),
    (["env.task=foo"], "env.task='foo' is not allowed: it must be one of"),
    (["env.gap=hardware"], "env.gap='hardware' is not allowed"),
    (["online.total_steps=30", "online.frames_per_batch=20"], "online.total_steps (30) must be a multiple"),
])
def test_settings_a_user_mistypes_are_refused_before_any_file_is_written(tmp_path, overrides, message):
    proc = run("train_online.py", f"run_dir={tmp_path}", *overrides, check=False)
    assert proc.returncode != 0 and message in proc.stderr + proc.stdout
    assert not (tmp_path / "online").exists()


def test_a_total_below_the_checkpoint_is_refused_and_changes_nothing(tiny_run, tmp_path):
    run_dir = with_tiny_inputs(tiny_run, tmp_path)
    run("train_online.py", f"run_dir={run_dir}", "online.total_steps=40", *TINY_TRAIN)
    table = run_dir / "online" / "full_seed0" / "evaluations.csv"
    before = table.read_text()
    proc = run("train_online.py", f"run_dir={run_dir}", "online.total_steps=20", *TINY_TRAIN, check=False)
    assert proc.returncode != 0 and "is at 40 online steps, past this run's total of 20" in proc.stderr + proc.stdout
    assert table.read_text() == before
