"""The learner's GPU path (issue 31): what runs here on CPU, and the CUDA tests that scripts/gpu_check.sh runs.

On CPU: the update's step functions do exactly what the eager update does, CUDA graphs are refused with a clear
error, the replay's device option, a GPU learner's checkpoint restoring on a CPU learner, the benchmark's
``--device cuda`` failing at once without CUDA, the config's checks. On CUDA (skipped here; every name holds
``cuda`` for ``-k cuda``): no host sync per update, the CUDA-graph and the compiled update following the eager one,
the replay on the device, checkpoints across devices, the benchmark end to end.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from example_runs import EXAMPLES
from torchrl_mpc.data import MixedReplayBuffer
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss
from torchrl_mpc.persistence import CheckpointStore, buffer_payload
from torchrl_mpc.trainers import OnlineLearner
from torchrl_mpc.trainers.compiled_update import CompiledUpdate

ROOT = Path(__file__).resolve().parents[1]
OBS, ACT = 6, 3
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (scripts/gpu_check.sh)")


def _rows(n, seed=0):
    """Stored transitions as the learner's replay holds them."""
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "observation": torch.randn(n, OBS, generator=g), "action": torch.rand(n, ACT, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(n, OBS, generator=g), "reward": torch.randn(n, 1, generator=g),
                 "terminated": torch.rand(n, 1, generator=g) < 0.05},
    }, [n])


def _collected(n, seed=0):
    """A collected batch as OnlineLearner.record takes it."""
    td = _rows(n, seed)
    td["next"].update({"episode_reward": torch.zeros(n, 1), "done": td["next", "terminated"].clone(),
                       "truncated": torch.zeros(n, 1, dtype=torch.bool), "dropped": torch.zeros(n, 1, dtype=torch.bool)})
    td.update({"is_init": torch.zeros(n, 1, dtype=torch.bool), "collector": {"traj_ids": torch.zeros(n, dtype=torch.int64)}})
    return td


def _learner(device="cpu", seed=0, replay_device=None, **kwargs):
    torch.manual_seed(seed)
    actor = make_actor(OBS, ACT, num_cells=(16,))
    loss = EnsembleSACLoss(actor, make_critic(OBS, ACT, num_cells=(16,), ensemble_size=4), target_entropy=-float(ACT))
    replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8, online_capacity=1000, min_online=8,
                               device=replay_device)
    settings = dict(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, utd=2, actor_every=2, actor_warmup_updates=5) | kwargs
    return OnlineLearner(actor, loss, replay, device=device, **settings)


def _state(learner):
    return [t.detach().clone() for t in (*learner.actor.parameters(), *learner.loss.state_dict().values())]


def _batches(k, device="cpu", n=8):
    return [_rows(n, seed=100 + i).to(device) for i in range(k)]


# -- on CPU -------------------------------------------------------------------------------------------------------
def test_the_update_steps_do_exactly_what_the_eager_update_does():
    eager, stepped = _learner(), _learner()
    # The steps as written, neither compiled nor recorded: what CUDA graphs record and compile compiles.
    stepped.compiled = CompiledUpdate(stepped.loss, stepped.optimizers)
    for batch in _batches(7):
        torch.manual_seed(1)
        a = eager.update(batch)
        torch.manual_seed(1)
        b = stepped.update(batch)
        assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    assert all(torch.equal(x, y) for x, y in zip(_state(eager), _state(stepped)))
    assert eager.counters == stepped.counters and eager.counters["actor_updates"] == 3
    assert eager.optimizers["actor"].param_groups[0]["lr"] == stepped.optimizers["actor"].param_groups[0]["lr"]
    assert not eager.recording and not stepped.recording  # no CUDA graphs: nothing ever records


def test_cuda_graphs_on_cpu_are_refused_naming_what_is_allowed():
    with pytest.raises(ValueError, match="cudagraphs=True records the update as CUDA graphs: it needs a CUDA learner "
                                         "device, got device='cpu'"):
        _learner(cudagraphs=True)
    with pytest.raises(ValueError, match="compile_update='yes' is not allowed: it must be True or False"):
        _learner(compile_update="yes")
    learner = _learner()
    with pytest.raises(ValueError, match="needs a CUDA learner device"):
        CompiledUpdate(learner.loss, learner.optimizers, cudagraphs=True)
    with pytest.raises(ValueError, match="needs the optimizers"):
        CompiledUpdate(learner.loss, {"critic": learner.optimizers["critic"]})


