"""Deploy the best periodic evaluation's learner instead of the last one, judged afterwards on finished runs.

For each ``run_all.py`` run made with a snapshot at every periodic evaluation (as ``calibrate.sh`` does), the
evaluation ranked best by ``eval.keep_best``'s rule (success rate, then speed; the earlier of a tie; minute 0, the
starting learner, included) names a learner; ``evaluate.py`` runs it on the same fresh plant episodes as the run's
own final evaluation (``best_final.json`` beside ``final.json``), so that the two deployment rules meet the same
plants. A run made with ``eval.keep_best=true`` (its final evaluation is of ``best.pt``) gets its last learner
evaluated the same way instead (``last_final.json``). Then one table over all runs: <out>/results.md; the last
line is the summary.

    python experiments/demo_steady/select_best.py /work/runs/demo_steady/{C,H}/seed7000{3,4,5} \
        --out experiments/demo_steady/calibration --title "..."
"""
from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROTATION = HERE.parents[1] / "examples" / "rotation"
sys.path.insert(0, str(ROTATION))
from run_all import mpc_reference, run_stage  # noqa: E402  (the main job's own stage runner and MPC reading)
from utils import BEST_BY  # noqa: E402  (the rule eval.keep_best applies during a run)


def best_row(rows: list[dict]) -> dict:
    """The first row ranked highest by ``BEST_BY`` (NaN lowest), as ``OnlineRun(keep_best=BEST_BY)`` keeps it."""
    def rank(r):
        return tuple(-float("inf") if v != v else v for v in (float(r[k] or "nan") for k in BEST_BY))
    best = rows[0]
    for r in rows[1:]:
        if rank(r) > rank(best):
            best = r
    return best


def learner_file(online: Path, step: int) -> str:
    """``evaluate.checkpoint`` for the learner at ``step``: the starting learner at 0, else the run's snapshot."""
    if step == 0:
        return "../../pretrain/learner.pt"
    if not (online / f"snapshot_step{step}.pt").exists():
        raise SystemExit(f"{online}: no snapshot_step{step}.pt; run with a snapshot at every evaluation (calibrate.sh)")
    return f"snapshot_step{step}.pt"


def level(m: dict) -> str:
    return f"{m['successes']}/{m['trials']}, {m['rotation_speed_deg_s']:.1f}" if m["successes"] else \
        f"{m['successes']}/{m['trials']}, -"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", type=Path, nargs="+", help="run_all.py --run-dir folders (ablation full)")
    parser.add_argument("--out", type=Path, required=True, help="where results.md goes")
    parser.add_argument("--title", required=True)
    parser.add_argument("--note", default="")
    args = parser.parse_args()
    runs = []
    for run_dir in args.run_dirs:
        online = sorted((run_dir / "online").glob("full_seed*"))
        if len(online) != 1 or not (online[0] / "final.json").exists():
            parser.error(f"{run_dir}: expected one finished online/full_seed<k> run with final.json, found {online}")
        runs.append((run_dir, online[0]))
    lines = [f"# {args.title}", "",
             f"`python experiments/demo_steady/select_best.py {' '.join(str(d) for d in args.run_dirs)} --out "
             f"{args.out} --title {shlex.quote(args.title)}`. {args.note}", "",
             "| candidate | seed | last learner: successes, speed (deg/s) | best evaluation (minute) | its learner: "
             "successes, speed (deg/s) | MPC speed (deg/s) | training drops | each evaluation (online minute: "
             "successes, speed in deg/s) |", "|---|---|---|---|---|---|---|---|"]
    summary = []
    for run_dir, online in runs:
        seed = int(online.name.rsplit("seed", 1)[1])
        rows = [r for r in csv.DictReader((online / "evaluations.csv").open()) if r["success_rate"] not in ("", "nan")]
        best = best_row(rows)
        step = int(float(best["online_steps"]))
        final = json.loads((online / "final.json").read_text())
        if final.get("checkpoint") == "best.pt":  # a run with eval.keep_best deployed its best: evaluate its last too
            kept = json.loads((online / "best.json").read_text())["online_step"]
            if kept != step:
                raise SystemExit(f"{online}: best.json says step {kept}, the rule on evaluations.csv step {step}")
            files = dict(best=("final.json", None), last=("last_final.json", "checkpoint"))
        else:  # a run that deployed its last learner: evaluate the best one's snapshot
            files = dict(best=("best_final.json", learner_file(online, step)), last=("final.json", None))
        for name, checkpoint in files.values():
            if checkpoint is not None and not (online / name).exists():
                # the same evaluation as the run's own (evaluate's seed offset), another learner
                run_stage("evaluate.py", "evaluate", [f"run_dir={run_dir.resolve()}", f"seed={seed}", "ablation=full",
                                                      "evaluate.episodes=5", "evaluate.mpc_episodes=0",
                                                      "evaluate.video=null", f"evaluate.checkpoint={checkpoint}",
                                                      f"evaluate.output={name}"])
        last, chosen = (json.loads((online / files[k][0]).read_text())["policy"] for k in ("last", "best"))
        mpc, _ = mpc_reference(run_dir, json.loads((online / "final.json").read_text()))
        drops = json.loads((online / "summary.json").read_text())["drops"]
        curve = ", ".join(f"{float(r['online_minutes']):.3g}: {int(float(r['successes']))}/{int(float(r['trials']))}"
                          f" {float(r['rotation_speed_deg_s'] or 'nan'):.0f}" for r in rows)
        lines.append(f"| {run_dir.parent.name} | {seed} | {level(last)} | {float(best['online_minutes']):.0f} | "
                     f"{level(chosen)} | {mpc.get('rotation_speed_deg_s', float('nan')):.1f} | {drops} | {curve} |")
        summary.append(f"{run_dir.parent.name}/{seed}: last {level(last)}, best (min {float(best['online_minutes']):.0f})"
                       f" {level(chosen)}")
    lines += ["", "Both learners of a run meet the same five fresh plant episodes (evaluate.py's seed offset); "
              "speeds are means over successful episodes (- where none succeeded)."]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("; ".join(summary))


if __name__ == "__main__":
    main()
