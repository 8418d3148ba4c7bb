"""Figures of the results: training curves laid out like the paper's ablation figure (success rate, speed,
cumulative drops), the consecutive-rotation test, and the PPO baseline's training curve.

    python examples/results/plots.py runs/rotation                       # -> runs/rotation/curves.png
    python examples/results/plots.py runs/demo --reference runs/demo/online/full_seed0/final.json  # + MPC level
"""
from __future__ import annotations

import argparse
import csv
import json
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

PANELS = (("success_rate", "success rate (eval episodes)"),
          ("rotation_speed_deg_s", "rotation speed (deg/s)"),
          ("drops", "cumulative training drops"))
REORIENTATION_PANELS = (("success_rate", "success rate (eval episodes)"),
                        ("heading_error_deg", "mean final heading error (deg)"),
                        ("drops", "cumulative training drops"))


def read_runs(run_dir: Path) -> dict[str, list[dict]]:
    """``{ablation: [rows of one seed, ...]}`` from every ``online/<ablation>_seed<k>/evaluations.csv``."""
    runs = defaultdict(list)
    for path in sorted(Path(run_dir).glob("online/*_seed*/evaluations.csv")):
        ablation = path.parent.name.rsplit("_seed", 1)[0]
        with path.open() as f:
            rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
        if rows:
            runs[ablation].append(rows)
    return dict(runs)


def plot_runs(run_dir: Path, out: Path, reference: dict | None = None) -> Path | None:
    """Training curves of every online run in ``run_dir``; ``reference`` (e.g. the MPC's evaluation:
    ``{"label": "MPC", "success_rate": 1.0, "rotation_speed_deg_s": 27.0}``) is drawn as dashed levels."""
    runs = read_runs(run_dir)
    if not runs:
        return None
    first = next(iter(runs.values()))[0][0]
    panels = PANELS if "rotation_speed_deg_s" in first else REORIENTATION_PANELS
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4))
    for ablation, seeds in runs.items():
        for ax, (key, label) in zip(axes, panels):
            length = min(len(rows) for rows in seeds)
            x = np.array([row["online_minutes"] for row in seeds[0][:length]])
            y = np.array([[row[key] for row in rows[:length]] for rows in seeds])
            line, = ax.plot(x, y.mean(0), label=f"{ablation} (n={len(seeds)})")
            if len(seeds) > 1:
                ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.2)
            ax.set_xlabel("online minutes (env steps / 10 Hz)")
            ax.set_ylabel(label)
    for ax, (key, _) in zip(axes, panels):
        if reference is not None and reference.get(key) is not None:
            ax.axhline(reference[key], color="0.3", linestyle="--", linewidth=1.2,
                       label=f"{reference.get('label', 'reference')} ({reference.get('note', 'evaluated')})")
    axes[0].set_ylim(-0.05, 1.05)
    for ax in axes[1:]:
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_consecutive(results: dict[str, dict], out: Path, window: int = 20) -> Path:
    """Speed of each rotation (360 deg over its duration) against the time it completed, with a rolling mean;
    one series per long test (``results`` maps a label, e.g. the learner's snapshot, to its result)."""
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    for label, result in results.items():
        durations = np.asarray(result["rotation_durations_s"], dtype=float)
        t = np.asarray(result["rotation_completed_at_s"], dtype=float) / 60.0
        if not len(durations):
            continue
        speed = 360.0 / durations
        dots = ax.plot(t, speed, ".", ms=2, alpha=0.3)[0]
        if len(speed) >= window:
            rolling = np.convolve(speed, np.ones(window) / window, mode="valid")
            ax.plot(t[window - 1:], rolling, color=dots.get_color(),
                    label=f"{label}: {result['rotations']} rotations, {result['drops']} drops (mean of {window})")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    ax.set_xlabel("simulated minutes of the test (drops excluded)")
    ax.set_ylabel("rotation speed (deg/s)")
    ax.set_title("consecutive rotations")
    ax.set_ylim(bottom=0)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_ppo(rows: list[dict], out: Path) -> Path:
    """The PPO baseline's training curve in simulation: success and drop rate of ended episodes, step reward."""
    frames = np.array([r["frames"] for r in rows]) / 1e6
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for key in ("success_rate", "drop_rate"):
        axes[0].plot(frames, [r[key] for r in rows], label=key.replace("_", " "))
    axes[0].set_ylim(-0.05, 1.05)
    axes[0].legend(fontsize=8)
    axes[1].plot(frames, [r["mean_step_reward"] for r in rows])
    axes[1].set_ylabel("mean reward per step")
    for ax in axes:
        ax.set_xlabel("simulator steps (millions)")
    fig.suptitle("PPO sim-to-real baseline, training in the randomised simulator", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def collection_reference(summary: dict) -> dict:
    """The MPC's results as ``evaluate.py`` writes them (``final.json``'s ``mpc``), from its collection's
    ``mpc_data/summary.json`` (its attempts until the demonstrations were kept), with ``source="collection"``."""
    return dict(successes=summary["successes"], trials=summary["attempts"],
                success_rate=summary["successes"] / max(summary["attempts"], 1),
                rotation_speed_deg_s=summary.get("speed_deg_s"), eval_drops=summary["drops"], source="collection")


def reference_level(mpc: dict) -> dict:
    """The MPC's level for :func:`plot_runs`, from its results (evaluated, or :func:`collection_reference`)."""
    return dict(label="MPC", note="its collection" if mpc.get("source") == "collection" else "evaluated",
                success_rate=mpc.get("success_rate"), rotation_speed_deg_s=mpc.get("rotation_speed_deg_s"))


def mpc_level(path: Path) -> dict | None:
    """The MPC's level for :func:`plot_runs`: its evaluation in an ``evaluate.py`` result (``final.json``), or its
    attempts in a collection's ``mpc_data/summary.json`` (the main job's small scale evaluates no MPC episodes)."""
    data = json.loads(Path(path).read_text())
    if "attempts" in data and "mpc" not in data:  # a collection summary
        return reference_level(collection_reference(data))
    return reference_level(data["mpc"]) if data.get("mpc") else None


def main() -> None:
    parser = argparse.ArgumentParser(description="Training curves of every online run in a run dir.")
    parser.add_argument("run_dir", type=Path, help="a run dir (its online/<run>/evaluations.csv files)")
    parser.add_argument("--out", type=Path, default=None, help="the figure (default: <run_dir>/curves.png)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="an evaluate.py result (final.json) or a collection's summary.json: the MPC's level, dashed")
    args = parser.parse_args()
    out = plot_runs(args.run_dir, args.out or args.run_dir / "curves.png",
                    reference=mpc_level(args.reference) if args.reference else None)
    if out is None:
        raise SystemExit(f"no online runs with evaluations.csv under {args.run_dir / 'online'}")
    print(out)


if __name__ == "__main__":
    main()
