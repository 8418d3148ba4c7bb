"""Milliseconds per full online SAC update: this project's learner vs stock TorchRL ``REDQLoss``.

A full update is what the online phase runs ``update-to-data ratio`` times per env step: one minibatch of
256 transitions, the actor loss, the loss of all 10 critics (targets from 2 random target critics) and the
temperature loss, one backward, one Adam step over actor + critics + alpha, and the Polyak target update.
Both learners use the paper's network sizes (actor 60 -> 256 -> 256 -> 2x16, critics 76 -> 256 -> 256 -> 1,
LayerNorm + tanh), the paper's settings (gamma 0.995, alpha 0.05, target entropy -16, tau 0.01, l2 critic
loss, Adam lrs 3e-4 / 3e-5 / 1e-4) and identical initial weights, in the same process, measured in
interleaved blocks so that load from other processes hits both alike. Warm-up updates are excluded and the
median over blocks is reported.

Also timed, same weights, same blocks: our loss on networks with ``torch.tanh`` (``torch_tanh_update_ms``: what
our tanh, ``2 sigmoid(2x) - 1``, is worth; stock ``REDQLoss`` runs on ``torch.tanh`` networks, as a TorchRL user
builds them) and, unless ``--no-compile``, our update with its loss under ``torch.compile`` (TorchInductor;
``compiled_update_ms``, ``compiled_speedup``; the compile, about 20 s, is left out), also with bfloat16 matmuls
(``compiled_bf16_update_ms``, ``compiled_bf16_speedup``: ``learner.compile=true learner.matmul_dtype=bfloat16``;
``cpu_bf16_matmuls`` says whether this CPU multiplies bfloat16 natively). ``learner_update_ms``: the
learner itself, ``OnlineLearner.update`` (the paper's schedule: a critic update per call, the actor every 8th,
sampling from a 30/70 mixed replay included) eager and with ``compile_update=True`` (``learner.compile=true``).

Roofline: the update's own matmuls (every ``mm``/``bmm``/``baddbmm``/``addmm`` call of one update,
forward and backward, recorded with their shapes) are timed alone, back to back, on this machine; the
sum is the time an update would take if everything but the matmuls were free.
``roofline_fraction`` = that time / the update's time (1.0 would be a perfectly matmul-bound update);
the achieved GFLOP/s of those matmuls is reported too.

Real time: at the paper's update-to-data ratio of 8 and 10 Hz control, the learner must do 80 updates per
second of robot time, i.e. 12.5 ms per update.

``--device cuda`` (a machine with CUDA; without one it stops at once with a one-line error) times on the GPU,
each learner from the same weights, in interleaved blocks as on CPU:

- ``eager``: the same full update, fused Adam, no host sync (the losses stay on the device);
- ``cudagraphs``: that update recorded once as a CUDA graph and replayed (``tensordict.nn.CudaGraphModule``,
  capturable fused Adam), LeanRL's recipe;
- ``compiled_cudagraphs``: the update ``torch.compile``'d, then recorded as a CUDA graph (skip with ``--no-compile``);
- ``stock``: stock ``REDQLoss`` eager on the same GPU, fused Adam;
- the learner itself (``OnlineLearner.update``: REDQ's schedule, one critic update per call and the actor every 8,
  from a ``MixedReplayBuffer`` on the device, sampling included) eager, with ``cudagraphs=True`` and with
  ``compile_update=True, cudagraphs=True``: the updates per second a real-time run can reach;
- this host's CPU eager update (``--threads`` threads), for the speed-up over the CPU learner.

It prints updates per second and the speed-ups over eager and over stock on the same GPU, and writes
``benchmarks/results/learner_cuda.json`` (``--out`` elsewhere). ``scripts/gpu_check.sh`` runs it.

    python benchmarks/learner.py            # writes benchmarks/results/learner.json
    python benchmarks/learner.py --quick    # a few seconds, for smoke tests
    python benchmarks/learner.py --device cuda   # writes benchmarks/results/learner_cuda.json

Last line: ``update_ms: X stock_ms: Y speedup: Z roofline_fraction: F compiled_update_ms: C compiled_speedup: S``
(the last two unless ``--no-compile``); with ``--device cuda`` followed by
``compiled_update_ms: C updates_per_s: U speedup_over_eager: E speedup_over_stock: S`` (the fastest GPU
variant's time and rate, and its speed-ups over the eager update and over stock ``REDQLoss``).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
os.environ.setdefault("RL_WARNINGS", "False")

import torch
from tensordict import TensorDict

from torch.utils._python_dispatch import TorchDispatchMode
from torchrl.modules import ValueOperator
from torchrl.objectives import REDQLoss, SoftUpdate

from torchrl_mpc.modules.activation import SigmoidTanh
from torchrl_mpc.modules.actor import make_actor
from torchrl_mpc.modules.critic import EnsembleMLP, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss, SoftSARSALoss
from torchrl_mpc.persistence import write_json
from torchrl_mpc.runtime import configure_cpu_learner, cpu_has_bf16_matmuls

REALTIME_MS = 1000.0 / (10 * 8)  # 10 Hz control x update-to-data ratio 8
OBS_DIM, ACT_DIM = 60, 16
RESULTS = Path(__file__).parent / "results"


def _device(name: str) -> torch.device:
    """``--device`` as a torch device, or a one-line exit naming what is allowed (CUDA only where it exists)."""
    try:
        device = torch.device(name)
    except RuntimeError:
        sys.exit(f"benchmarks/learner.py: --device {name!r} is not a device: use cpu, cuda or cuda:N")
    if device.type not in ("cpu", "cuda"):
        sys.exit(f"benchmarks/learner.py: --device {name!r} is not supported: use cpu, cuda or cuda:N")
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit(f"benchmarks/learner.py: --device {name} needs CUDA, but this machine has no usable CUDA device "
                 f"(torch {torch.__version__}, torch.cuda.is_available() is False): run it on a GPU machine "
                 "(scripts/gpu_check.sh) or with --device cpu")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        sys.exit(f"benchmarks/learner.py: --device {name}, but only {torch.cuda.device_count()} CUDA device(s) exist")
    return device


def make_batches(n: int, batch_size: int, seed: int = 0) -> list[TensorDict]:
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        out.append(TensorDict({
            "observation": torch.randn(batch_size, OBS_DIM, generator=g),
            "action": torch.rand(batch_size, ACT_DIM, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(batch_size, OBS_DIM, generator=g),
                "action": torch.rand(batch_size, ACT_DIM, generator=g) * 2 - 1,
                "reward": torch.randn(batch_size, 1, generator=g),
                "terminated": torch.rand(batch_size, 1, generator=g) < 0.01,
                "done": torch.rand(batch_size, 1, generator=g) < 0.01,
            },
            "next_action_valid": torch.ones(batch_size, dtype=torch.bool),
        }, [batch_size]))
    return out


def adam(actor_params, critic_params, alpha_params, fused: bool):
    # The paper's learning rates; the actor's 200k-update warm-up is a scheduler, not timed here.
    groups = [
        {"params": list(actor_params), "lr": 3e-4},
        {"params": list(critic_params), "lr": 3e-5},
        {"params": list(alpha_params), "lr": 1e-4},
    ]
    groups = [g for g in groups if g["params"]]
    return torch.optim.Adam(groups, fused=fused)


_MATMULS = {"mm", "bmm", "baddbmm", "addmm"}


class _RecordMatmuls(TorchDispatchMode):
    """Records every matmul of the code it wraps: (op name, argument shapes and dtypes)."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in _MATMULS:
            self.calls.append((name, [(tuple(a.shape), a.dtype) if isinstance(a, torch.Tensor) else a for a in args]))
        return func(*args, **(kwargs or {}))


