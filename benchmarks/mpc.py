"""The MPC on the hardware-like plant: success, drops, speed, plan latency and planner efficiency.

Each attempt is one rotation episode (until a full 2*pi, a drop, or the 90 s timeout) of the
TorchRL env from ``make_env`` driven by :class:`~torchrl_mpc.modules.MPCPolicy` through
``env.rollout``; every attempt draws a new reality gap. Speed is 360 deg over the time to success,
averaged over successful attempts. Efficiency is the time inside MuJoCo's rollout over the whole
plan time (the Python around the physics must be thin).

Targets: 20/20 without a drop, speed >= 10 deg/s, p95 plan <= 100 ms, efficiency >= 0.8.

With ``--deadline-ms D`` the MPC plans against a deadline (``make_allegro_mpc(deadline_s=D / 1000)``:
the anytime CEM returns its best plan when the next sub-batch would end past D ms after the call's
start); the benchmark then also reports the iterations and candidates it managed per plan and the share
of plans over the deadline, and writes ``benchmarks/results/mpc_deadline.json``.

    python benchmarks/mpc.py [--attempts 20] [--seed 0] [--deadline-ms 40 [--sub-batch 4]]

Last line: ``mpc_success: N/M speed_deg_s: S plan_ms_p95: P efficiency: E`` (and, with a deadline,
``samples_mean: K over_deadline_pct: O``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import make_allegro_mpc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--attempts", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gap", default="hardware-like")
    parser.add_argument("--deadline-ms", type=float, default=None,
                        help="plan time budget per call (ms); default: none, the fixed budget")
    parser.add_argument("--sub-batch", type=int, default=4, help="with --deadline-ms: candidates per rollout batch")
    parser.add_argument("--out", default=None,
                        help="default: benchmarks/results/mpc.json, with --deadline-ms mpc_deadline.json")
    args = parser.parse_args()
    if args.deadline_ms is not None and not args.deadline_ms > 0:
        parser.error(f"--deadline-ms must be > 0, got {args.deadline_ms}")
    out = Path(args.out) if args.out else Path(__file__).parent / "results" / (
        "mpc.json" if args.deadline_ms is None else "mpc_deadline.json")
    torch.set_num_threads(1)

    env = make_env("rotation", gap=args.gap, seed=args.seed)
    deadline_s = None if args.deadline_ms is None else args.deadline_ms / 1e3
    mpc = make_allegro_mpc("hex45", seed=args.seed, deadline_s=deadline_s, sub_batch=args.sub_batch)
    attempts, plan_ms, physics_ms, iterations, samples = [], [], [], [], []
    start = time.perf_counter()
    for k in range(args.attempts):
        t0 = time.perf_counter()
        td = env.rollout(900, mpc, break_when_any_done=True)
        nxt = td["next"]
        steps = td.shape[0]
        success, dropped = bool(nxt["success"][-1]), bool(nxt["dropped"][-1])
        plan_ms.extend(td["mpc_plan_ms"].tolist())
        physics_ms.extend(td["mpc_physics_ms"].tolist())
        iterations.extend(td["mpc_iterations"].tolist())
        samples.extend(td["mpc_samples"].tolist())
        attempts.append(
            dict(success=success, dropped=dropped, steps=steps, psi_deg=float(np.degrees(nxt["psi"][-1])),
                 speed_deg_s=360.0 / (steps / 10) if success else None, wall_s=time.perf_counter() - t0,
                 safe_actions=int(td["mpc_safe_action"].sum()))
        )
        print(f"attempt {k + 1}/{args.attempts}: {attempts[-1]}", flush=True)
    successes = sum(a["success"] for a in attempts)
    drops = sum(a["dropped"] for a in attempts)
    speeds = [a["speed_deg_s"] for a in attempts if a["success"]]
    plan = np.array(plan_ms)
    result = dict(
        attempts=args.attempts,
        successes=successes,
        drops=drops,
        speed_deg_s=float(np.mean(speeds)) if speeds else 0.0,
        plan_ms_p50=float(np.percentile(plan, 50)),
        plan_ms_p95=float(np.percentile(plan, 95)),
        efficiency=float(np.sum(physics_ms) / np.sum(plan_ms)),
        deadline_ms=args.deadline_ms,
        iterations_mean=float(np.mean(iterations)),
        samples_mean=float(np.mean(samples)),
        samples_p5=float(np.percentile(samples, 5)),
        # plan_ms times one plan; a call of one env adds well under a millisecond of tensordict work around it
        over_deadline_pct=None if args.deadline_ms is None else float(100 * np.mean(plan > args.deadline_ms)),
        wall_s=time.perf_counter() - start,
        mpc_settings=dict(horizon=mpc.primitives.horizon, num_samples=mpc.cem.num_samples,
                          num_elites=mpc.cem.num_elites, iterations=mpc.cem.iterations,
                          twin_timestep=mpc.twin.timestep, max_progress_rad=float(mpc.cost.max_progress),
                          deadline_s=mpc.deadline_s, sub_batch=mpc.cem.sub_batch if deadline_s else None),
        gap=args.gap,
        machine=f"{platform.machine()}, {os.cpu_count()} cores",
        load_avg_1min_at_end=os.getloadavg()[0],
        per_attempt=attempts,
        targets=dict(successes=args.attempts, drops=0, speed_deg_s=10.0, plan_ms_p95=100.0, efficiency=0.8),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    if args.deadline_ms is not None:
        print(f"deadline {args.deadline_ms:g} ms: plan_ms p50 {result['plan_ms_p50']:.1f} p95 {result['plan_ms_p95']:.1f}, "
              f"iterations {result['iterations_mean']:.2f}, samples {result['samples_mean']:.1f} "
              f"(p5 {result['samples_p5']:.0f}) of {mpc.cem.iterations * mpc.cem.num_samples}")
    print(
        f"mpc_success: {successes}/{args.attempts} speed_deg_s: {result['speed_deg_s']:.1f} "
        f"plan_ms_p95: {result['plan_ms_p95']:.1f} efficiency: {result['efficiency']:.2f}"
        + ("" if args.deadline_ms is None else
           f" samples_mean: {result['samples_mean']:.1f} over_deadline_pct: {result['over_deadline_pct']:.1f}")
    )


if __name__ == "__main__":
    main()
