"""The online learner and its two drivers (torchrl_mpc.trainers), on small hand-built batches and the real plant."""
from __future__ import annotations

import functools
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict

from torchrl_mpc.collectors import ChunkSchedule
from torchrl_mpc.data import MixedReplayBuffer
from torchrl_mpc.envs import make_env
from torchrl_mpc.keys import CONTROLLER_KEY, MPC, POLICY
from torchrl_mpc.modules import make_actor, make_allegro_mpc, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss
from torchrl_mpc.persistence import CheckpointStore
from torchrl_mpc.trainers import AsyncRunner, LockstepRunner, OnlineLearner, OnlineRun, check_fingerprint

OBS, ACT = 6, 3


def _learner(obs=OBS, act=ACT, seed=0, **kwargs) -> OnlineLearner:
    torch.manual_seed(seed)
    actor = make_actor(obs, act, num_cells=(16,))
    loss = EnsembleSACLoss(actor, make_critic(obs, act, num_cells=(16,), ensemble_size=4), target_entropy=-float(act))
    replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8, online_capacity=1000, min_online=8)
    settings = dict(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, utd=2, actor_every=2) | kwargs
    return OnlineLearner(actor, loss, replay, **settings)


def _batch(n=10, *, traj=0, controller=None, dropped=(), missed=(), intervened=()):
    """A collected batch as a TorchRL collector yields it (with keys the replay does not store)."""
    flags = {}
    for name, rows in (("dropped", dropped), ("deadline_missed", missed)):
        flag = torch.zeros(n, 1, dtype=torch.bool)
        flag[list(rows)] = True
        flags[name] = flag
    td = TensorDict({
        "observation": torch.randn(n, OBS), "action": torch.rand(n, ACT) * 2 - 1, "is_init": torch.zeros(n, 1, dtype=torch.bool),
        "loc": torch.randn(n, ACT), "step_count": torch.arange(n).reshape(n, 1),
        "collector": {"traj_ids": torch.full((n,), traj, dtype=torch.int64)},
        "next": {"observation": torch.randn(n, OBS), "reward": torch.randn(n, 1), "episode_reward": torch.randn(n, 1),
                 "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
                 "truncated": torch.zeros(n, 1, dtype=torch.bool), **flags},
    }, [n])
    if controller is not None:
        td.set(CONTROLLER_KEY, torch.as_tensor(controller, dtype=torch.int64))
    if intervened:
        shield = torch.zeros(n, dtype=torch.bool)
        shield[list(intervened)] = True
        td.set("shield_intervened", shield)
    return td


def test_recording_labels_the_batch_and_counts_drops_and_misses_per_controller():
    learner = _learner()
    controller = [POLICY] * 6 + [MPC] * 4
    stored = learner.record(_batch(controller=controller, dropped=[1, 7], missed=[0, 8, 9], intervened=[6]))
    c = learner.counters
    assert (c["online_steps"], c["drops"], c["mpc_drops"], c["mpc_steps"]) == (10, 2, 1, 4)
    assert (c["misses_policy"], c["misses_mpc"], c["shield_interventions"]) == (1, 2, 1)
    assert "loc" not in stored.keys() and "step_count" not in stored.keys()  # only the transition keys are stored
    assert stored[CONTROLLER_KEY].tolist() == controller and len(learner.replay) == 10
    learner.new_collector()  # a new collector numbers its trajectories from 0 again: ids stay unique
    second = learner.record(_batch(traj=0))
    assert second[CONTROLLER_KEY].tolist() == [POLICY] * 10  # no scaffold acted: the policy's steps
    assert second["episode_id"].unique().item() == stored["episode_id"].unique().item() + 1


def test_recording_counts_the_shields_interventions_by_the_signal_that_started_them():
    from torchrl_mpc.keys import SHIELD_CAUSE_KEY, SHIELD_CAUSES

    learner = _learner()
    batch = _batch(controller=[POLICY] * 4 + [MPC] * 6, intervened=[4, 6, 8])
    cause = torch.zeros(10, dtype=torch.int64)
    cause[[4, 6, 8]] = torch.tensor([SHIELD_CAUSES.index(c) for c in ("risk", "lookahead", "risk")])
    batch.set(SHIELD_CAUSE_KEY, cause)
    learner.record(batch)
    c = learner.counters
    assert c["shield_interventions"] == 3 and c["shield_predictor_interventions"] == 0
    assert (c["shield_risk_interventions"], c["shield_lookahead_interventions"]) == (2, 1)


