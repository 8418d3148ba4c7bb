"""The MPC alone on the hardware-like plant at 100 %, 50 % and 25 % of its planning budget.

Two ways to cut the budget:

* ``work`` (fixed work, independent of the machine's speed): the default CEM scores 1 iteration x 24
  candidates per plan; a fraction f keeps ``round(24 f)`` candidates and ``ceil(4 f)`` elites. This is
  what the anytime CEM (``MPCPolicy(deadline_s=...)``) does when its deadline cuts the iteration after
  that many candidates: it scores the warm start and the first draws, and keeps the same elite fraction
  (only the random stream differs: it draws 23 Gaussians per plan, a smaller CEM fewer).
* ``wall`` (wall-clock deadlines): first times the default MPC's plans on this machine (median over
  ``--calibration-steps`` plans, on a plant seed apart from the evaluation ones); then runs
  ``make_allegro_mpc(deadline_s=f x that median)``. On a machine other processes share, plan times move
  with the load, so these budgets mean different amounts of work at different moments.

Every budget runs the same episodes: plant seeds ``--seed0 .. --seed0 + episodes - 1``, one
rotation episode each (a fresh plant, hence a fresh reality gap, per seed), the MPC seeded
with the episode's index. Writes ``results_<mode><tag>.json`` and ``.csv`` beside this script.

    nice -n 10 python experiments/mpc_budget/mpc_budget.py --mode work --episodes 10
    nice -n 10 python experiments/mpc_budget/mpc_budget.py --mode work --episodes 10 --fractions 0.1667 0.0833 --tag _floor
    nice -n 10 python experiments/mpc_budget/mpc_budget.py --mode wall --episodes 10
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import make_allegro_mpc

HERE = Path(__file__).resolve().parent
FRACTIONS = (1.0, 0.5, 0.25)
MAX_STEPS = 900  # the task's 90 s horizon
DEFAULT = dict(num_samples=24, num_elites=4, iterations=1)  # the committed config (config/mpc/cem_gait.yaml)


def work_settings(fraction: float) -> dict:
    return dict(num_samples=max(2, round(DEFAULT["num_samples"] * fraction)),
                num_elites=max(1, math.ceil(DEFAULT["num_elites"] * fraction)), iterations=DEFAULT["iterations"])


def calibrate(steps: int, seed: int) -> float:
    """Median plan time (s) of the default MPC on this machine, now."""
    env = make_env("rotation", gap="hardware-like", seed=seed)
    td = env.rollout(steps, make_allegro_mpc("hex45", seed=0, **DEFAULT), break_when_any_done=False)
    return float(np.median(td["mpc_plan_ms"].numpy())) / 1e3


def run_budget(label: str, settings: dict, episodes: int, seed0: int) -> dict:
    rows, plan_ms, samples, iterations = [], [], [], []
    t0 = time.perf_counter()
    for k in range(episodes):
        env = make_env("rotation", gap="hardware-like", seed=seed0 + k)
        mpc = make_allegro_mpc("hex45", seed=k, **settings)
        with torch.no_grad():
            td = env.rollout(MAX_STEPS, mpc, break_when_any_done=True)
        # Success and speed as evaluate_rotation defines them: a full turn without a drop within the
        # 90 s horizon; speed 360 deg over the time to success.
        success, steps = bool(td["next", "success"][-1]), td.shape[0]
        plan_ms.extend(td["mpc_plan_ms"].tolist())
        samples.extend(td["mpc_samples"].tolist())
        iterations.extend(td["mpc_iterations"].tolist())
        rows.append(dict(budget=label, plant_seed=seed0 + k, success=success, dropped=bool(td["next", "dropped"][-1]),
                         steps=steps, speed_deg_s=360.0 / (steps / 10.0) if success else None,
                         max_rotation_deg=float(np.degrees(td["next", "psi"].max().item())),
                         samples_mean=float(td["mpc_samples"].float().mean())))
        print(label, rows[-1], flush=True)
    speeds = [r["speed_deg_s"] for r in rows if r["success"]]
    return dict(
        budget=label, settings=settings, episodes=episodes,
        successes=sum(r["success"] for r in rows), drops=sum(r["dropped"] for r in rows),
        speed_deg_s_mean=float(np.mean(speeds)) if speeds else None,
        speed_deg_s_min=float(np.min(speeds)) if speeds else None,
        max_rotation_deg_mean=float(np.mean([r["max_rotation_deg"] for r in rows])),
        samples_per_plan_mean=float(np.mean(samples)), iterations_per_plan_mean=float(np.mean(iterations)),
        plan_ms_p50=float(np.percentile(plan_ms, 50)), plan_ms_p95=float(np.percentile(plan_ms, 95)),
        wall_s=time.perf_counter() - t0, load_avg_1min_at_end=os.getloadavg()[0], per_episode=rows,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=("work", "wall"), default="work")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed0", type=int, default=100, help="first evaluation plant seed")
    parser.add_argument("--calibration-steps", type=int, default=100)
    parser.add_argument("--calibration-seed", type=int, default=99)
    parser.add_argument("--fractions", type=float, nargs="+", default=list(FRACTIONS),
                        help="budget fractions of the default (1 = 24 candidates, or the calibrated plan time)")
    parser.add_argument("--tag", default="", help="suffix of the result files (results_<mode><tag>.json/.csv)")
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args()
    if args.episodes < 1 or args.calibration_steps < 1:
        parser.error("--episodes and --calibration-steps must be >= 1")
    if not all(0 < f <= 1 for f in args.fractions):
        parser.error(f"--fractions must lie in (0, 1], got {args.fractions}")
    torch.set_num_threads(1)
    start = time.perf_counter()
    result = dict(mode=args.mode, seeds=list(range(args.seed0, args.seed0 + args.episodes)),
                  machine=f"{platform.machine()}, {os.cpu_count()} cores", load_avg_1min_at_start=os.getloadavg()[0])
    if args.mode == "wall":
        budget_s = calibrate(args.calibration_steps, args.calibration_seed)
        result["default_plan_s_median"] = budget_s
        budgets = [(f"{100 * f:g}%", dict(DEFAULT, deadline_s=f * budget_s)) for f in args.fractions]
    else:
        budgets = [(f"{100 * f:g}%", work_settings(f)) for f in args.fractions]
    result["budgets"] = [run_budget(label, settings, args.episodes, args.seed0) for label, settings in budgets]
    result["wall_s"] = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"results_{args.mode}{args.tag}.json").write_text(json.dumps(result, indent=2) + "\n")
    with open(args.out / f"results_{args.mode}{args.tag}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(result["budgets"][0]["per_episode"][0]))
        writer.writeheader()
        for budget in result["budgets"]:
            writer.writerows(budget["per_episode"])
    for b in result["budgets"]:
        speed = "-" if b["speed_deg_s_mean"] is None else f"{b['speed_deg_s_mean']:.1f}"
        print(f"{args.mode} {b['budget']}: {b['successes']}/{b['episodes']} successes, {b['drops']} drops, "
              f"{speed} deg/s, {b['samples_per_plan_mean']:.1f} samples/plan, plan p50 {b['plan_ms_p50']:.0f} ms")


if __name__ == "__main__":
    main()
