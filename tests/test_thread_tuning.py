"""Picking the learner's thread count by timing (torchrl_mpc.trainers.thread_tuning) and the lockstep driver's use of it."""
from __future__ import annotations

import time
from types import SimpleNamespace

import pytest
import torch

from torchrl_mpc.collectors import ChunkSchedule
from torchrl_mpc.envs import make_env
from torchrl_mpc.persistence import CheckpointStore
from torchrl_mpc.trainers import LockstepRunner, OnlineRun, ThreadTuner
from torchrl_mpc.trainers import thread_tuning
from torchrl_mpc.trainers.thread_tuning import critic_update_workload, default_thread_candidates, fastest_num_threads

from test_trainers import _batch, _evaluate, _learner, _plant_learner, _tiny_mpc


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _sleeper(ms_by_threads):
    """A workload that takes ms_by_threads[torch.get_num_threads()] milliseconds."""
    return lambda: time.sleep(ms_by_threads[torch.get_num_threads()] / 1000.0)


@pytest.mark.parametrize("ms, fastest", [({1: 8.0, 2: 1.0}, 2), ({1: 1.0, 2: 8.0}, 1)])
def test_the_fastest_count_is_picked_and_left_set(ms, fastest):
    pick = fastest_num_threads(_sleeper(ms), candidates=(1, 2), rounds=2, calls=1)
    assert pick["num_threads"] == fastest == torch.get_num_threads()
    assert set(pick["ms"]) == {1, 2} and pick["ms"][fastest] < pick["ms"][3 - fastest]


def test_the_counts_take_turns_and_each_is_timed_as_asked():
    seen = []
    fastest_num_threads(lambda: seen.append(torch.get_num_threads()), candidates=(2, 1), rounds=2, calls=3, warmup=1)
    # warm-up once per count, then per round each count's calls in a row
    assert seen == [2, 1] + [2, 2, 2, 1, 1, 1] * 2


class _FakeClock:
    """time.perf_counter for thread_tuning: each workload call advances it by ms_by_threads[thread count] ms."""

    def __init__(self, ms_by_threads):
        self.now, self.ms, self.calls = 0.0, ms_by_threads, 0

    def perf_counter(self) -> float:
        return self.now

    def workload(self) -> None:
        self.now += self.ms[torch.get_num_threads()] / 1000.0
        self.calls += 1


@pytest.mark.parametrize("ms, margin, rounds_run", [
    ({1: 10.0, 2: 20.0}, 1.25, 2),    # 2x behind: clear after the second round
    ({1: 10.0, 2: 11.0}, 1.25, 5),    # 10 % behind: not clear, every round runs
    ({1: 10.0, 2: 20.0}, None, 5),    # no early stop asked for
])
def test_the_rounds_stop_early_once_one_count_is_clearly_fastest(monkeypatch, ms, margin, rounds_run):
    clock = _FakeClock(ms)
    monkeypatch.setattr(thread_tuning, "time", SimpleNamespace(perf_counter=clock.perf_counter))
    pick = fastest_num_threads(clock.workload, candidates=(1, 2), rounds=5, calls=2, warmup=1,
                               min_rounds=2, clear_margin=margin)
    assert pick["num_threads"] == 1 and pick["rounds"] == rounds_run
    assert clock.calls == 2 * (1 + rounds_run * 2)  # per count: the warm-up, then 2 calls a round
    assert pick["ms"] == pytest.approx(ms)


def test_no_early_stop_before_min_rounds(monkeypatch):
    clock = _FakeClock({1: 10.0, 2: 50.0})
    monkeypatch.setattr(thread_tuning, "time", SimpleNamespace(perf_counter=clock.perf_counter))
    assert fastest_num_threads(clock.workload, candidates=(1, 2), rounds=5, calls=1, min_rounds=4)["rounds"] == 4
    assert fastest_num_threads(clock.workload, candidates=(1, 2), rounds=3, calls=1, min_rounds=4)["rounds"] == 3


@pytest.mark.parametrize("kwargs, message", [
    (dict(candidates=()), "candidates"), (dict(candidates=(0, 1)), "candidates"), (dict(candidates=(1.5,)), "candidates"),
    (dict(rounds=0), "rounds"), (dict(calls=True), "calls"), (dict(warmup=-1), "warmup"),
    (dict(min_rounds=0), "min_rounds"), (dict(clear_margin=1.0), "clear_margin"), (dict(clear_margin=True), "clear_margin"),
])
def test_bad_tuning_settings_are_refused_before_any_call(kwargs, message):
    calls = []
    with pytest.raises(ValueError, match=message):
        fastest_num_threads(lambda: calls.append(1), **kwargs)
    assert not calls


def test_the_default_candidates_run_from_one_thread_to_every_core_and_hold_torchs_default():
    counts = default_thread_candidates()
    assert counts[0] == 1 and list(counts) == sorted(set(counts))
    assert len(__import__("os").sched_getaffinity(0)) in counts
    assert thread_tuning._TORCH_DEFAULT_THREADS in counts


def test_a_failing_workload_leaves_torch_at_its_thread_count():
    torch.set_num_threads(1)

    def fail_at_two():
        if torch.get_num_threads() == 2:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        fastest_num_threads(fail_at_two, candidates=(1, 2))
    assert torch.get_num_threads() == 1


