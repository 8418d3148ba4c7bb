"""Where do the drops come from? A summary of the ``drops.csv`` rows of one or more online runs.

Each online run (``train_online.py``, ``train_async.py``) logs a row per training drop
(``torchrl_mpc.persistence.DropLog``). This script groups them by who was in charge, by how fast the object
turned over the last second, by how long since the MPC last acted, by the episode step, the rotation
reached and the rotations done, and by the grasp on the step before the drop, and normalises by the steps each controller ran
(``summary.json``) where it can.

    python examples/results/drop_report.py runs/paper/online/async_full_seed0 [more run dirs] [--out drops.md]
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import Counter
from pathlib import Path

SPEED_BINS = (-float("inf"), 0, 30, 60, 90, 120, 180, float("inf"))  # deg/s over the second before the drop
SINCE_MPC_BINS = (0, 1, 40, 200, 1000, float("inf"))        # steps since the MPC last acted on the plant
EPISODE_STEP_BINS = (0, 50, 100, 200, 400, 900, float("inf"))
PSI_BINS = (-float("inf"), 0, 60, 120, 180, 240, 300, 360, float("inf"))  # rotation reached in the episode (deg)


def _bin(value: str, edges) -> str:
    if value in ("", None):
        return "n/a"
    v = float(value)
    for lo, hi in zip(edges[:-1], edges[1:]):
        if lo <= v < hi:
            return _label(lo, hi)
    return "n/a"


def _table(title: str, counts: Counter, total: int, order=None) -> list[str]:
    keys = order or sorted(counts, key=_natural)
    lines = [f"### {title}", "", "| group | drops | share |", "|---|---|---|"]
    for key in keys:
        if counts.get(key):
            lines.append(f"| {key} | {counts[key]} | {counts[key] / max(total, 1):.0%} |")
    return lines + [""]


def _natural(key: str):
    """Counts before ``n/a``, numbers in numeric order (2 before 10), other labels after them."""
    try:
        return (key == "n/a", 0, float(key), "")
    except ValueError:
        return (key == "n/a", 1, 0.0, key)


def _label(lo: float, hi: float) -> str:
    if lo == -float("inf"):
        return f"< {hi:g}"
    return f"{lo:g}-{hi:g}" if hi != float("inf") else f">= {lo:g}"


def _ordered(edges) -> list[str]:
    return [_label(lo, hi) for lo, hi in zip(edges[:-1], edges[1:])] + ["n/a"]


def report(run_dirs: list[Path]) -> str:
    rows, steps, mpc_steps, rated, unrated = [], 0, 0, [], []
    for run in run_dirs:
        path = run / "drops.csv"
        if not path.exists():
            raise SystemExit(f"{path} does not exist: drops are logged by train_online.py and train_async.py runs")
        with path.open(newline="") as f:
            rows += [dict(r, run=run.name) for r in csv.DictReader(f)]
        summary = run / "summary.json"
        if summary.exists():
            s = json.loads(summary.read_text())
            steps += int(s.get("online_steps", 0))
            mpc_steps += int(s.get("mpc_steps", 0))
            rated.append(run.name)
        else:  # a run still going (or stopped) has no step counts to divide by
            unrated.append(run.name)
    total = len(rows)
    lines = [f"# Drops in {', '.join(r.name for r in run_dirs)}", "", f"{total} training drops."]
    by_controller = Counter(r["controller"] for r in rows)
    if steps:
        policy_steps = steps - mpc_steps
        mine = Counter(r["controller"] for r in rows if r["run"] in rated)  # the rate's drops: the same runs' only
        lines.append(
            f"Per 1000 steps: policy {1000 * mine['policy'] / max(policy_steps, 1):.2f} "
            f"({mine['policy']} in {policy_steps} steps), MPC {1000 * mine['mpc'] / max(mpc_steps, 1):.2f} "
            f"({mine['mpc']} in {mpc_steps} steps)"
            # the safety shield's held commands count among the MPC's steps (they are the scaffolding's)
            + (f", the shield's hold {mine['hold']} (among the MPC's steps)" if mine["hold"] else "")
            + (f"; without {', '.join(unrated)} (no summary.json: not finished)." if unrated else "."))
    lines.append("")
    lines += _table("Who was in charge", by_controller, total)
    lines += _table("Rotation speed over the second before the drop (deg/s)",
                    Counter(_bin(r["speed_deg_s_1s"], SPEED_BINS) for r in rows), total, _ordered(SPEED_BINS))
    lines += _table("Steps since the MPC last acted on that plant",
                    Counter(_bin(r["steps_since_mpc"], SINCE_MPC_BINS) for r in rows), total, _ordered(SINCE_MPC_BINS))
    lines += _table("Episode step of the drop", Counter(_bin(r["episode_step"], EPISODE_STEP_BINS) for r in rows),
                    total, _ordered(EPISODE_STEP_BINS))
    lines += _table("Rotation reached when it dropped (deg; an episode ends at 360 unless continuous, then since the last full "
                    "rotation)",
                    Counter(_bin(r["psi_deg"], PSI_BINS) for r in rows), total, _ordered(PSI_BINS))
    lines += _table("Full rotations done earlier in the episode", Counter(r["rotations"] or "n/a" for r in rows), total)
    lines += _table("Fingertips touching the object on the step before", Counter(r["tip_contacts"] or "n/a" for r in rows),
                    total)
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="online run directories (each with drops.csv)")
    parser.add_argument("--out", type=Path, default=None, help="also write the markdown here")
    args = parser.parse_args(argv)
    text = report(args.runs)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