def _matmul_flops(name, args) -> float:
    shapes = [a[0] for a in args if isinstance(a, tuple)]
    if name in ("mm", "addmm"):
        (m, k), (_, n) = shapes[-2], shapes[-1]
        return 2.0 * m * k * n
    (b, m, k), (_, _, n) = shapes[-2], shapes[-1]
    return 2.0 * b * m * k * n


def roofline(update, batch, *, repeats: int = 20, device=None) -> dict:
    """Time the matmuls of one ``update(batch)`` alone, shape by shape, back to back (on ``device``: CPU by default)."""
    sync = torch.cuda.synchronize if device is not None and torch.device(device).type == "cuda" else _no_sync
    with _RecordMatmuls() as rec:
        update(batch)
    total_s, flops = 0.0, 0.0
    for name, args in rec.calls:
        tensors = [torch.randn(shape, dtype=dtype, device=device)
                   for shape, dtype in (a for a in args if isinstance(a, tuple))]
        op = getattr(torch, name)
        for _ in range(3):
            op(*tensors)
        sync()
        t0 = time.perf_counter()
        for _ in range(repeats):
            op(*tensors)
        sync()
        total_s += (time.perf_counter() - t0) / repeats
        flops += _matmul_flops(name, args)
    return dict(matmul_ms=total_s * 1000.0, gflop=flops / 1e9, matmul_gflops=flops / total_s / 1e9,
                matmul_calls=len(rec.calls))