def test_updates_train_the_critics_every_call_and_the_actor_every_actor_every_calls():
    learner = _learner(actor_every=3)
    learner.record(_batch(n=32))
    actor_before = [p.clone() for p in learner.actor.parameters()]
    critic_before = learner.loss.qvalue_network_params.clone()
    learner.update()
    learner.update()
    assert all(torch.equal(a, b) for a, b in zip(actor_before, learner.actor.parameters()))  # 2 < actor_every
    assert not all(torch.equal(a, b) for a, b in zip(critic_before.values(True, True),
                                                      learner.loss.qvalue_network_params.values(True, True)))
    losses = learner.update()
    assert set(losses) == {"loss_qvalue", "loss_actor", "loss_alpha", "alpha"}
    assert all(torch.isfinite(torch.tensor(v)) for v in losses.values())
    assert not all(torch.equal(a, b) for a, b in zip(actor_before, learner.actor.parameters()))
    assert (learner.counters["updates"], learner.counters["actor_updates"]) == (3, 1)


def test_learn_runs_utd_updates_per_step_once_the_replay_can_be_sampled():
    learner = _learner(utd=3)
    learner.record(_batch(n=4))  # min_online is 8: nothing to learn from yet
    learner.learn(4)
    assert learner.counters["updates"] == 0
    learner.record(_batch(n=6))
    learner.learn(6)
    assert learner.counters["updates"] == 18


def test_the_actor_warmup_ramps_the_learning_rate_per_actor_update():
    learner = _learner(actor_every=1, actor_warmup_updates=4, actor_lr=1e-3)
    learner.record(_batch(n=16))
    lrs = []
    for _ in range(5):
        lrs.append(learner.optimizers["actor"].param_groups[0]["lr"])
        learner.update()
    assert lrs == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3, 1e-3])


@pytest.mark.parametrize("bad, message", [
    (dict(actor_lr=0.0), "actor_lr=0.0 is not allowed"),
    (dict(utd=-1), "utd=-1 is not allowed"),
    (dict(actor_every=0), "actor_every=0 is not allowed"),
])
def test_bad_learner_settings_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        _learner(**bad)


def test_a_checkpoint_restores_the_learner_its_counters_replay_and_random_state(tmp_path):
    learner = _learner(actor_every=1)
    for traj in range(3):
        learner.record(_batch(n=12, traj=traj, dropped=[3]))
        learner.learn(12)
    store = CheckpointStore(tmp_path / "checkpoint")
    learner.save(store, fingerprint=dict(seed=0, online=dict(utd=2)))
    after_save = torch.rand(3)  # what the saved random state draws next

    other = _learner(seed=1, actor_every=1)
    other.restore(store.load(), fingerprint=dict(seed=0, online=dict(utd=2)))
    assert torch.equal(torch.rand(3), after_save)
    assert other.counters == learner.counters
    assert len(other.replay) == len(learner.replay) == 36
    for a, b in zip(learner.actor.parameters(), other.actor.parameters()):
        assert torch.equal(a, b)
    for key, value in learner.loss.state_dict().items():
        assert torch.equal(value, other.loss.state_dict()[key]), key
    assert other.optimizers["critic"].state_dict()["state"].keys() == learner.optimizers["critic"].state_dict()["state"].keys()
    # the restored learner goes on exactly as the original does
    torch.manual_seed(5)
    learner.update()
    torch.manual_seed(5)
    other.update()
    for a, b in zip(learner.actor.parameters(), other.actor.parameters()):
        assert torch.equal(a, b)

    with pytest.raises(ValueError, match="checkpoint was written with online"):
        _learner(actor_every=1).restore(store.load(), fingerprint=dict(seed=0, online=dict(utd=8)))


def test_retired_settings_load_at_their_retired_value_and_are_refused_otherwise():
    mine = {"online": {"utd": 8}}
    check_fingerprint({"online": {"utd": 8, "actor_delay_steps": 0}}, mine, "old", retired={"online": {"actor_delay_steps": 0}})
    with pytest.raises(ValueError, match="online.actor_delay_steps=1200, a setting this version no longer has"):
        check_fingerprint({"online": {"utd": 8, "actor_delay_steps": 1200}}, mine, "old",
                          retired={"online": {"actor_delay_steps": 0}})
    with pytest.raises(ValueError, match="checkpoint was written with online"):  # without the retired list: refused
        check_fingerprint({"online": {"utd": 8, "actor_delay_steps": 0}}, mine, "old")