class _Risk(torch.nn.Module):
    def forward(self, observation, action):
        return torch.cat([observation, action], -1).sum(-1, keepdim=True)


def test_the_compiled_update_refuses_a_risk_critic():
    from tensordict.nn import TensorDictModule

    from torchrl_mpc.objectives import RiskCriticLoss

    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, num_cells=(16,))
    loss = EnsembleSACLoss(actor, make_critic(OBS, ACT, num_cells=(16,), ensemble_size=2), target_entropy=-3.0)
    risk = RiskCriticLoss(TensorDictModule(_Risk(), ["observation", "action"], ["risk_logit"]), actor,
                          failure_reward=-50.0)
    replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8)
    with pytest.raises(ValueError, match="cover the SAC update only, not the risk critic"):
        OnlineLearner(actor, loss, replay, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, risk_loss=risk,
                      compile_update=True)


def test_the_replay_keeps_its_rows_on_the_given_device():
    offline = ReplayBuffer(storage=LazyTensorStorage(100))
    offline.extend(_rows(40))
    replay = MixedReplayBuffer(offline, offline_ratio=0.25, batch_size=8, online_capacity=100, device="cpu")
    assert replay.offline_buffer is offline  # already on that device: not copied
    replay.extend(_rows(20, seed=1))
    sample = replay.sample()
    assert sample.device == torch.device("cpu") and sample["source"].device == torch.device("cpu")
    assert sample["source"].tolist() == [1, 1, 0, 0, 0, 0, 0, 0]
    assert replay.online_buffer.storage.device == torch.device("cpu")
    with pytest.raises(ValueError, match="give online_buffer or device, not both"):
        MixedReplayBuffer(offline, online_buffer=ReplayBuffer(storage=LazyTensorStorage(10)), device="cpu")
    # The default (no device) is the replay as it always was: sampled rows on the default device.
    plain = MixedReplayBuffer(offline, offline_ratio=0.25, batch_size=8)
    assert plain.device is None and plain.sample()["source"].device == torch.device("cpu")


def test_a_gpu_learners_checkpoint_restores_on_a_cpu_learner(tmp_path):
    """A CUDA-graph learner saves Adam groups that say fused and capturable: a CPU learner steps as its own."""
    learner = _learner(actor_every=1)
    learner.record(_collected(32))
    learner.learn(4)
    for optimizer in learner.optimizers.values():  # what a cudagraphs learner's optimisers save
        for group in optimizer.param_groups:
            group.update(fused=True, capturable=True, foreach=None)
    store = CheckpointStore(tmp_path / "checkpoint")
    learner.save(store, fingerprint=dict(seed=0))
    for optimizer in learner.optimizers.values():  # the original goes on as a CPU learner does
        for group in optimizer.param_groups:
            group.update(fused=None, capturable=False)
    other = _learner(seed=1, actor_every=1)
    other.restore(store.load(), fingerprint=dict(seed=0))
    for optimizer in other.optimizers.values():
        assert all(g["fused"] is None and g["capturable"] is False for g in optimizer.param_groups)
        assert all(s["step"].device.type == "cpu" for s in optimizer.state.values())
    torch.manual_seed(5)
    learner.update()
    torch.manual_seed(5)
    other.update()
    assert all(torch.equal(a, b) for a, b in zip(_state(learner), _state(other)))


