"""OnlineRun(keep_best=...): the learner of the best periodic evaluation is kept, crash-safely, as best.pt."""
from __future__ import annotations

import json
import math

import pytest
import torch

from torchrl_mpc.data import MixedReplayBuffer
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss
from torchrl_mpc.persistence import CheckpointStore, load_learner_state
from torchrl_mpc.trainers import OnlineLearner, OnlineRun

KEYS = ("success_rate", "rotation_speed_deg_s")


def _learner() -> OnlineLearner:
    torch.manual_seed(0)
    actor = make_actor(4, 2, num_cells=(8,))
    loss = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(8,), ensemble_size=2), target_entropy=-2.0)
    return OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8),
                         actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4)


class Scripted:
    """An evaluation that returns the next of ``scores`` (success, speed) and marks the actor with its index."""

    def __init__(self, learner, scores):
        self.learner, self.scores, self.calls = learner, list(scores), 0

    def __call__(self, policy, **kwargs):
        success, speed = self.scores[self.calls]
        self.calls += 1
        return dict(success_rate=success, rotation_speed_deg_s=speed)

    def mark(self, value: float) -> None:  # a learner that differs from the last one evaluated
        with torch.no_grad():
            next(self.learner.actor.parameters()).fill_(value)


def _run(tmp_path, learner, evaluate, **kwargs) -> OnlineRun:
    return OnlineRun(learner, tmp_path, evaluate=evaluate, eval_every=10, checkpoint_every=10, fingerprint={"seed": 0},
                     keep_best=KEYS, **kwargs)


def _saved_mark(path) -> float:
    actor = make_actor(4, 2, num_cells=(8,))
    rest = load_learner_state(path, actor=actor)
    return next(actor.parameters()).flatten()[0].item(), rest["best"]


def _evaluate_at(run, evaluate, step, mark):
    evaluate.mark(mark)
    run.evaluate(at=step)  # as a driver calls it at that step (the counters' steps stay: no batch is recorded)


def test_the_best_evaluation_is_kept_ranked_by_success_then_speed_ties_and_nan_losing(tmp_path):
    learner = _learner()
    scores = [(0.4, 20.0), (1.0, 15.0), (1.0, 30.0), (1.0, 30.0), (math.nan, 99.0), (0.6, 80.0)]
    evaluate = Scripted(learner, scores)
    run = _run(tmp_path, learner, evaluate)
    evaluate.mark(0.0)
    run.begin()  # minute 0: the first best
    assert run.best == dict(online_step=0, scores=dict(success_rate=0.4, rotation_speed_deg_s=20.0))
    for i in range(1, len(scores)):
        _evaluate_at(run, evaluate, 10 * i, float(i))
    # success first (1.0 beats 0.6 at 80 deg/s), then speed (30 beats 15), the earlier of a tie, NaN lowest
    assert run.best["online_step"] == 20
    mark, best = _saved_mark(tmp_path / "best.pt")
    assert mark == 2.0 and best["online_step"] == 20 and best["ranked_by"] == list(KEYS)
    assert json.loads((tmp_path / "best.json").read_text())["online_step"] == 20


def test_a_resumed_run_keeps_the_best_of_the_timeline_it_resumes(tmp_path):
    learner = _learner()
    evaluate = Scripted(learner, [(0.2, 10.0), (0.6, 10.0), (1.0, 50.0)])
    run = _run(tmp_path, learner, evaluate)
    evaluate.mark(0.0)
    run.begin()
    _evaluate_at(run, evaluate, 10, 1.0)
    run.checkpoint()  # the generation holds step 10's learner as the best
    _evaluate_at(run, evaluate, 20, 2.0)  # a better one, then the run stops before its next checkpoint
    assert _saved_mark(tmp_path / "best.pt")[0] == 2.0
    resumed = _run(tmp_path, _learner(), Scripted(None, []), resume_from=CheckpointStore(tmp_path / "checkpoint").load())
    resumed.begin()
    assert resumed.best["online_step"] == 10
    mark, best = _saved_mark(tmp_path / "best.pt")
    assert mark == 1.0 and best["online_step"] == 10  # step 20's file belonged to the lost timeline
    assert json.loads((tmp_path / "best.json").read_text())["online_step"] == 10


def test_a_resume_from_before_any_best_removes_a_later_timelines_file(tmp_path):
    learner = _learner()
    run = _run(tmp_path, learner, Scripted(learner, [(0.5, 10.0)]))
    run.begin()  # its first generation is committed before minute 0's evaluation: it holds no best
    assert (tmp_path / "best.pt").exists()

    def plant_lost(policy, **kwargs):
        raise RuntimeError("plant lost")

    resumed = _run(tmp_path, _learner(), plant_lost, resume_from=CheckpointStore(tmp_path / "checkpoint").load())
    with pytest.raises(RuntimeError, match="plant lost"):  # minute 0 is rerun, and fails this time
        resumed.begin()
    assert resumed.best is None and not (tmp_path / "best.pt").exists() and not (tmp_path / "best.json").exists()


def test_a_resume_with_another_ranking_is_refused(tmp_path):
    learner = _learner()
    run = _run(tmp_path, learner, Scripted(learner, [(0.5, 10.0)]))
    run.begin()
    run.checkpoint()
    store = CheckpointStore(tmp_path / "checkpoint")
    other = OnlineRun(_learner(), tmp_path, evaluate=Scripted(None, []), eval_every=10, checkpoint_every=10,
                      fingerprint={"seed": 0}, keep_best=("rotation_speed_deg_s",), resume_from=store.load())
    with pytest.raises(ValueError, match="resume with the same keep_best"):
        other.begin()
    none = OnlineRun(_learner(), tmp_path, evaluate=Scripted(None, []), eval_every=10, checkpoint_every=10,
                     fingerprint={"seed": 0}, resume_from=store.load())
    with pytest.raises(ValueError, match="this run has no keep_best"):
        none.begin()


def test_bad_keep_best_and_a_metric_the_evaluation_lacks_are_refused(tmp_path):
    learner = _learner()
    with pytest.raises(ValueError, match="keep_best='success_rate' is not allowed"):
        OnlineRun(learner, tmp_path, evaluate=lambda p, **k: {}, eval_every=10, checkpoint_every=10, fingerprint={},
                  keep_best="success_rate")
    run = OnlineRun(learner, tmp_path, evaluate=lambda p, **k: {"success_rate": 1.0}, eval_every=10,
                    checkpoint_every=10, fingerprint={}, keep_best=KEYS)
    with pytest.raises(KeyError, match="rotation_speed_deg_s"):
        run.begin()
