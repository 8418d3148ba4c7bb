"""The demo-scale variants (experiments/demo_scale/demo_variant.sh) as one table: each variant's curve and final evaluation.

    python experiments/demo_scale/demo_variants_report.py runs/demo_variants experiments/demo_scale
    python experiments/demo_scale/demo_variants_report.py runs/std_test experiments/collapse/variants --title collapse
Copies each run's evaluations.csv / final.json / summary.json and writes <out>/results.md.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

CHANGES = {  # what each variant changes on the small scale (2400 steps, UTD 4, actor every 4, ramp 1200)
    "ramp2400": "MPC guidance over the whole run (schedule.ramp_steps=2400)",
    "long3600": "6 online minutes, guidance over all of them (total_steps=3600, ramp_steps=3600); stopped at minute 4.6",
    "utd2_10min": "10 online minutes at the grid's UTD 2, the paper's 10-minute ramp (total_steps=6000, utd=2, "
                  "actor_every=2, ramp_steps=6000)",
    "std135": "online collection starts at std 0.135 (online.start_std; the pretrained learner's is 0.3): the std at "
              "which its entropy on the MPC data is SAC's target, -16; stopped early",
    "std05": "online collection starts at std 0.05 (online.start_std=0.05)",
    "std05_6min": "std 0.05 and 6 online minutes (online.start_std=0.05, total_steps=3600; ramp_steps 1200 as in the demo)",
    "anchor04": "MPC anchor: BC on the minibatch's MPC rows in the actor loss, weight 0.4 x mean|Q| (TD3+BC's 1/2.5), "
                "annealed to 0 over the run (online.mpc_anchor_weight=0.4, mpc_anchor_steps=2400)",
    "anchor2": "the MPC anchor at weight 2 (online.mpc_anchor_weight=2.0, mpc_anchor_steps=2400)",
}
TITLES = {
    "demo_scale": ("# Choosing the demo's scale: variants of the small scale, seed 0",
                   "`python experiments/demo_scale/demo_variants_report.py runs/demo_variants experiments/demo_scale`"),
    "collapse": ("# The early collapse: variants of the demo's online stage that test its causes",
                 "`python experiments/demo_scale/demo_variants_report.py runs/std_test experiments/collapse/variants "
                 "--title collapse`"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="the variants' run_dir (RUN_DIR of demo_variant.sh)")
    parser.add_argument("out", type=Path)
    parser.add_argument("--title", choices=sorted(TITLES), default="demo_scale")
    args = parser.parse_args()
    src, out = args.src, args.out
    if not (src / "online").is_dir():
        parser.error(f"{src} has no online/ runs (made by RUN_DIR={src} bash experiments/demo_scale/demo_variant.sh ...)")
    title, command = TITLES[args.title]
    out.mkdir(parents=True, exist_ok=True)
    lines = [title, "",
             "Made by `RUN_DIR=<src> bash experiments/demo_scale/demo_variant.sh <name> <seed> <overrides>` (from the README "
             "main job's `runs/demo`: its 5 MPC trajectories and the shipped learner; one torch thread, beside other runs) and "
             f"{command}. The README main job itself (2400 steps at UTD 4, 3 episodes per evaluation) ended at 0/5 on "
             "seed 0.", "",
             "| variant | what changed | success rate at each evaluation (online minute: rate) | "
             "final: successes, speed (deg/s) | training drops |",
             "|---|---|---|---|---|"]
    for run in sorted((src / "online").glob("*_seed*")):
        name = run.name.rsplit("_seed", 1)[0]
        for f in ("evaluations.csv", "final.json", "summary.json"):
            if (run / f).exists():
                (out / run.name).mkdir(exist_ok=True)
                shutil.copy2(run / f, out / run.name / f)
        rows = list(csv.DictReader((run / "evaluations.csv").open()))
        curve = ", ".join(f"{float(r['online_minutes']):.0f}: {float(r['success_rate']):.2f}" for r in rows)
        final = json.loads((run / "final.json").read_text())["policy"] if (run / "final.json").exists() else None
        result = f"{final['successes']}/{final['trials']}, {final.get('rotation_speed_deg_s', 0):.1f}" if final else "not run"
        lines.append(f"| {run.name} | {CHANGES.get(name, name)} | {curve} | {result} | {rows[-1]['drops']} |")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