# -- the drivers on the real plant -------------------------------------------------------------------
def _plant_learner(seed=0):
    torch.manual_seed(seed)
    actor = make_actor(60, 16, num_cells=(16,))
    loss = EnsembleSACLoss(actor, make_critic(60, 16, num_cells=(16,), ensemble_size=2), target_entropy=-16.0)
    replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=16, online_capacity=1000, min_online=16)
    return OnlineLearner(actor, loss, replay, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, utd=1)


def _evaluate(policy, *, online_step, drop_log=None):
    return dict(success_rate=0.0, evaluated_at=float(online_step))


def _tiny_mpc():
    return make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)


def _lockstep(out, total, seed=0):
    learner = _plant_learner(seed)
    store = CheckpointStore(out / "checkpoint")
    run = OnlineRun(learner, out, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint=dict(seed=seed),
                    resume_from=store.load() if store.exists() else None, total_steps=total)
    env = make_env("rotation", gap="nominal", seed=seed, max_episode_steps=30)
    runner = LockstepRunner(run, env, mpc=_tiny_mpc(), schedule=ChunkSchedule(p0=0.5, ramp_steps=30, chunk_length=5),
                            frames_per_batch=10, total_steps=total, seed=seed)
    return runner, runner.run()


def test_the_lockstep_driver_resumes_bit_for_bit(tmp_path):
    straight, summary = _lockstep(tmp_path / "straight", 40)
    _lockstep(tmp_path / "stopped", 20)
    resumed, resumed_summary = _lockstep(tmp_path / "stopped", 40)  # a rerun resumes from the 20-step checkpoint
    assert summary["online_steps"] == resumed_summary["online_steps"] == 40
    assert summary["mpc_steps"] == resumed_summary["mpc_steps"] > 0  # the MPC guided some chunks
    for a, b in zip(straight.run_.learner.actor.parameters(), resumed.run_.learner.actor.parameters()):
        assert torch.equal(a, b)
    rows = (tmp_path / "stopped" / "evaluations.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [0, 20, 40]  # one curve across the stop


def test_the_lockstep_driver_accepts_a_shield_as_the_acting_policy(tmp_path):
    from torchrl_mpc.modules import SafetyShield

    learner = _plant_learner()
    mpc = _tiny_mpc()
    run = OnlineRun(learner, tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={},
                    total_steps=20)
    shield = SafetyShield(learner.plant_actor, mpc, lookahead=2, chunk_length=2)
    runner = LockstepRunner(run, make_env("rotation", gap="nominal", seed=0), policy=shield, frames_per_batch=10,
                            total_steps=20)
    summary = runner.run()
    assert summary["online_steps"] == 20 and shield.stats["checks"] > 0
    assert summary["shield_interventions"] == shield.stats["interventions"]


def _async_plant(i):
    from torchrl_mpc.envs import PlantTag

    return make_env("rotation", gap="nominal", seed=100 + i, max_episode_steps=30).append_transform(PlantTag(i))


def test_the_async_driver_shares_the_learner_and_its_process_exits(tmp_path):
    # In a subprocess with a timeout: the run must finish and the interpreter exit (issue: it hung at exit in
    # TorchRL's weight-sync scheme before the collector and the scheme were shut down explicitly).
    script = textwrap.dedent(f"""
        import functools, json, pathlib, sys
        sys.path.insert(0, {str(__file__.rsplit('/', 1)[0])!r})
        from test_trainers import _async_plant, _evaluate, _plant_learner, _tiny_mpc
        from torchrl_mpc.collectors import ChunkSchedule
        from torchrl_mpc.trainers import AsyncRunner, OnlineRun
        out = pathlib.Path({str(tmp_path)!r})
        learner = _plant_learner()
        run = OnlineRun(learner, out, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={{}},
                        total_steps=40)
        summary = AsyncRunner(run, [functools.partial(_async_plant, i) for i in range(2)], mpc=_tiny_mpc(),
                              schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5), frames_per_batch=10,
                              total_steps=40, publish_every_updates=4).run()
        print(json.dumps(dict(steps=summary["online_steps"], updates=summary["updates"],
                              plants=[r["steps"] for r in summary["realtime"]["plants_table"]])))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json

    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["steps"] >= 40 and result["updates"] > 0
    assert all(steps > 0 for steps in result["plants"])  # both plants fed the one learner
    assert CheckpointStore(tmp_path / "checkpoint").load().meta["counters"]["online_steps"] == result["steps"]


def test_the_async_driver_refuses_bad_settings(tmp_path):
    run = OnlineRun(_plant_learner(), tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={})
    plants = [functools.partial(_async_plant, 0)]
    with pytest.raises(ValueError, match="at least one plant"):
        AsyncRunner(run, [], mpc=_tiny_mpc(), schedule=ChunkSchedule(), total_steps=10)
    with pytest.raises(ValueError, match="learner_nice=25 is not allowed"):
        AsyncRunner(run, plants, mpc=_tiny_mpc(), schedule=ChunkSchedule(), total_steps=10, learner_nice=25)
    with pytest.raises(ValueError, match="backend='threads' is not allowed"):
        AsyncRunner(run, plants, mpc=_tiny_mpc(), schedule=ChunkSchedule(), total_steps=10, backend="threads")
    with pytest.raises(ValueError, match="for backend='ray'"):  # Ray settings on process plants: a mistake, said so
        AsyncRunner(run, plants, mpc=_tiny_mpc(), schedule=ChunkSchedule(), total_steps=10,
                    ray_plant_resources={"num_cpus": 1})


def test_settings_introduced_since_a_checkpoint_resume_at_their_neutral_value():
    saved = {"mpc": {"horizon": 8}}
    check_fingerprint(saved, {"mpc": {"horizon": 8, "deadline_s": None}}, "old", introduced={"mpc": {"deadline_s": None}})
    with pytest.raises(ValueError, match="checkpoint was written with mpc"):  # this run sets it: not the old behaviour
        check_fingerprint(saved, {"mpc": {"horizon": 8, "deadline_s": 0.08}}, "old",
                          introduced={"mpc": {"deadline_s": None}})


def test_the_async_driver_says_when_the_learner_falls_behind_its_utd(tmp_path, capsys):
    learner = _learner(utd=2)
    learner.record(_batch(n=16))
    run = OnlineRun(learner, tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={})
    runner = AsyncRunner(run, [functools.partial(_async_plant, 0)], mpc=_tiny_mpc(), schedule=ChunkSchedule(),
                         total_steps=10, utd_warning=0.5)
    runner._check_utd(100, 50)  # 0.5 updates per step against a target of 2: starved
    assert "made 0.50 updates per collected step over online steps 0-100 (target 2" in capsys.readouterr().out
    runner._check_utd(200, 300)  # 2.5 per step since: fine
    assert capsys.readouterr().out == "" and learner.counters["utd_warnings"] == 1
    with pytest.raises(ValueError, match="utd_warning=1.5 is not allowed"):
        AsyncRunner(run, [functools.partial(_async_plant, 0)], mpc=_tiny_mpc(), schedule=ChunkSchedule(),
                    total_steps=10, utd_warning=1.5)


def test_introduced_settings_follow_nested_sections():
    saved = {"async_learning": {"async_learning": {"plants": 1}}}
    mine = {"async_learning": {"async_learning": {"plants": 1, "utd_warning": 0.5}}}
    check_fingerprint(saved, mine, "old", introduced={"async_learning": {"async_learning": {"utd_warning": 0.5}}})
    with pytest.raises(ValueError):
        check_fingerprint(saved, mine, "old")


def test_the_records_are_committed_with_the_checkpoint_and_restored_from_it(tmp_path):
    # A power cut after a checkpoint can leave the curve file shorter than the checkpoint counted (its rows never
    # reached the disk): the resume restores the rows from the generation instead of going on with a gap.
    _lockstep(tmp_path, 20)
    table = tmp_path / "evaluations.csv"
    full = table.read_text()
    generation = CheckpointStore(tmp_path / "checkpoint").load()
    assert generation.read_bytes("records/evaluations.csv") == table.read_bytes()
    table.write_bytes(table.read_bytes().splitlines(keepends=True)[0])  # the rows are lost
    _lockstep(tmp_path, 40)
    rows = table.read_text().splitlines()
    assert rows[: len(full.splitlines())] == full.splitlines()
    assert [int(r.split(",")[0]) for r in rows[1:]] == [0, 20, 40]
