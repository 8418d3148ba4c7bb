"""Variant by seed: the collapse's length for every finished run of the testbed, so that a variant's effect can be
set beside the spread between seeds.

    python experiments/critic_conservatism/seed_matrix.py experiments/critic_conservatism/results/*_seed* \\
        experiments/safety_learning/results/collapse_ablation/hardware-like_unshielded_seed[0-2] \\
        --out experiments/critic_conservatism/results/seed_matrix.md

A run's folder is ``<variant>_seed<k>`` (the collapse ablation's unshielded runs, the same command as ``run.sh``'s
``base``, count as ``base``). Each cell: the longest stretch of evaluations after minute 1 without a success
(minutes), then the training drops. Runs stopped before minute 10 are left out. The first row is every seed's
minute-0 evaluation (the shipped learner on that seed's plant draw, 3 episodes: the same in every variant, as the
learner and the plant are). Last line: the mean stretch per minute-0 level.
"""
from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

from summary import longest_zero_stretch

FULL_RUN_MINUTES = 10.0
ALIASES = {"hardware-like_unshielded": "base",  # collapse_ablation.sh's unshielded run is run.sh's base
           "clr9.00001e-5": "control (critic lr x 1.00001)",  # run.sh's controls: no intended effect
           "clr8.99999e-5": "control (critic lr x 0.99999)"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="folders <variant>_seed<k> with evaluations.csv")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    bad = [str(r) for r in args.runs if "_seed" not in r.name or not (r / "evaluations.csv").is_file()]
    if bad:
        parser.error(f"not a run folder <variant>_seed<k> with evaluations.csv: {bad}")
    cells: dict[str, dict[int, str]] = defaultdict(dict)
    minute0: dict[int, float] = {}
    by_level: dict[float, list[int]] = defaultdict(list)
    for run in args.runs:
        variant, seed = run.name.rsplit("_seed", 1)
        variant, seed = ALIASES.get(variant, variant), int(seed)
        rows = list(csv.DictReader((run / "evaluations.csv").open()))
        if float(rows[-1]["online_minutes"]) < FULL_RUN_MINUTES:
            continue
        stretch = longest_zero_stretch([float(r["successes"]) for r in rows if float(r["online_minutes"]) > 1])
        cells[variant][seed] = f"{stretch} ({int(float(rows[-1]['drops']))})"
        level = float(rows[0]["successes"])
        if minute0.setdefault(seed, level) != level:  # the same actor on the same plant draw: it cannot differ
            parser.error(f"{run}: minute 0 has {level:g} successes, another run of seed {seed} has {minute0[seed]:g}")
        by_level[level].append(stretch)
    seeds = sorted(minute0)
    lines = ["# The collapse by variant and seed", "",
             f"`python experiments/critic_conservatism/seed_matrix.py {' '.join(map(str, args.runs))} --out {args.out}`", "",
             "Each cell: the longest stretch without a success after minute 1 (minutes), and the training drops in "
             "brackets; '-' where the variant did not run the full 10 minutes on that seed. Calibration seeds "
             "71000+, held-out seeds 0-2.", "",
             "| variant | " + " | ".join(f"seed {s}" for s in seeds) + " |", "|---|" + "---|" * len(seeds),
             "| minute 0 (successes of 3) | " + " | ".join(f"{minute0[s]:g}" for s in seeds) + " |"]
    for variant in sorted(cells, key=lambda v: (v != "base", not v.startswith("control"), v)):
        lines.append(f"| {variant} | " + " | ".join(cells[variant].get(s, "-") for s in seeds) + " |")
    levels = ", ".join(f"{level:g} of 3 at minute 0: {sum(v) / len(v):.1f} minutes over {len(v)} runs"
                       for level, v in sorted(by_level.items()))
    lines += ["", f"Mean stretch by the seed's minute-0 level: {levels}."]
    args.out.write_text("\n".join(lines) + "\n")
    print(f"mean stretch by minute-0 level: {levels}")


if __name__ == "__main__":
    main()