def _no_sync() -> None:
    pass


def build_ours(actor, critic, fused: bool, matmul_dtype=None, compile: bool = False, device=None):
    # Paper defaults: gamma .995, alpha .05, target entropy -16, tau .01, l2 critic loss, 2 of 10 targets.
    loss = EnsembleSACLoss(actor, critic, matmul_dtype=matmul_dtype)
    if device is not None:
        loss = loss.to(device)
    optim = adam(loss.actor_network_params.values(True, True), loss.qvalue_network_params.values(True, True),
                 [loss.log_alpha], fused)

    def total_loss(batch):
        out = loss(batch)
        return out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]

    if compile:
        total_loss = torch.compile(total_loss)

    def update(batch):
        optim.zero_grad(set_to_none=True)
        total_loss(batch).backward()
        optim.step()
        loss.update_target_params()

    return update


def build_critic_only(actor, critic, fused: bool):
    """One critic update of the online loss (no actor/alpha): the unit REDQ/RLPD repeat UTD times per step."""
    loss = EnsembleSACLoss(actor, critic)
    optim = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-5, fused=fused)

    def update(batch):
        optim.zero_grad(set_to_none=True)
        loss.qvalue_loss(batch)[0].backward()
        optim.step()
        loss.update_target_params()

    return update


def build_actor_only(actor, critic, fused: bool):
    """The actor + temperature part alone (REDQ/RLPD do it once per env step, after UTD critic updates)."""
    loss = EnsembleSACLoss(actor, critic)
    optim = adam(loss.actor_network_params.values(True, True), [], [loss.log_alpha], fused)

    def update(batch):
        optim.zero_grad(set_to_none=True)
        loss_actor, meta = loss.actor_loss(batch)
        (loss_actor + loss.alpha_loss(meta["log_prob"])[0]).backward()
        optim.step()

    return update


def build_sarsa(actor, critic, fused: bool):
    sac = EnsembleSACLoss(actor, critic)
    loss = SoftSARSALoss(sac)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-5, fused=fused)

    def update(batch):
        optim.zero_grad(set_to_none=True)
        loss(batch)["loss_qvalue"].backward()
        optim.step()
        loss.update_target_params()

    return update


class _Concat(torch.nn.Module):
    """(observation, action) -> net(cat): the plain single critic that stock losses expect."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, observation, action):
        return self.net(torch.cat([observation, action], -1))


def with_torch_tanh(module: torch.nn.Module) -> torch.nn.Module:
    """``module`` with ``torch.tanh`` activations (``nn.Tanh``) where ours compute tanh as ``2 sigmoid(2x) - 1``
    (:class:`~torchrl_mpc.modules.activation.SigmoidTanh`), in place: the networks a stock TorchRL user builds."""
    for parent in module.modules():
        if isinstance(parent, EnsembleMLP):
            parent.activation_class, parent.activation = torch.nn.Tanh, torch.nn.Tanh()
        for name, child in parent.named_children():
            if isinstance(child, SigmoidTanh):
                setattr(parent, name, torch.nn.Tanh())
    return module


def build_stock(actor, critic, fused: bool, device=None):
    # Ten independent plain critics with the same weights as our ensemble (REDQLoss stacks them itself), and
    # torch.tanh activations: what stock TorchRL builds.
    actor, critic = with_torch_tanh(actor), with_torch_tanh(critic)
    members = [ValueOperator(_Concat(m), in_keys=["observation", "action"]) for m in critic.module.to_modules()]
    loss = REDQLoss(
        actor, members, num_qvalue_nets=len(members), sub_sample_len=2,
        loss_function="l2", alpha_init=0.05, min_alpha=1e-6, max_alpha=1e6, target_entropy=-float(ACT_DIM),
    )
    loss.make_value_estimator(gamma=0.995)
    if device is not None:
        loss = loss.to(device)
    updater = SoftUpdate(loss, tau=0.01)
    optim = adam(loss.actor_network_params.values(True, True), loss.qvalue_network_params.values(True, True),
                 [loss.log_alpha], fused)

    def update(batch):
        optim.zero_grad(set_to_none=True)
        out = loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        optim.step()
        updater.step()

    return update


def _proc_stat() -> list[int] | None:
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except OSError:
        return None


def _self_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def _other_busy_fraction(before, after, self_cpu_s: float, wall_s: float) -> float | None:
    """Share of the machine's CPU time used by other processes (or stolen) while timing: a noise flag."""
    if before is None or after is None:
        return None
    delta = [b - a for a, b in zip(before, after)]
    hz = os.sysconf("SC_CLK_TCK")
    total = sum(delta[:8]) / hz
    busy = (total - (delta[3] + delta[4]) / hz)  # minus idle and iowait
    return round(max(0.0, busy - self_cpu_s) / max(total, 1e-9), 3)


