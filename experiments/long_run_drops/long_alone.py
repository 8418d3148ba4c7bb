"""The 1000-rotation test of a trained learner alone (``evaluate.py``'s consecutive test), for many runs at once.

For each run directory (a ``run_all.py`` run: ``online/full_seed<k>/best.pt``, the learner its report deploys) this
builds the learner as ``evaluate.py`` does, runs :func:`~torchrl_mpc.evaluation.evaluate_consecutive` on the same
continuous plant ``evaluate.py`` would (seed ``k + evaluate.seed_offset + 1``, apart from every training and
evaluation plant of the run) and writes ``<out>/<name>.json``: rotations, drops, stalls, steps, speed, per-run
figures. A run whose JSON exists is skipped, so the script resumes.

    python experiments/long_run_drops/long_alone.py /work/runs/ent/base_seed71001 ... --gap hardware-like \
        --out experiments/long_run_drops/results/runs

The name of each result is the run directory's name (``base_seed71001``), or ``--names`` (one per run).
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples" / "rotation"))

from torchrl_mpc.envs import make_env  # noqa: E402
from torchrl_mpc.evaluation import evaluate_consecutive  # noqa: E402
from torchrl_mpc.persistence import load_learner_state, write_json  # noqa: E402
from utils import make_learner  # noqa: E402


def run_seed(run_dir: Path) -> int:
    runs = sorted((run_dir / "online").glob("full_seed*"))
    if len(runs) != 1 or not re.fullmatch(r"full_seed\d+", runs[0].name):
        raise ValueError(f"{run_dir} must hold exactly one online/full_seed<k> run, found {[r.name for r in runs]}")
    return int(runs[0].name.removeprefix("full_seed"))


def long_test(run_dir: Path, gap: str, rotations: int, max_steps: int, checkpoint: str,
              seed_offset: int | None = None) -> dict:
    seed = run_seed(run_dir)
    with initialize_config_dir(str(ROOT / "examples" / "rotation" / "config"), version_base="1.3"):
        cfg = compose("evaluate", [f"run_dir={run_dir}", f"seed={seed}", f"env.gap={gap}", "ablation=full",
                                   f"evaluate.checkpoint={checkpoint}"])
    actor, sac_loss = make_learner(cfg)
    load_learner_state(Path(cfg.run_dir) / "online" / cfg.run_name / checkpoint, actor=actor, sac_loss=sac_loss)
    e = cfg.evaluate
    offset = e.seed_offset + 1 if seed_offset is None else seed_offset
    env = make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + offset,
                   continuous=True, max_episode_steps=max_steps)
    start = time.perf_counter()
    out = evaluate_consecutive(env, actor, rotations=rotations, max_steps=max_steps,
                               stall_steps=e.consecutive_stall_steps)
    for key in ("rotation_durations_s", "rotation_completed_at_s"):  # thousands of numbers; the per-run figures stay
        out.pop(key, None)
    return dict(run_dir=str(run_dir), seed=seed, gap=gap, checkpoint=checkpoint, plant_seed=cfg.seed + offset,
                wall_s=time.perf_counter() - start,
                **out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", type=Path)
    parser.add_argument("--names", nargs="*", default=None)
    parser.add_argument("--gap", required=True, help="the plant the runs trained on (hardware-like, hardware-v2, ...)")
    parser.add_argument("--rotations", type=int, default=1000)
    parser.add_argument("--max-steps", type=int, default=200000)
    parser.add_argument("--checkpoint", default="best.pt")
    parser.add_argument("--seed-offset", type=int, default=None,
                        help="the plant's seed is the run's plus this (default: evaluate.py's consecutive test's, 20001)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    names = args.names or [d.name for d in args.run_dirs]
    if len(names) != len(args.run_dirs):
        raise ValueError(f"--names gives {len(names)} names for {len(args.run_dirs)} run directories")
    for run_dir in args.run_dirs:  # bad input fails before any long test
        run = run_dir / "online" / f"full_seed{run_seed(run_dir)}"
        if not (run / args.checkpoint).exists():
            raise FileNotFoundError(f"no {args.checkpoint} in {run}")
    for run_dir, name in zip(args.run_dirs, names):
        path = args.out / f"{name}.json"
        if path.exists():
            continue
        result = long_test(run_dir.resolve(), args.gap, args.rotations, args.max_steps, args.checkpoint, args.seed_offset)
        write_json(path, result)
        print(name, {k: result[k] for k in ("rotations", "drops", "stalls", "steps", "speed_deg_s", "wall_s")},
              flush=True)


if __name__ == "__main__":
    main()
