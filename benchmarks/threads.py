"""The learner's update at each torch thread count, on an idle machine or with busy processes beside it.

What ``learner.threads=auto`` (:class:`~torchrl_mpc.trainers.ThreadTuner`, the main job's setting) is for: the
paper-size ``OnlineLearner.update`` (REDQ's schedule, the actor every 8 critic updates, sampling from a 30/70
mixed replay included, as ``benchmarks/learner.py`` times it) at every candidate thread count, in interleaved
blocks; then what the tuner picks on the same machine, and that pick's time against torch's default (one thread
per core). ``--load N`` runs N CPU-bound processes beside it (``benchmarks/realtime.py``'s busy loops): cores that
other work shares, as on a busy or oversubscribed machine.

    python benchmarks/threads.py            # writes benchmarks/results/threads.json
    python benchmarks/threads.py --load 2   # writes benchmarks/results/threads_load2.json
    python benchmarks/threads.py --quick    # a few seconds, for smoke tests (writes nothing)

Last line: ``load: N fastest_threads: K auto_pick: P auto_ms: A default_ms: D auto_speedup: S`` (S: the default
count's time over the pick's).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from learner import ACT_DIM, OBS_DIM, RESULTS, fake_replay, time_blocks  # noqa: E402
from realtime import busy_loops, raw_realtime_factor  # noqa: E402

from torchrl_mpc.modules import make_actor, make_critic  # noqa: E402
from torchrl_mpc.objectives import EnsembleSACLoss  # noqa: E402
from torchrl_mpc.persistence import write_json  # noqa: E402
from torchrl_mpc.runtime import configure_cpu_learner  # noqa: E402
from torchrl_mpc.trainers import OnlineLearner, ThreadTuner  # noqa: E402
from torchrl_mpc.trainers.thread_tuning import default_thread_candidates  # noqa: E402


def _at_threads(update, n: int):
    """``update`` run at ``n`` torch threads (time_blocks interleaves the counts block by block)."""
    def call(batch):
        torch.set_num_threads(n)
        update(batch)
    return call


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--load", type=int, default=0, help="CPU-bound processes to run beside it (0: none)")
    parser.add_argument("--blocks", type=int, default=8)
    parser.add_argument("--block-len", type=int, default=16, help="updates per block (a multiple of 8: whole REDQ cycles)")
    parser.add_argument("--picks", type=int, default=5, help="how many times the tuner picks (each from scratch)")
    parser.add_argument("--quick", action="store_true", help="tiny run for smoke tests (numbers not meaningful)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/threads.json, or threads_load<N>.json with --load N")
    args = parser.parse_args(argv)
    if args.load < 0:
        parser.error(f"--load {args.load} is not allowed: it must be >= 0")
    if args.block_len < 8 or args.block_len % 8:
        parser.error(f"--block-len {args.block_len} is not allowed: it must be a positive multiple of 8")
    if args.quick:
        args.blocks, args.block_len, args.picks = 1, 8, 1
    if args.out is None:
        args.out = RESULTS / ("threads.json" if not args.load else f"threads_load{args.load}.json")
    configure_cpu_learner()
    default_threads = torch.get_num_threads()
    candidates = default_thread_candidates()
    torch.manual_seed(0)
    actor, critic = make_actor(OBS_DIM, ACT_DIM), make_critic(OBS_DIM, ACT_DIM)
    a = copy.deepcopy(actor)
    learner = OnlineLearner(a, EnsembleSACLoss(a, copy.deepcopy(critic)),
                            fake_replay("cpu", batch_size=256, rows=2_000 if args.quick else 20_000),
                            actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4, actor_warmup_updates=200_000, actor_every=8,
                            utd=8)

    def update(_batch):
        learner.update()

    with busy_loops(args.load):
        raw = raw_realtime_factor(1.0 if args.quick else 2.0)
        load = os.getloadavg()
        timings = time_blocks({str(n): _at_threads(update, n) for n in candidates}, [None], warmup=8,
                              blocks=args.blocks, block_len=args.block_len)
        picks = [ThreadTuner(learner).maybe_tune(online_step=0) for _ in range(args.picks)]  # each times itself
    torch.set_num_threads(default_threads)
    ms = {n: round(t["median_ms"], 3) for n, t in timings.items()}
    fastest = int(min(ms, key=ms.__getitem__))
    chosen = [p["num_threads"] for p in picks]
    auto = max(set(chosen), key=chosen.count)  # the tuner's usual pick
    auto_ms, default_ms = ms[str(auto)], ms[str(default_threads)]
    result = dict(
        load_processes=args.load, raw_mujoco_realtime_factor=round(raw, 1), load_average=[round(x, 2) for x in load],
        default_threads=default_threads, update_ms_by_threads=ms, fastest_threads=fastest,
        tuner_picks=picks, auto_pick=auto, auto_pick_share=round(chosen.count(auto) / len(chosen), 3),
        auto_ms=auto_ms, default_ms=default_ms, auto_speedup=round(default_ms / auto_ms, 3),
        pick_seconds_median=round(statistics.median(p["seconds"] for p in picks), 3),
        timings=timings, quick=args.quick, torch=torch.__version__, cpu_count=os.cpu_count(),
        date=time.strftime("%Y-%m-%d"),
        what="ms per OnlineLearner.update (paper sizes, actor every 8, sampling included) by torch thread count",
    )
    if not args.quick:
        write_json(args.out, result)  # crash-safe: a temporary sibling, then a rename
    print(json.dumps({k: v for k, v in result.items() if k != "timings"}, indent=2))
    print(f"load: {args.load} fastest_threads: {fastest} auto_pick: {auto} auto_ms: {auto_ms:.2f} "
          f"default_ms: {default_ms:.2f} auto_speedup: {default_ms / auto_ms:.2f} "
          f"pick_seconds_median: {result['pick_seconds_median']:.2f}")
    return result


if __name__ == "__main__":
    main()
