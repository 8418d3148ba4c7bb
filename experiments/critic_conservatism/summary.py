"""One table over the runs of ``run.sh`` (one folder of small files each): did the policy stop rotating?

    python experiments/critic_conservatism/summary.py experiments/critic_conservatism/results/*_seed71000 \\
        --out experiments/critic_conservatism/results/calibration.md --title "Calibration seed 71000"

Per run: the successes of each periodic evaluation (3 episodes each, minute 0 on: minute 0 is the starting learner,
not online learning), how many evaluations after minute 1 succeeded at least once, the longest stretch of
evaluations after minute 1 without a success (the collapse, in online minutes), the training drops, the policy's
entropy at each evaluation, and the final policy (the learner of the best periodic evaluation, as the main job
deploys it).

The entropy is the last actor update's, on its minibatch (tanh's correction included), read off the logged
temperature loss: ``loss_alpha = -alpha * (log_prob + target)``, so ``entropy = loss_alpha / alpha + target``. The
target is -16 (config/sac, which the small scale keeps) except in an ``ent<X>`` run, whose target is X. (``alpha``
is logged after its step, a relative change of about 1e-4, which the rounding hides.) A run stopped early has only its
evaluations (no final.json): its row says where it stopped. Last line: the mean collapse length.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
from pathlib import Path


def longest_zero_stretch(successes: list[float]) -> int:
    best = current = 0
    for value in successes:
        current = current + 1 if value == 0 else 0
        best = max(best, current)
    return best


SMALL_SCALE_TARGET_ENTROPY = -16.0


def entropies(rows: list[dict], variant: str) -> str:
    """The policy's entropy at each evaluation ('.' before the first actor update), from the temperature's loss."""
    target = float(variant[3:]) if variant.startswith("ent") else SMALL_SCALE_TARGET_ENTROPY
    values = []
    for r in rows:
        alpha, loss_alpha = float(r["alpha"]), float(r["loss_alpha"])
        values.append("." if math.isnan(alpha) else f"{loss_alpha / alpha + target:.0f}")
    return " ".join(values)


def row(run: Path) -> tuple[str, int]:
    rows = list(csv.DictReader((run / "evaluations.csv").open()))
    name = run.name.rsplit("_seed", 1)
    later = [float(r["successes"]) for r in rows if float(r["online_minutes"]) > 1]
    collapse = longest_zero_stretch(later)
    per_eval = " ".join(f"{float(r['successes']):g}" for r in rows) + f" (of {float(rows[0]['trials']):g})"
    drops = int(float(rows[-1]["drops"]))
    final_path = run / "final.json"
    if final_path.exists():
        policy = json.loads(final_path.read_text())["policy"]
        speed = f"{policy['rotation_speed_deg_s']:.1f}" if policy["successes"] else "-"
        best = run / "best.json"
        minute = json.loads(best.read_text())["online_minutes"] if best.exists() else None
        learner = "" if minute is None else f" (minute {minute:g}'s learner)"
        final = f"{policy['successes']}/{policy['trials']}, {speed}{learner}"
    else:
        final = f"stopped at minute {float(rows[-1]['online_minutes']):g}"
    return (f"| {name[0]} | {name[1]} | {per_eval} | {sum(v > 0 for v in later)} of {len(later)} | {collapse} | "
            f"{drops} | {entropies(rows, name[0])} | {final} |"), collapse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="folders with evaluations.csv (and final.json when finished)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", required=True)
    args = parser.parse_args()
    missing = [str(r) for r in args.runs if not (r / "evaluations.csv").is_file()]
    if missing:
        parser.error(f"no evaluations.csv in {missing}")
    lines = [f"# {args.title}", "",
             f"`python experiments/critic_conservatism/summary.py {' '.join(map(str, args.runs))} --out {args.out} "
             f"--title {shlex.quote(args.title)}`", "",
             "| variant | seed | successes per evaluation (minute 0 on) | evaluations after minute 1 that succeeded | "
             "longest stretch without a success after minute 1 (minutes) | training drops | policy entropy per evaluation | "
             "final policy: successes, speed (deg/s) |", "|---|---|---|---|---|---|---|---|"]
    collapses = []
    for run in args.runs:
        line, collapse = row(run)
        lines.append(line)
        collapses.append(collapse)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"mean longest stretch without a success: {sum(collapses) / len(collapses):.2f} minutes over {len(collapses)} runs")


if __name__ == "__main__":
    main()
