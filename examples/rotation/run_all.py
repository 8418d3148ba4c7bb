"""Run every stage of the rotation pipeline: collect MPC data, pretrain, train online, evaluate.

Each stage is its own script with its own config (``config/*.yaml``); this runs them in order with
the overrides of a scale (``config/scales.yaml``: ``small`` for a ~10-minute demo, ``paper`` for the
paper's settings) plus your own, and prints the headline metrics. Stages whose outputs exist are
resumed or skipped by the stages themselves (the collection keeps its trajectories, training its
checkpoint).

    python examples/rotation/run_all.py --scale small --ablation full --seed 0 --run-dir runs/demo
    python examples/rotation/run_all.py --scale paper --run-dir runs/rotation train:online.total_steps=9000
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import yaml

HERE = Path(__file__).parent
ABLATIONS = sorted(p.stem for p in (HERE / "config" / "ablation").glob("*.yaml"))
STAGE_KEYS = ("collect", "pretrain", "train", "evaluate")


def main() -> None:
    scales = yaml.safe_load((HERE / "config" / "scales.yaml").read_text())
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", default="small", choices=sorted(scales))
    parser.add_argument("--ablation", default="full", choices=ABLATIONS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/demo")
    parser.add_argument("overrides", nargs="*",
                        help="extra hydra overrides: key=value for every stage, or stage:key=value for one "
                             "stage (collect, pretrain, train, evaluate), e.g. train:online.total_steps=9000")
    args = parser.parse_args()
    ablation = yaml.safe_load((HERE / "config" / "ablation" / f"{args.ablation}.yaml").read_text())
    run_dir = str(Path(args.run_dir).absolute())
    common = [f"run_dir={run_dir}", f"seed={args.seed}"]
    stages = []
    if ablation["replay"] or ablation["pretrain"]:
        stages.append(("collect_mpc_data.py", "collect"))
    if ablation["pretrain"]:
        stages.append(("pretrain.py", "pretrain"))
    stages += [("train_online.py", "train"), ("evaluate.py", "evaluate")]
    start = time.perf_counter()
    for script, key in stages:
        extra = [f"ablation={args.ablation}"] if key in ("train", "evaluate") else []
        mine = [o.split(":", 1)[1] for o in args.overrides if o.startswith(f"{key}:")]
        shared = [o for o in args.overrides if o.split(":", 1)[0] not in STAGE_KEYS]
        cmd = [sys.executable, str(HERE / script), *common, *extra, *scales[args.scale][key], *shared, *mine]
        print(f"\n=== {script} ({time.perf_counter() - start:.0f} s) ===", flush=True)
        subprocess.run(cmd, check=True, cwd=HERE)
    run = Path(run_dir) / "online" / f"{args.ablation}_seed{args.seed}"
    summary = json.loads((run / "summary.json").read_text())
    final = json.loads((run / "final.json").read_text())
    headline = dict(
        ablation=args.ablation,
        online_minutes=round(summary["online_minutes"], 2),
        training_drops=summary["drops"],
        final_success_rate=final["policy"]["success_rate"],
        final_speed_deg_s=round(final["policy"].get("rotation_speed_deg_s", float("nan")), 1),
        policy_decision_ms=round(final["policy_decision_ms"], 2),
        mpc_decision_ms=round(final.get("mpc_decision_ms", float("nan")), 1),
        wall_s=round(time.perf_counter() - start),
        curves=str(Path(run_dir) / "curves.png"),
    )
    print("\n" + json.dumps(headline, indent=2))


if __name__ == "__main__":
    main()