def test_the_workload_leaves_the_learner_its_replay_and_the_random_state_untouched():
    learner = _learner()
    assert critic_update_workload(learner) is None  # an empty replay: nothing to time yet
    learner.record(_batch(20))
    params = [p.detach().clone() for p in learner.loss.parameters()]
    rows = len(learner.replay)
    state = torch.get_rng_state()
    workload = critic_update_workload(learner)
    for _ in range(3):
        workload()
    assert torch.equal(torch.get_rng_state(), state)
    assert len(learner.replay) == rows
    assert all(torch.equal(a, b) for a, b in zip(params, learner.loss.parameters()))
    assert all(p.grad is None for p in learner.loss.parameters())
    # ...while the timed work is a whole critic update: its Adam step moved the clones of the critics' weights
    critics = list(learner.loss.qvalue_network_params.values(True, True))
    assert len(workload.shadow) == len(critics)
    assert any(not torch.equal(w, c) for w, c in zip(workload.shadow, critics))


def test_the_tuner_picks_once_per_request_and_waits_for_a_replay_it_can_sample():
    learner = _learner()
    tuner = ThreadTuner(learner, candidates=(1, 2), rounds=1, calls=1)
    assert tuner.maybe_tune(online_step=0) is None and tuner.picks == []
    learner.record(_batch(20))
    pick = tuner.maybe_tune(online_step=20)
    assert pick["online_step"] == 20 and pick["num_threads"] in (1, 2) and set(pick["ms"]) == {"1", "2"}
    assert pick["rounds"] == 1 and pick["seconds"] >= 0.0
    assert tuner.maybe_tune(online_step=30) is None  # no new request
    tuner.request()
    assert tuner.maybe_tune(online_step=40)["online_step"] == 40 and len(tuner.picks) == 2


def test_the_tuner_refuses_a_learner_off_the_cpu():
    class OnGPU:
        device = torch.device("cuda")

    with pytest.raises(ValueError, match="CPU learner"):
        ThreadTuner(OnGPU())


def _lockstep(out, num_threads, total=40):
    learner = _plant_learner(0)
    store = CheckpointStore(out / "checkpoint")
    run = OnlineRun(learner, out, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint=dict(seed=0),
                    resume_from=store.load() if store.exists() else None, total_steps=total)
    env = make_env("rotation", gap="nominal", seed=0, max_episode_steps=30)
    runner = LockstepRunner(run, env, mpc=_tiny_mpc(), schedule=ChunkSchedule(p0=0.5, ramp_steps=30, chunk_length=5),
                            frames_per_batch=10, total_steps=total, seed=0, num_threads=num_threads)
    return runner, runner.run()


def test_auto_threads_time_the_learner_at_each_checkpoint_and_change_nothing_else(tmp_path, monkeypatch):
    # One candidate: the picks must then leave the run exactly as a run pinned at that count
    monkeypatch.setattr(thread_tuning, "default_thread_candidates", lambda: (1,))
    auto, auto_summary = _lockstep(tmp_path / "auto", "auto")
    pinned, pinned_summary = _lockstep(tmp_path / "pinned", 1)
    # a pick in each checkpoint interval (20 steps each), from its first batch once the replay can sample
    assert [p["online_step"] for p in auto_summary["learner_threads"]] == [20, 30]
    assert all(p["num_threads"] == 1 for p in auto_summary["learner_threads"])
    assert "learner_threads" not in pinned_summary and pinned_summary["updates"] == auto_summary["updates"] > 0
    for a, b in zip(auto.run_.learner.loss.parameters(), pinned.run_.learner.loss.parameters()):
        assert torch.equal(a, b)


@pytest.mark.parametrize("bad", [0, "all", 1.5, True])
def test_the_lockstep_driver_refuses_bad_thread_counts(tmp_path, bad):
    learner = _plant_learner(0)
    run = OnlineRun(learner, tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={},
                    total_steps=20)
    with pytest.raises(ValueError, match="num_threads"):
        LockstepRunner(run, make_env("rotation", gap="nominal", seed=0), frames_per_batch=10, total_steps=20,
                       num_threads=bad)


def test_the_config_takes_null_an_integer_or_auto_and_train_async_keeps_its_own(monkeypatch, tmp_path):
    from test_gpu_learner import EXAMPLES, _compose

    monkeypatch.syspath_prepend(str(EXAMPLES))
    from train_async import check_async_config
    from utils import learner_threads

    assert learner_threads(_compose()) is None
    assert learner_threads(_compose("learner.threads=3")) == 3
    assert learner_threads(_compose("learner.threads=auto")) == "auto"
    for bad in ("0", "all", "1.5", "true"):
        with pytest.raises(ValueError, match="learner.threads=.* is not allowed: it must be null, an integer >= 1 or auto"):
            learner_threads(_compose(f"learner.threads={bad}"))
    import utils

    monkeypatch.setattr(utils, "learner_device", lambda cfg: torch.device("cuda"))  # as on a machine with CUDA
    with pytest.raises(ValueError, match="learner.threads=auto times a CPU learner's update"):
        learner_threads(_compose("learner.threads=auto", "learner.device=cuda"))
    with pytest.raises(ValueError, match="learner.threads=2 is train_online.py's"):
        check_async_config(_compose("learner.threads=2"), tmp_path)
