"""One table over the runs of ``shielded_main_recipe.sh`` or ``collapse_ablation.sh`` (one folder of small files each).

    python experiments/safety_learning/shielded_summary.py \
        experiments/safety_learning/results/shielded_main_recipe_v2_seed{0,1,2} \
        --out experiments/safety_learning/results/shielded_main_recipe_v2.md

Per seed: the training drops and how many came with the MPC in charge, the shield's interventions (and the
signal that started them, where the run recorded it), the MPC's share of the steps after the guidance schedule
ended, the final policy's successes and speed beside the MPC's collection (``mpc_data_summary.json``, the run's
``mpc_data/summary.json``). Last line: the mean training drops.
"""
from __future__ import annotations

import argparse
import csv
import json
import shlex
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples" / "results"))
from plots import collection_reference  # noqa: E402  (the report's reading of the MPC's collection)


def unguided_share(rows: list[dict]) -> float | None:
    """The MPC's share of the steps from the first evaluation with the schedule at 0 to the last (the fallback's)."""
    start = next((r for r in rows if float(r["mpc_prob"]) == 0.0), None)
    if start is None or start is rows[-1]:
        return None
    steps = float(rows[-1]["online_steps"]) - float(start["online_steps"])
    return (float(rows[-1]["mpc_steps"]) - float(start["mpc_steps"])) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="folders with summary.json, final.json, evaluations.csv")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default="Behind the shield with every safety signal",
                        help="the table's heading (the run count is added)")
    args = parser.parse_args()
    title = "" if args.title == parser.get_default("title") else f" --title {shlex.quote(args.title)}"
    lines = [f"# {args.title}: {len(args.runs)} runs", "",
             f"`python experiments/safety_learning/shielded_summary.py {' '.join(map(str, args.runs))} --out {args.out}{title}`",
             "", "| run | seed | training drops (with the MPC in charge) | shield interventions (by signal) | MPC share "
             "after guidance | successes per evaluation (minute 0 on) | evaluations after minute 1 that succeeded | "
             "final policy (its learner): successes, speed (deg/s) | MPC (collection): speed (deg/s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    drops = []
    for run in args.runs:
        summary = json.loads((run / "summary.json").read_text())
        final = json.loads((run / "final.json").read_text())
        rows = list(csv.DictReader((run / "evaluations.csv").open()))
        causes = {k: summary[f"shield_{k}_interventions"] for k in ("predictor", "risk", "lookahead")
                  if f"shield_{k}_interventions" in summary}
        by = ", ".join(f"{k} {v}" for k, v in causes.items()) if causes else "not recorded"
        share = unguided_share(rows)
        policy = final["policy"]
        collection = run / "mpc_data_summary.json"  # the run's mpc_data/summary.json
        mpc = collection_reference(json.loads(collection.read_text())) if collection.exists() else {}
        speed = f"{policy['rotation_speed_deg_s']:.1f}" if policy["successes"] else "-"
        if final.get("checkpoint") == "best.pt":  # eval.keep_best: the best periodic evaluation's learner
            minute = json.loads((run / "best.json").read_text())["online_minutes"]
            learner = "the starting learner" if minute == 0 else f"minute {minute:g}'s"
        else:
            learner = "the last"
        later = [r for r in rows if float(r["online_minutes"]) > 1]
        succeeded = sum(float(r["successes"]) > 0 for r in later)
        per_eval = " ".join(f"{float(r['successes']):g}" for r in rows) + f" (of {float(rows[0]['trials']):g})"
        share = "-" if share is None else f"{100 * share:.1f} %"
        lines.append(f"| {run.name} | {summary['seed']} | {summary['drops']} ({summary['mpc_drops']}) | "
                     f"{summary['shield_interventions']} ({by}) | {share} | {per_eval} | "
                     f"{succeeded} of {len(later)} | {policy['successes']}/{policy['trials']}, {speed} ({learner}) | "
                     f"{mpc.get('rotation_speed_deg_s', float('nan')):.1f} |")
        drops.append(summary["drops"])
    args.out.write_text("\n".join(lines) + "\n")
    print(f"mean training drops: {sum(drops) / len(drops):.2f} over {len(drops)} runs")


if __name__ == "__main__":
    main()
