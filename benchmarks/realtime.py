"""Real time: the full method's online stage on a plant on the wall clock, with the learner beside it.

Runs ``examples/rotation/train_async.py`` (one plant process at the control rate, the learner in its own
process, capped at the paper's UTD 8) for ``--minutes`` online minutes at ``env.time_scale=1`` (real
time), then reads the run's ``realtime.json``: deadline misses per controller, MPC plan time while the
learner runs, achieved UTD, weight staleness, CPU share per process.

Targets: the plant never waits for the learner (it runs in its own process; a late
command counts as a missed tick), misses below 1 % of ticks overall and none for the policy, achieved
UTD at least 4 on 2 cores (8 is the aim).

Needs a run directory with the MPC dataset and a pretrained learner: the README's main job makes
``runs/demo`` (``python examples/rotation/run_all.py``), the paper-scale pipeline ``runs/paper``.

    python benchmarks/realtime.py                      # 10 online minutes = 10 wall minutes
    python benchmarks/realtime.py --run-dir runs/paper --minutes 10
    python benchmarks/realtime.py --load 1             # with one CPU-bound process beside it (a busy machine)

Every result names the machine's speed: the raw real-time factor of the plant (its MuJoCo model stepped
alone, one core, for 2 s before the run), so results from faster and slower machines can be told apart.

Last line: ``deadline_miss_pct: X achieved_utd: Y mpc_p95_ms: Z``; writes ``benchmarks/results/realtime.json``
(idle) or ``benchmarks/results/realtime_load<N>.json`` (``--load N``), unless ``--out`` says otherwise:
``benchmarks/summary.py`` puts them side by side in the load table of ``docs/benchmarks.md``, each with the
machine's raw MuJoCo rate.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "rotation"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "demo",
                        help="holds mpc_data/ and pretrain/ (the main job's runs/demo, or runs/paper)")
    parser.add_argument("--minutes", type=float, default=10.0, help="online minutes (= wall minutes at time_scale 1)")
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--plants", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/realtime.json, or realtime_load<N>.json with --load N")
    parser.add_argument("--override", action="append", default=[], help="extra hydra override for train_async.py")
    parser.add_argument("--load", type=int, default=0, help="CPU-bound processes to run beside it (0: none)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = default_out(args.load)
    run_dir = args.run_dir.resolve()
    missing = [p for p in ("mpc_data/dataset", "pretrain/learner.pt") if not (run_dir / p).exists()]
    if missing:
        sys.exit(f"{run_dir} lacks {', '.join(missing)}: run the main job first (python examples/rotation/run_all.py "
                 f"makes runs/demo) or pass --run-dir")
    if args.minutes <= 0 or args.time_scale <= 0 or args.plants < 1 or args.load < 0:
        sys.exit("--minutes and --time-scale must be > 0, --plants >= 1 and --load >= 0")
    load_before = [round(x, 2) for x in os.getloadavg()]  # other work on the machine, before ours starts
    raw_factor = raw_realtime_factor()
    steps = int(round(args.minutes * 600))
    steps -= steps % 10
    run_name = "realtime_benchmark"
    out_dir = run_dir / "online" / run_name
    if out_dir.exists():
        shutil.rmtree(out_dir)  # a benchmark starts from the same point every time
    overrides = [
        f"run_dir={run_dir}", f"run_name={run_name}", f"seed={args.seed}", "resume=false",
        "env.clock=wall", f"env.time_scale={args.time_scale}", f"async_learning.plants={args.plants}",
        f"online.total_steps={steps}", f"eval.every_steps={steps}", "eval.episodes=3",
        f"checkpoint_every_steps={max(600, steps // 2 // 50 * 50)}", *args.override,
    ]
    with busy_loops(args.load):
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(EXAMPLES / "train_async.py"), *overrides], cwd=EXAMPLES,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"train_async.py failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    realtime = json.loads((out_dir / "realtime.json").read_text())
    summary = json.loads((out_dir / "summary.json").read_text())
    result = dict(
        deadline_miss_pct=round(realtime["deadline_miss_pct"], 3),
        achieved_utd=round(realtime["achieved_utd"], 3),
        mpc_p95_ms=round(realtime["mpc_plan_ms_p95"], 2),
        mpc_p50_ms=round(realtime["mpc_plan_ms_p50"], 2),
        mpc_deadline_ms=None if realtime.get("mpc_deadline_s") is None else round(1e3 * realtime["mpc_deadline_s"], 1),
        policy_miss_pct=round(realtime["policy_miss_pct"], 3),
        mpc_miss_pct=round(realtime["mpc_miss_pct"], 3),
        misses_policy=realtime["misses_policy"], misses_mpc=realtime["misses_mpc"],
        slipped_ticks=realtime.get("slipped_ticks", 0),  # ticks the plant never simulated: the machine fell behind
        staleness_updates_p50=realtime["staleness_updates_p50"], staleness_updates_p95=realtime["staleness_updates_p95"],
        cpu_share=realtime["cpu_share"], online_minutes=realtime["online_minutes"], wall_s=round(wall, 1),
        drops=summary["drops"], mpc_steps=summary["mpc_steps"], updates=summary["updates"],
        target_utd=realtime["target_utd"], time_scale=args.time_scale, plants=args.plants, run_dir=str(args.run_dir),
        load_processes=args.load, raw_mujoco_realtime_factor=round(raw_factor, 1), load_average_before=load_before,
        date=time.strftime("%Y-%m-%d"),
        utd_warnings=realtime.get("utd_warnings", 0),
        targets=dict(deadline_miss_pct="< 1", policy_misses="0", achieved_utd=">= 4 (aim 8)"),
        overrides=overrides, cpu_count=os.cpu_count(), cpu=platform.processor() or platform.machine(),
        what="train_async.py on a wall-clock plant; misses are ticks whose command came late",
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(json.dumps(result, indent=2))
    print(f"deadline_miss_pct: {result['deadline_miss_pct']} achieved_utd: {result['achieved_utd']} "
          f"mpc_p95_ms: {result['mpc_p95_ms']} load: {args.load} raw_mujoco_x: {result['raw_mujoco_realtime_factor']}")
    return result


def default_out(load: int) -> Path:
    """Where a run with ``load`` CPU-bound processes beside it writes: one file per load, so that the idle and
    the loaded results stand side by side."""
    name = "realtime.json" if load == 0 else f"realtime_load{load}.json"
    return ROOT / "benchmarks" / "results" / name


@contextlib.contextmanager
def busy_loops(n: int):
    """``n`` CPU-bound processes (busy loops, one core's worth each) for as long as the block runs: the load."""
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        yield
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()


def raw_realtime_factor(seconds: float = 2.0) -> float:
    """Simulated seconds per wall second of the plant's MuJoCo model stepped alone (one core): the machine's speed."""
    import mujoco

    from torchrl_mpc.envs import RotationEnv

    env = RotationEnv(gap="hardware-like")
    env.reset(seed=0)
    model, data = env.hand.model, env.hand.data
    mujoco.mj_step(model, data)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(100):
            mujoco.mj_step(model, data)
        steps += 100
    elapsed = time.perf_counter() - start
    env.close()
    return steps * model.opt.timestep / elapsed


if __name__ == "__main__":
    main()
