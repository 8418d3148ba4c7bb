"""Goal-conditioned reorientation with MPC scaffolding: collect, pretrain, train online, evaluate.

The rotation pipeline's stage scripts (``examples/rotation``) run with the reorientation task and the
overrides of ``config/reorientation.yaml``: about 7 minutes of MPC data, BC + Soft-SARSA pretraining,
45 online minutes of SAC with MPC guidance and mixed replay, and a final evaluation until 100
successes. Each evaluation during training logs the success rate and the mean final heading error
(``online/full_seed<k>/evaluations.csv``). Collection and training resume, pretraining is skipped when
its learner exists, and the final evaluation runs again on every call.

    python examples/reorientation/run_reorientation.py
    python examples/reorientation/run_reorientation.py train:online.total_steps=9000   # a shorter run
    python examples/reorientation/run_reorientation.py --run-dir runs/reorientation_low_noise --tag low_noise \
        train:exploration=low_noise   # another setting, its run named full_low_noise_seed0
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import yaml

HERE = Path(__file__).parent
ROTATION = HERE.parent / "rotation"
STAGES = (("collect_mpc_data.py", "collect"), ("pretrain.py", "pretrain"), ("train_online.py", "train"),
          ("evaluate.py", "evaluate"))


def main() -> None:
    cfg = yaml.safe_load((HERE / "config" / "reorientation.yaml").read_text())
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", default=cfg["run_dir"])
    parser.add_argument("--seed", type=int, default=cfg["seed"])
    parser.add_argument("--tag", default="", help="names the run full_<tag>_seed<k> (e.g. the setting it changes)")
    parser.add_argument("overrides", nargs="*", help="stage:key=value (collect, pretrain, train, evaluate)")
    args = parser.parse_args()
    names = [key for _, key in STAGES]
    bad = [o for o in args.overrides if o.split(":", 1)[0] not in names or ":" not in o]
    if bad:
        raise SystemExit(f"overrides must look like stage:key=value with stage in {names}, got {bad}")
    if args.tag and not args.tag.replace("_", "").isalnum():
        raise SystemExit(f"--tag {args.tag!r} is not allowed: letters, digits and underscores only (it names a folder)")
    run_dir = Path(args.run_dir).absolute()
    run_name = f"full{'_' + args.tag if args.tag else ''}_seed{args.seed}"
    for script, key in STAGES:
        mine = [o.split(":", 1)[1] for o in args.overrides if o.startswith(f"{key}:")]
        named = [f"run_name={run_name}"] if key in ("train", "evaluate") else []
        cmd = [sys.executable, str(ROTATION / script), f"run_dir={run_dir}", f"seed={args.seed}",
               *cfg["common"], *cfg["stages"][key], *named, *mine]
        print(f"\n=== {script}", flush=True)
        subprocess.run(cmd, check=True, cwd=ROTATION)
    final = json.loads((run_dir / "online" / run_name / "final.json").read_text())
    p = final["policy"]
    print(json.dumps(dict(successes=p["successes"], trials=p["trials"], success_rate=round(p["success_rate"], 3),
                          heading_error_deg=round(p["heading_error_deg"], 2),
                          reaching_speed_deg_s=f"{p['reaching_speed_deg_s']:.1f} +- {p['reaching_speed_std_deg_s']:.1f}",
                          drops=p["eval_drops"]), indent=2))


if __name__ == "__main__":
    main()
