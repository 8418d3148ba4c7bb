"""The README's main job on several seeds, as one table: each run's final evaluation, curve and drops.

    OMP_NUM_THREADS=1 python examples/rotation/run_all.py --scale small --seed 1 --run-dir runs/demo_seed1
    python experiments/demo_seeds/demo_seeds_report.py runs/demo runs/demo_seed1 runs/demo_seed2 --note "..."
Copies each run's report.md, curves.png and online files to <out>/<run>/ (``--out``, this folder by default) and
writes <out>/results.md; the last line is the summary.
"""
from __future__ import annotations

import argparse
import csv
import json
import shlex
import shutil
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent  # this experiment's folder
sys.path.insert(0, str(OUT.parents[1] / "examples" / "rotation"))
from run_all import mpc_reference  # noqa: E402  (the report's own reading of the MPC's level)
ONLINE_FILES = ("evaluations.csv", "final.json", "summary.json", "drops.csv")
TITLE = "The README's main job on three seeds"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", type=Path, nargs="+", help="run_all.py --run-dir folders (ablation full)")
    parser.add_argument("--note", default="", help="how the runs were made (threads, what ran beside them)")
    parser.add_argument("--out", type=Path, default=OUT, help="where the copies and results.md go")
    parser.add_argument("--title", default=TITLE)
    args = parser.parse_args()
    runs = {}
    for run_dir in args.run_dirs:
        online = sorted((run_dir / "online").glob("full_seed*"))
        if len(online) != 1 or not (online[0] / "final.json").exists():
            parser.error(f"{run_dir}: expected one finished online/full_seed<k> run with final.json, found {online}")
        runs[run_dir] = online[0]
    out = args.out
    where = ("" if out.resolve() == OUT else f" --out {out}") + ("" if args.title == TITLE else
                                                                  f" --title {shlex.quote(args.title)}")
    lines = [f"# {args.title}", "",
             f"`python experiments/demo_seeds/demo_seeds_report.py {' '.join(str(d) for d in args.run_dirs)}{where}`. "
             f"{args.note}", "",
             "| run | seed | final: policy successes, speed (deg/s) | MPC successes, speed (deg/s) (where measured) | "
             "policy / MPC speed | "
             "training drops | online stage wall (s) | each evaluation (online minute: successes, speed in deg/s) |",
             "|---|---|---|---|---|---|---|---|"]
    summary = []
    for run_dir, online in runs.items():
        dest = out / run_dir.name
        dest.mkdir(parents=True, exist_ok=True)
        for f in ("report.md", "curves.png"):
            if (run_dir / f).exists():
                shutil.copy2(run_dir / f, dest / f)
        for f in ONLINE_FILES:
            if (online / f).exists():
                shutil.copy2(online / f, dest / f)
        final = json.loads((online / "final.json").read_text())
        online_summary = json.loads((online / "summary.json").read_text())
        drops = online_summary["drops"]
        rows = list(csv.DictReader((online / "evaluations.csv").open()))
        policy, (mpc, _) = final["policy"], mpc_reference(run_dir, final)  # the MPC's evaluation or its collection
        ratio = policy["rotation_speed_deg_s"] / mpc["rotation_speed_deg_s"] if mpc.get("rotation_speed_deg_s") else None
        curve = ", ".join(f"{float(r['online_minutes']):.3g}: {int(float(r['successes']))}/{int(float(r['trials']))}"
                          f" {float(r['rotation_speed_deg_s'] or 'nan'):.0f}" for r in rows)
        lines.append(f"| {run_dir.name} | {online.name.rsplit('seed', 1)[1]} | {policy['successes']}/{policy['trials']}, "
                     f"{policy['rotation_speed_deg_s']:.1f} | "
                     f"{mpc.get('successes', '-')}/{mpc.get('trials', '-')}, {mpc.get('rotation_speed_deg_s', 0):.1f} "
                     f"({mpc.get('source', 'evaluation')}) | "
                     f"{'-' if ratio is None else f'{ratio:.1f}x'} | {drops} | {online_summary['wall_s']:.0f} | {curve} |")
        summary.append(f"{online.name}: {policy['successes']}/{policy['trials']} at {policy['rotation_speed_deg_s']:.1f} deg/s "
                       f"(MPC {mpc.get('rotation_speed_deg_s', 0):.1f}), {drops} drops")
    lines += ["", "Each run's `report.md` and `curves.png` are in its folder (the videos are not kept here)."]
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("; ".join(summary))


if __name__ == "__main__":
    main()
