"""What happens while a shielded learner stalls: every step of a consecutive-rotation test behind the shield.

The 1000-rotation test of ``../safety_learning`` ended 86 runs behind the shield as stalls (60 s without a
rotation) against 9 alone. This probe runs the same test (``evaluate.py``'s consecutive test: the same plant seed,
the same shield built from the run's config) for ``--rotations`` rotations and writes one row per step:
who was in charge, whether the shield took over and on which signal, the rotation angle ``psi`` and the
rotations done. ``stall_report.py`` reads the CSV.

    python experiments/shield_handback/stall_probe.py /work/runs/ablation/mild_refusals_seed1 --seed 1 \
        --rotations 100 --out /work/runs/handback/probe_seed1.csv [hydra overrides ...]

The overrides are ``evaluate.py``'s (``shield.risk_quantile=null`` turns the risk warning off, for example);
``long_test.sh``'s are applied first.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "examples" / "rotation"))

from torchrl_mpc.envs import make_env  # noqa: E402
from torchrl_mpc.keys import SHIELD_CAUSES  # noqa: E402
from torchrl_mpc.persistence import load_learner_state  # noqa: E402
from utils import make_learner, make_risk_loss, make_shield, risk_warning, shield_settings  # noqa: E402

LONG_TEST = ["ablation=full", "mpc.w_overspeed=1", "evaluate.checkpoint=best.pt",
             "shield.enabled=true", "shield.risk_critic=true", "shield.risk_quantile=0.99"]
FIELDS = ["step", "run", "controller", "intervened", "cause", "hold", "psi", "rotations", "dropped", "stalled",
          "shield_ms"]


def build(run_dir: Path, seed: int, gap: str, overrides: list[str]):
    with initialize_config_dir(str(ROOT / "examples" / "rotation" / "config"), version_base="1.3"):
        cfg = compose("evaluate", [f"run_dir={run_dir}", f"seed={seed}", f"env.gap={gap}", *LONG_TEST, *overrides])
    ckpt = Path(cfg.run_dir) / "online" / cfg.run_name / cfg.evaluate.checkpoint
    actor, sac_loss = make_learner(cfg)
    load_learner_state(ckpt, actor=actor, sac_loss=sac_loss)
    risk_network = None
    if risk_warning(cfg):
        risk_loss = make_risk_loss(cfg, actor)
        load_learner_state(ckpt, risk_loss=risk_loss)
        risk_network = risk_loss.risk_network
    return cfg, actor, make_shield(cfg, actor, risk_network=risk_network)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--rotations", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=60000)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--gap", default="hardware-v2", help="the plant's reality gap (the run's)")
    parser.add_argument("--alone", action="store_true", help="the learner alone, without the shield")
    parser.add_argument("overrides", nargs="*")
    args = parser.parse_args()
    cfg, actor, shield = build(args.run_dir.resolve(), args.seed, args.gap, args.overrides)
    shielded = not args.alone
    policy = shield if shielded else actor
    e = cfg.evaluate
    env = make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + e.seed_offset + 1,
                   continuous=True, max_episode_steps=e.consecutive_max_steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    start, step, run, rotations, since = time.perf_counter(), 0, 0, 0, 0
    summary = dict(drops=0, stalls=0)
    with open(args.out, "w", newline="") as f, torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        writer = csv.DictWriter(f, FIELDS)
        writer.writeheader()
        td = env.reset()
        done_in_run = 0
        while rotations < args.rotations and step < args.max_steps:
            td = env.step(policy(td))
            step += 1
            since += 1
            nxt = td["next"]
            if int(nxt["rotations"]) > done_in_run:
                done_in_run = int(nxt["rotations"])
                rotations += 1
                since = 0
            dropped = bool(nxt["done"].any()) and bool(nxt["dropped"])
            stalled = since >= e.consecutive_stall_steps
            writer.writerow(dict(step=step, run=run, controller=int(td["controller"]) if shielded else 0,
                                 intervened=int(td["shield_intervened"]) if shielded else 0,
                                 cause=SHIELD_CAUSES[int(td["shield_cause"])]
                                 if shielded and int(td["shield_intervened"]) else "",
                                 hold=int(td["shield_hold"]) if shielded else 0,
                                 psi=round(float(nxt["psi"]), 4), rotations=rotations, dropped=int(dropped),
                                 stalled=int(stalled), shield_ms=round(float(td["shield_ms"]), 2) if shielded else 0))
            if bool(nxt["done"].any()) or stalled:
                summary["drops"] += dropped
                summary["stalls"] += stalled
                run, since, done_in_run = run + 1, 0, 0
                td = env.reset()
            else:
                td = step_mdp(td)
    summary.update(rotations=rotations, steps=step, wall_s=time.perf_counter() - start,
                   shield=None if args.alone else shield_settings(cfg), **({} if args.alone else shield.stats))
    args.out.with_suffix(".json").write_text(json.dumps(summary, indent=1, default=str))
    print(json.dumps(summary, default=str))


if __name__ == "__main__":
    main()
