"""Training curves laid out like the paper's ablation figure: success rate, speed, cumulative drops."""
from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

PANELS = (("success_rate", "success rate (eval episodes)"),
          ("rotation_speed_deg_s", "rotation speed (deg/s)"),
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


def plot_runs(run_dir: Path, out: Path) -> Path | None:
    runs = read_runs(run_dir)
    if not runs:
        return None
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.4))
    for ablation, seeds in runs.items():
        for ax, (key, label) in zip(axes, PANELS):
            length = min(len(rows) for rows in seeds)
            x = np.array([row["online_minutes"] for row in seeds[0][:length]])
            y = np.array([[row[key] for row in rows[:length]] for rows in seeds])
            line, = ax.plot(x, y.mean(0), label=f"{ablation} (n={len(seeds)})")
            if len(seeds) > 1:
                ax.fill_between(x, y.min(0), y.max(0), color=line.get_color(), alpha=0.2)
            ax.set_xlabel("online minutes (env steps / 10 Hz)")
            ax.set_ylabel(label)
    axes[0].set_ylim(-0.05, 1.05)
    for ax in axes[1:]:
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


if __name__ == "__main__":
    import sys

    run_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/rotation")
    print(plot_runs(run_dir, run_dir / "curves.png"))