def time_blocks(updates: dict, batches, *, warmup: int, blocks: int, block_len: int, sync=_no_sync) -> dict:
    """Per-update ms for each learner: interleaved blocks, median over blocks. ``sync`` waits for the device
    (``torch.cuda.synchronize``) before each block's clock starts and stops; on CPU there is nothing to wait for."""
    per_block = {name: [] for name in updates}
    i = 0
    for fn in updates.values():
        for _ in range(warmup):
            fn(batches[i % len(batches)])
            i += 1
    for _ in range(blocks):
        for name, fn in updates.items():
            sync()
            t0 = time.perf_counter()
            for _ in range(block_len):
                fn(batches[i % len(batches)])
                i += 1
            sync()
            per_block[name].append((time.perf_counter() - t0) * 1000.0 / block_len)
    return {
        name: {
            "median_ms": statistics.median(v),
            "min_ms": min(v),
            "max_ms": max(v),
            "blocks": len(v),
            "block_len": block_len,
        }
        for name, v in per_block.items()
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads (the machine has 2 cores)")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--blocks", type=int, default=12)
    parser.add_argument("--block-len", type=int, default=10)
    parser.add_argument("--no-fused-adam", action="store_true", help="foreach Adam instead of fused Adam (both learners)")
    parser.add_argument("--no-tune", action="store_true",
                        help="skip torchrl_mpc.runtime.configure_cpu_learner (malloc thresholds, denormal flush)")
    parser.add_argument("--quick", action="store_true", help="tiny run for smoke tests (numbers not meaningful)")
    parser.add_argument("--device", default="cpu",
                        help="cpu (default) or cuda[:N]: the GPU path (eager, CUDA graphs, compiled + CUDA graphs, stock)")
    parser.add_argument("--no-compile", action="store_true",
                        help="skip the torch.compile'd variants (on CPU they compile for about 20 s, on CUDA a minute)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/learner.json, or learner_cuda.json with --device cuda")
    args = parser.parse_args(argv)
    device = _device(args.device)  # a CUDA device without CUDA stops here, before any work
    if args.out is None:
        args.out = RESULTS / ("learner.json" if device.type == "cpu" else "learner_cuda.json")
    if device.type == "cuda":
        return main_cuda(args, device)
    if args.quick:
        args.warmup, args.blocks, args.block_len = 2, 2, 2
        args.no_compile = True  # a smoke test: the compiled update has its own (slow) test
    # Same process for every learner, so the process settings apply to stock REDQLoss too.
    tuning = {} if args.no_tune else configure_cpu_learner()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    fused = not args.no_fused_adam

    actor = make_actor(OBS_DIM, ACT_DIM)
    critic = make_critic(OBS_DIM, ACT_DIM)
    # Identical starting weights for every learner; each gets its own copy to train.
    learners = {
        "ours": build_ours(copy.deepcopy(actor), copy.deepcopy(critic), fused),
        "stock": build_stock(copy.deepcopy(actor), copy.deepcopy(critic), fused),
        # Our loss on networks with torch.tanh: what the activation alone is worth.
        "ours_torch_tanh": build_ours(with_torch_tanh(copy.deepcopy(actor)), with_torch_tanh(copy.deepcopy(critic)),
                                      fused),
        "ours_bf16": build_ours(copy.deepcopy(actor), copy.deepcopy(critic), fused, torch.bfloat16),
        "critic_only": build_critic_only(copy.deepcopy(actor), copy.deepcopy(critic), fused),
        "actor_only": build_actor_only(copy.deepcopy(actor), copy.deepcopy(critic), fused),
        "sarsa": build_sarsa(copy.deepcopy(actor), copy.deepcopy(critic), fused),
    }
    if not args.no_compile:
        learners["ours_compiled"] = build_ours(copy.deepcopy(actor), copy.deepcopy(critic), fused, compile=True)
        learners["ours_compiled_bf16"] = build_ours(copy.deepcopy(actor), copy.deepcopy(critic), fused, torch.bfloat16,
                                                    compile=True)
    batches = make_batches(8, args.batch_size)
    # The learner itself (OnlineLearner.update: a critic update per call, the actor every 8th, sampling from a
    # 30/70 mixed replay included), eager and with learner.compile=true: what a run's updates cost.
    modes = {"eager": False} if args.no_compile else {"eager": False, "compiled": True}
    replay_rows = 2_000 if args.quick else 20_000
    learner_updates = {name: build_learner(copy.deepcopy(actor), copy.deepcopy(critic),
                                           fake_replay("cpu", batch_size=args.batch_size, rows=replay_rows), "cpu",
                                           compile_update=compiled, cudagraphs=False) for name, compiled in modes.items()}
    stat0, cpu0, wall0 = _proc_stat(), _self_cpu_s(), time.perf_counter()
    timings = time_blocks(learners, batches, warmup=args.warmup, blocks=args.blocks, block_len=args.block_len)
    # Warm-up past the compiles of both steps (the actor's at the 8th call); blocks of whole 8-update cycles.
    learner_timings = time_blocks(learner_updates, [None], warmup=max(args.warmup, 24), blocks=args.blocks,
                                  block_len=max(args.block_len, 16) // 8 * 8)
    other_busy = _other_busy_fraction(stat0, _proc_stat(), _self_cpu_s() - cpu0, time.perf_counter() - wall0)
    ours, stock = timings["ours"]["median_ms"], timings["stock"]["median_ms"]
    compiled = None if args.no_compile else timings["ours_compiled"]["median_ms"]
    roof = roofline(learners["ours"], batches[0], repeats=3 if args.quick else 20)
    roofline_fraction = roof["matmul_ms"] / ours
    result = {
        "update_ms": round(ours, 3),
        "stock_ms": round(stock, 3),
        "speedup": round(stock / ours, 3),
        "roofline_fraction": round(roofline_fraction, 3),
        "roofline": {k: round(v, 3) for k, v in roof.items()},
        "compiled_update_ms": None if args.no_compile else round(compiled, 3),
        "compiled_speedup": None if args.no_compile else round(stock / compiled, 3),
        # learner.compile=true with learner.matmul_dtype=bfloat16 (fast only on CPUs with AVX512-BF16 or AMX)
        "compiled_bf16_update_ms": None if args.no_compile else round(timings["ours_compiled_bf16"]["median_ms"], 3),
        "compiled_bf16_speedup": None if args.no_compile else round(stock / timings["ours_compiled_bf16"]["median_ms"], 3),
        "cpu_bf16_matmuls": cpu_has_bf16_matmuls(),
        "torch_tanh_update_ms": round(timings["ours_torch_tanh"]["median_ms"], 3),
        # OnlineLearner.update at the paper's schedule (actor every 8), sampling included
        "learner_update_ms": {name: round(t["median_ms"], 3) for name, t in learner_timings.items()},
        "bf16_update_ms": round(timings["ours_bf16"]["median_ms"], 3),
        "bf16_speedup": round(stock / timings["ours_bf16"]["median_ms"], 3),
        "critic_only_update_ms": round(timings["critic_only"]["median_ms"], 3),
        "actor_only_update_ms": round(timings["actor_only"]["median_ms"], 3),
        # REDQ's Algorithm 1 / RLPD: UTD critic updates, then one actor + alpha update, per env step.
        "redq_env_step_ms": round(8 * timings["critic_only"]["median_ms"] + timings["actor_only"]["median_ms"], 3),
        "redq_env_step_budget_ms": 100.0,
        "sarsa_update_ms": round(timings["sarsa"]["median_ms"], 3),
        "realtime_budget_ms": REALTIME_MS,
        "realtime_fraction": round(REALTIME_MS / ours, 3),
        "batch_size": args.batch_size,
        "threads": args.threads,
        "fused_adam": fused,
        "process_tuning": tuning,
        "other_processes_cpu_fraction": other_busy,
        "quick": args.quick,
        "timings": dict(timings, **{f"learner_{k}": v for k, v in learner_timings.items()}),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "what": "ms per full online update (actor + 10 critics + alpha + Adam + Polyak), paper sizes",
    }
    if not args.quick:
        write_json(args.out, result)  # crash-safe: a temporary sibling, then a rename
    print(json.dumps({k: v for k, v in result.items() if k != "timings"}, indent=2))
    if other_busy is not None and other_busy > 0.1:
        print(f"WARNING: other processes used {other_busy:.0%} of the CPU while timing; with 2 intra-op "
              "threads on 2 shared cores the numbers are not representative, rerun on an idle machine")
    bf16 = timings["ours_bf16"]["median_ms"]
    print(f"bf16 matmuls (opt-in): {bf16:.2f} ms ({stock / bf16:.2f}x stock); "
          f"critic-only update {timings['critic_only']['median_ms']:.2f} ms; "
          f"Soft-SARSA update {timings['sarsa']['median_ms']:.2f} ms")
    print(f"REDQ-style env step (8 critic updates + 1 actor/alpha update): {result['redq_env_step_ms']:.1f} ms "
          f"of a 100 ms budget at 10 Hz")
    print(f"realtime: {REALTIME_MS:.1f} ms budget at UTD 8 and 10 Hz; ours {ours:.1f} ms "
          f"({ours - REALTIME_MS:+.1f} ms, {REALTIME_MS / ours:.2f}x of real time)")
    print(f"roofline: the update's {roof['matmul_calls']} matmuls ({roof['gflop']:.2f} GFLOP) alone take "
          f"{roof['matmul_ms']:.1f} ms at {roof['matmul_gflops']:.0f} GFLOP/s")
    print(f"with torch.tanh instead of 2 sigmoid(2x) - 1: {timings['ours_torch_tanh']['median_ms']:.2f} ms")
    print("OnlineLearner.update (actor every 8, sampling included): " + ", ".join(
        f"{name} {ms:.2f} ms" for name, ms in result["learner_update_ms"].items()))
    if compiled is not None:
        print(f"torch.compile'd update: {compiled:.2f} ms ({stock / compiled:.2f}x stock; eager {ours:.2f} ms)")
        cbf16 = result["compiled_bf16_update_ms"]
        print(f"torch.compile'd update, bf16 matmuls: {cbf16:.2f} ms ({stock / cbf16:.2f}x stock; this CPU "
              f"{'has' if result['cpu_bf16_matmuls'] else 'lacks'} native bfloat16 matmuls)")
    print(f"update_ms: {ours:.2f} stock_ms: {stock:.2f} speedup: {stock / ours:.2f} "
          f"roofline_fraction: {roofline_fraction:.2f}" + (
              "" if compiled is None else f" compiled_update_ms: {compiled:.2f} compiled_speedup: {stock / compiled:.2f}"))
    return result


# -- the GPU path ---------------------------------------------------------------------------------------------
def build_graphed(actor, critic, device, *, compile: bool):
    """The full update recorded as a CUDA graph (``compile``: of its ``torch.compile``'d form), LeanRL's way:
    the step (zero_grad, loss, backward, Adam) in one function; capturable Adam where the graph records its step
    (a compiled step leaves that to the compiler); the Polyak update eager inside the recorded function."""
    from tensordict.nn import CudaGraphModule

    loss = EnsembleSACLoss(actor, critic).to(device)
    groups = [
        {"params": list(loss.actor_network_params.values(True, True)), "lr": 3e-4},
        {"params": list(loss.qvalue_network_params.values(True, True)), "lr": 3e-5},
        {"params": [loss.log_alpha], "lr": 1e-4},
    ]
    optim = torch.optim.Adam(groups, capturable=True) if compile else torch.optim.Adam(groups, fused=True,
                                                                                        capturable=True)

    def step(batch):
        optim.zero_grad(set_to_none=True)
        out = loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        total.backward()
        optim.step()
        return TensorDict(loss=total.detach())

    core = torch.compile(step) if compile else step

    def update(batch):
        out = core(batch)
        loss.update_target_params()
        return out

    graphed = CudaGraphModule(update, warmup=3 if compile else 2, in_keys=[], out_keys=[], device=device)
    keys = list(loss.in_keys)
    return lambda batch: graphed(batch.select(*keys))


def fake_replay(device, *, batch_size: int, rows: int, seed: int = 0):
    """A ``MixedReplayBuffer`` on ``device``: ``rows`` random offline (MPC) rows, as many online, 30/70 mixed."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from torchrl_mpc.data import MixedReplayBuffer

    offline = ReplayBuffer(storage=LazyTensorStorage(rows))
    offline.extend(make_batches(1, rows, seed=seed)[0])
    replay = MixedReplayBuffer(offline, offline_ratio=0.3, batch_size=batch_size, online_capacity=4 * rows,
                               device=device)
    replay.extend(make_batches(1, rows, seed=seed + 1)[0])
    return replay


def build_learner(actor, critic, replay, device, *, compile_update: bool, cudagraphs: bool):
    """The online learner as the training scripts build it (paper settings, REDQ's schedule: the actor every 8
    critic updates); each call is one ``OnlineLearner.update()``, sampling from the replay on the device included."""
    from torchrl_mpc.trainers import OnlineLearner

    learner = OnlineLearner(actor, EnsembleSACLoss(actor, critic), replay, actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4,
                            actor_warmup_updates=200_000, actor_every=8, utd=8, device=device,
                            compile_update=compile_update, cudagraphs=cudagraphs)
    return lambda _batch: learner.update()


def _try_warm(updates: dict, names, batches, *, calls: int, errors: dict, prefix: str = "") -> None:
    """Run each named update ``calls`` times (compiling and capturing it); drop it from ``updates`` if that fails."""
    for name in [n for n in names if n in updates]:
        try:
            for i in range(calls):
                updates[name](batches[i % len(batches)])
            torch.cuda.synchronize()
        except Exception as err:  # reported in the results and by the exit status, the other variants still timed
            errors[prefix + name] = f"{type(err).__name__}: {err}"[:2000]
            del updates[name]


def _rate(ms: float) -> float:
    return round(1000.0 / ms, 1)


def main_cuda(args, device: torch.device) -> dict:
    """``--device cuda``: the same full update eager, as CUDA graphs and compiled + CUDA graphs, stock ``REDQLoss``,
    the learner's own update, all on one GPU; this host's CPU eager update for reference."""
    if args.quick:
        args.warmup, args.blocks, args.block_len = 3, 2, 5
    else:  # a GPU update is ~100x shorter than a CPU one: longer blocks for the same clock resolution
        args.warmup, args.block_len = max(args.warmup, 20), max(args.block_len, 50)
    compile_too = not args.no_compile
    torch.manual_seed(0)
    torch.cuda.manual_seed_all(0)
    actor = make_actor(OBS_DIM, ACT_DIM)
    critic = make_critic(OBS_DIM, ACT_DIM)

    def fresh():
        return copy.deepcopy(actor).to(device), copy.deepcopy(critic).to(device)

    learners = {
        "eager": build_ours(*fresh(), True, device=device),
        "cudagraphs": build_graphed(*fresh(), device, compile=False),
        "stock": build_stock(*fresh(), True, device=device),
    }
    if compile_too:
        learners["compiled_cudagraphs"] = build_graphed(*fresh(), device, compile=True)
    batches = [b.to(device) for b in make_batches(8, args.batch_size)]
    errors = {}
    # Each recorded variant warms up, compiles and captures first, alone: one that fails is reported and left out,
    # and the others are still timed (this path is what scripts/gpu_check.sh checks).
    _try_warm(learners, ("cudagraphs", "compiled_cudagraphs"), batches, calls=4, errors=errors)
    t_compile = time.perf_counter()
    timings = time_blocks(learners, batches, warmup=args.warmup, blocks=args.blocks, block_len=args.block_len,
                          sync=torch.cuda.synchronize)
    full_wall_s = time.perf_counter() - t_compile
    # The learner: its own update (critic every call, actor every 8), sampling from the replay on the device.
    replay_rows = 2_000 if args.quick else 20_000
    modes = {"eager": dict(compile_update=False, cudagraphs=False), "cudagraphs": dict(compile_update=False, cudagraphs=True)}
    if compile_too:
        modes["compiled_cudagraphs"] = dict(compile_update=True, cudagraphs=True)
    learner_updates = {name: build_learner(*fresh(), fake_replay(device, batch_size=args.batch_size, rows=replay_rows),
                                           device, **options) for name, options in modes.items()}
    # Past both steps' capture: the actor step runs every 8th update.
    _try_warm(learner_updates, ("cudagraphs", "compiled_cudagraphs"), [None], calls=32, errors=errors, prefix="learner_")
    # Warm-up past the learner's first actor updates (every 8th call) and the graphs' capture of both steps.
    learner_timings = time_blocks(learner_updates, [None], warmup=max(args.warmup, 24), blocks=args.blocks,
                                  block_len=max(args.block_len, 16) // 8 * 8, sync=torch.cuda.synchronize)
    # This host's CPU learner, eager, as the CPU benchmark times it (fewer blocks: it is ~100x slower).
    tuning = {} if args.no_tune else configure_cpu_learner()
    torch.set_num_threads(args.threads)
    cpu_update = build_ours(copy.deepcopy(actor), copy.deepcopy(critic), not args.no_fused_adam)
    cpu_timing = time_blocks({"cpu": cpu_update}, make_batches(4, args.batch_size), warmup=2 if args.quick else 5,
                             blocks=2 if args.quick else 5, block_len=2 if args.quick else 5)["cpu"]
    roof = roofline(learners["eager"], batches[0], repeats=3 if args.quick else 20, device=device)

    ms = {name: t["median_ms"] for name, t in timings.items()}
    eager, stock = ms["eager"], ms["stock"]
    graphed = ms.get("cudagraphs")
    compiled = ms.get("compiled_cudagraphs")
    fastest = min((n for n in ms if n != "stock"), key=ms.get)
    best = ms[fastest]
    learner_ms = {name: t["median_ms"] for name, t in learner_timings.items()}
    learner_best = min(learner_ms, key=learner_ms.get)
    result = {
        "device": str(device),
        "gpu": torch.cuda.get_device_name(device),
        "update_ms": round(eager, 4),
        "stock_ms": round(stock, 4),
        "speedup": round(stock / eager, 3),
        "roofline_fraction": round(roof["matmul_ms"] / eager, 3),
        "roofline": {k: round(v, 4) for k, v in roof.items()},
        "cudagraphs_update_ms": None if graphed is None else round(graphed, 4),
        "compiled_update_ms": None if compiled is None else round(compiled, 4),
        "fastest": fastest,
        "fastest_update_ms": round(best, 4),
        "updates_per_s": _rate(best),
        "updates_per_s_by_variant": {name: _rate(v) for name, v in ms.items()},
        "speedup_over_eager": round(eager / best, 3),
        "speedup_over_stock": round(stock / best, 3),
        "learner_update_ms": {name: round(v, 4) for name, v in learner_ms.items()},
        "learner_updates_per_s": {name: _rate(v) for name, v in learner_ms.items()},
        "learner_fastest": learner_best,
        "learner_speedup_over_eager": round(learner_ms["eager"] / learner_ms[learner_best], 3),
        "cpu_update_ms": round(cpu_timing["median_ms"], 3),
        "cpu_threads": args.threads,
        "speedup_over_cpu_eager": round(cpu_timing["median_ms"] / best, 3),
        "learner_speedup_over_cpu_eager": round(cpu_timing["median_ms"] / learner_ms[learner_best], 3),
        "realtime_budget_ms": REALTIME_MS,
        "realtime_updates_per_s": 1000.0 / REALTIME_MS,
        "full_update_wall_s": round(full_wall_s, 1),
        "compile": compile_too,
        "errors": errors,
        "batch_size": args.batch_size,
        "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
        "process_tuning": tuning,
        "quick": args.quick,
        "timings": timings,
        "learner_timings": learner_timings,
        "cpu_timing": cpu_timing,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "what": "updates per second of a full online update (actor + 10 critics + alpha + Adam + Polyak), paper "
                "sizes, on one GPU: eager, CUDA graphs, compiled + CUDA graphs, stock REDQLoss; and the learner's own "
                "update (critic every call, actor every 8) from a replay on the GPU",
    }
    if not args.quick:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        os.replace(tmp, args.out)
    print(json.dumps({k: v for k, v in result.items() if not k.endswith("timings") and k != "cpu_timing"}, indent=2))
    for name, value in ms.items():
        print(f"{name}: {value:.3f} ms per full update, {_rate(value):.0f} updates/s")
    for name, value in learner_ms.items():
        print(f"learner {name}: {value:.3f} ms per OnlineLearner.update(), {_rate(value):.0f} updates/s "
              f"(real time at UTD 8 and 10 Hz: {1000.0 / REALTIME_MS:.0f})")
    print(f"this host's CPU eager update ({args.threads} threads): {cpu_timing['median_ms']:.1f} ms; the fastest GPU "
          f"variant ({fastest}) is {cpu_timing['median_ms'] / best:.1f}x its rate")
    for name, error in errors.items():
        print(f"WARNING: {name} failed and was not timed: {error}")
    compiled_text = "null" if compiled is None else f"{compiled:.4f}"
    print(f"update_ms: {eager:.4f} stock_ms: {stock:.4f} speedup: {stock / eager:.2f} "
          f"roofline_fraction: {roof['matmul_ms'] / eager:.2f} compiled_update_ms: {compiled_text} "
          f"updates_per_s: {_rate(best):.0f} speedup_over_eager: {eager / best:.2f} speedup_over_stock: {stock / best:.2f}")
    return result

if __name__ == "__main__":
    result = main()
    sys.exit(1 if not result or result.get("errors") else 0)