def test_losses_read_lazily_are_floats():
    learner = _learner(actor_every=1)
    learner.record(_collected(16))
    assert all(v != v for v in learner.last_losses.values())  # nan before the first update
    out = learner.update()
    assert all(isinstance(v, float) for v in out.values())  # on CPU the update returns floats, as it always did
    assert learner.last_losses == out


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_the_learner_benchmark_on_cuda_without_cuda_fails_at_once(tmp_path):
    out = tmp_path / "learner_cuda.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learner.py"), "--device", "cuda", "--out", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode != 0 and not out.exists()
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "--device cuda needs CUDA, but this machine has no usable CUDA device" in lines[0]
    assert proc.stdout == ""


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(EXAMPLES / "config"), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def test_the_config_refuses_cuda_graphs_on_cpu_and_places_the_replay(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    from utils import learner_options, replay_device

    assert learner_options(_compose()) == dict(compile_update=False, cudagraphs=False)
    assert replay_device(_compose()) is None  # on CPU the replay stays as it always was
    with pytest.raises(ValueError, match="learner.cudagraphs=true records the update as CUDA graphs: it needs "
                                         "learner.device=cuda"):
        learner_options(_compose("learner.cudagraphs=true"))
    with pytest.raises(ValueError, match="learner.compile='no' is not allowed"):
        learner_options(_compose("learner.compile=no"))
    with pytest.raises(ValueError, match="cover the SAC update only"):
        learner_options(_compose("learner.compile=true", "shield.risk_critic=true"))


@pytest.mark.slow  # torch.compile on CPU compiles both steps: a minute or more on a small machine
def test_the_compiled_update_on_cpu_follows_the_eager_update(monkeypatch):
    import torch._inductor.config as inductor_config

    # Inductor's own random numbers differ from eager's: compare the compiled math on eager's draws.
    monkeypatch.setattr(inductor_config, "fallback_random", True)
    eager, compiled = _learner(), _learner(compile_update=True)
    for batch in _batches(6):
        torch.manual_seed(1)
        eager.update(batch)
        torch.manual_seed(1)
        compiled.update(batch)
    # Inductor's sigmoid (the actor's and critics' tanh) differs from eager's by an ulp, and Adam's first step,
    # lr * g / (|g| + eps), turns that into up to a few hundredths of a step (lr 1e-3) where a gradient is near 0.
    # A wrong gradient would move parameters by a whole step.
    for a, b in zip(_state(eager), _state(compiled)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
        assert (a - b).abs().float().mean() < 1e-6
    assert compiled.counters == eager.counters


# -- on CUDA (scripts/gpu_check.sh) -----------------------------------------------------------------------------
@needs_cuda
def test_cuda_learner_updates_from_a_device_replay_without_host_syncs():
    learner = _learner("cuda", replay_device="cuda", actor_every=2)
    learner.record(_collected(64))
    learner.update()  # the first: optimiser state allocated, kernels loaded
    learner.update()
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any call that waits for the device raises
    try:
        for _ in range(6):
            out = learner.update()  # sampling from the replay on the device included
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert all(v.device.type == "cuda" for v in out.values())
    assert all(v == v for v in learner.last_losses.values())  # read here, once


def _run(learner, batches, seed=0):
    torch.cuda.manual_seed(seed)
    for batch in batches:
        learner.update(batch)
    torch.cuda.synchronize()
    return _state(learner)


@needs_cuda
def test_cuda_graph_update_follows_the_eager_update():
    batches = _batches(12, "cuda")
    eager = _run(_learner("cuda"), batches)
    graphed_learner = _learner("cuda", cudagraphs=True)
    assert graphed_learner.recording  # its first updates warm up and capture
    graphed = _run(graphed_learner, batches)
    assert not graphed_learner.recording  # both steps recorded (the actor's at the 4th update, actor_every=2)
    # The graph replays the eager kernels with the device generator's draws (graph-safe RNG): the same numbers.
    for a, b in zip(eager, graphed):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    assert graphed_learner.counters["actor_updates"] == 6
    # Past the capture nothing waits for the device.
    torch.cuda.set_sync_debug_mode("error")
    try:
        graphed_learner.update(batches[0])
        graphed_learner.update(batches[1])
    finally:
        torch.cuda.set_sync_debug_mode("default")


@needs_cuda
def test_cuda_compiled_graph_update_follows_the_eager_update(monkeypatch):
    import torch._inductor.config as inductor_config

    # Inductor's own random numbers differ from eager's: compare the compiled math on eager's draws.
    monkeypatch.setattr(inductor_config, "fallback_random", True)
    batches = _batches(12, "cuda")
    eager = _run(_learner("cuda"), batches)
    compiled = _run(_learner("cuda", compile_update=True, cudagraphs=True), batches)
    for a, b in zip(eager, compiled):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)


@needs_cuda
def test_cuda_replay_samples_on_the_device_and_checkpoints_on_cpu():
    offline = ReplayBuffer(storage=LazyTensorStorage(100))
    offline.extend(_rows(40))
    replay = MixedReplayBuffer(offline, offline_ratio=0.25, batch_size=8, online_capacity=100, device="cuda")
    assert replay.offline_buffer is not offline and len(replay.offline_buffer) == 40  # copied once, source kept
    assert offline.storage.device == torch.device("cpu")
    replay.extend(_rows(20, seed=1))
    sample = replay.sample()
    assert sample.device.type == "cuda" and sample["source"].device.type == "cuda"
    files, meta = buffer_payload(replay.online_buffer, "online")
    chunk = next(iter(files.values())).make()  # what a checkpoint writes: CPU tensors
    assert meta["length"] == 20 and all(v.device.type == "cpu" for v in chunk.values())


@needs_cuda
def test_cuda_graph_learner_checkpoints_restore_across_devices(tmp_path):
    gpu = _learner("cuda", replay_device="cuda", cudagraphs=True, actor_every=1)
    gpu.record(_collected(32))
    gpu.learn(4)
    store = CheckpointStore(tmp_path / "gpu")
    gpu.save(store, fingerprint=dict(seed=0))
    cpu = _learner(seed=1, actor_every=1)
    cpu.restore(store.load(), fingerprint=dict(seed=0))  # mapped to CPU, stepping as a CPU learner
    cpu.update()
    assert cpu.counters["updates"] == gpu.counters["updates"] + 1 and len(cpu.replay) == len(gpu.replay)
    back = _learner("cuda", seed=2, replay_device="cuda", cudagraphs=True, actor_every=1)
    store_cpu = CheckpointStore(tmp_path / "cpu")
    cpu.save(store_cpu, fingerprint=dict(seed=0))
    back.restore(store_cpu.load(), fingerprint=dict(seed=0))  # the graphs are recorded again on the loaded state
    for _ in range(4):
        back.update()
    assert all(torch.isfinite(torch.tensor(v)) for v in back.last_losses.values())
    for optimizer in (back.optimizers["critic"], back.optimizers["alpha"]):
        assert all(g["capturable"] for g in optimizer.param_groups)
        assert all(s["step"].device.type == "cuda" for s in optimizer.state.values())


@needs_cuda
def test_cuda_learner_benchmark_runs_end_to_end(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "learner.py"), "--device", "cuda", "--quick",
                           "--no-compile"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    last = proc.stdout.strip().splitlines()[-1].split()
    fields = dict(zip(last[::2], last[1::2]))
    assert list(fields) == ["update_ms:", "stock_ms:", "speedup:", "roofline_fraction:", "compiled_update_ms:",
                            "updates_per_s:", "speedup_over_eager:", "speedup_over_stock:"]
    assert float(fields["updates_per_s:"]) > 0 and fields["compiled_update_ms:"] == "null"
    summary = json.loads(proc.stdout[proc.stdout.index("{"):proc.stdout.index("\n}") + 2])
    assert summary["device"].startswith("cuda") and set(summary["learner_updates_per_s"]) == {"eager", "cudagraphs"}



def test_the_config_sets_the_critics_matmul_dtype_and_refuses_emulated_bfloat16(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import utils

    assert utils.learner_matmul_dtype(_compose()) is None  # float32: the paper's
    monkeypatch.setattr(utils, "cpu_has_bf16_matmuls", lambda: True)
    cfg = _compose("learner.matmul_dtype=bfloat16")
    assert utils.learner_matmul_dtype(cfg) is torch.bfloat16
    _, loss = utils.make_learner(cfg, matmul_dtype=utils.learner_matmul_dtype(cfg))
    assert loss.matmul_dtype is torch.bfloat16
    with pytest.raises(ValueError, match="learner.matmul_dtype='float16' is not allowed: it must be one of"):
        utils.learner_matmul_dtype(_compose("learner.matmul_dtype=float16"))
    monkeypatch.setattr(utils, "cpu_has_bf16_matmuls", lambda: False)
    with pytest.raises(ValueError, match="would emulate bfloat16 matmuls"):
        utils.learner_matmul_dtype(cfg)
