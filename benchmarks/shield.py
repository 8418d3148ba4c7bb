"""Decision time of the MPC safety shield on the plant: does the policy behind it fit the 100 ms tick?

Runs a trained policy behind :class:`~torchrl_mpc.modules.SafetyShield` (the evaluation config's shield
settings: 10-step look-ahead on the twin, 10-step MPC chunks) for ``--steps`` control steps of the
consecutive-rotation test on the hardware-like plant, and reports the per-step decision time (the policy,
the look-ahead and, on the MPC's steps, its plan) at p50 / p95 / max, split by who acted. Run it on an idle
machine: on 2 shared cores every other process adds to these times.

    python benchmarks/shield.py --checkpoint runs/paper/online/async_full_seed0/checkpoint [--fallback safer]
        [--drop-predictor runs/safety/online/continuous_low_noise_seed0/drop_predictor.pt]
Writes benchmarks/results/shield.json (with ``--fallback hold|safer``: shield_<fallback>.json; with
``--drop-predictor``, ``_predictor`` added to the name); the last line is
``decision_ms_p50: A decision_ms_p95: B tick_ms: 100``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_mpc.persistence import load_learner_state
from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import SafetyShield, make_actor
from torchrl_mpc.modules.safety_shield import FALLBACKS

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "examples" / "rotation"))
from utils import shield_settings  # noqa: E402  (config/shield as SafetyShield's arguments, as the scripts build it)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "runs/paper/online/async_full_seed0/checkpoint")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=20001)
    parser.add_argument("--fallback", choices=FALLBACKS, default=None,
                        help="what takes over at a predicted drop (default: the evaluation config's)")
    parser.add_argument("--drop-predictor", type=Path, default=None,
                        help="a DropPredictor file (fit_drop_predictor.py): its warnings hand over too")
    parser.add_argument("--out", type=Path, default=None,
                        help="default: benchmarks/results/shield.json, or shield_<fallback>.json with --fallback")
    args = parser.parse_args()
    if args.out is None:
        name = "shield" if args.fallback in (None, "mpc") else f"shield_{args.fallback}"
        name = f"{name}_predictor.json" if args.drop_predictor else f"{name}.json"
        args.out = ROOT / "benchmarks" / "results" / name
    with initialize_config_dir(config_dir=str(ROOT / "examples" / "rotation" / "config"), version_base="1.3"):
        cfg = compose("evaluate")  # the evaluation's shield, MPC and network settings
    actor = make_actor(60, 16, num_cells=tuple(cfg.network.num_cells))
    load_learner_state(args.checkpoint, actor=actor)
    mpc = instantiate(cfg.mpc, twin=cfg.env.obj, task=cfg.env.task, seed=cfg.seed)
    settings = shield_settings(cfg)  # the shield's own keys: the learner's (learn_from_refusals, risk_*) are not its
    if args.fallback is not None:
        settings["fallback"] = args.fallback
    if args.drop_predictor is not None:
        settings["drop_predictor"] = str(args.drop_predictor)
    shield = SafetyShield(actor, mpc, **settings)
    env = make_env("rotation", gap="hardware-like", seed=args.seed, continuous=True, max_episode_steps=args.steps)
    by_controller = {0: [], 1: []}
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(args.steps):
            td = env.step(shield(td))
            by_controller[int(td["controller"])].append(float(td["shield_ms"]))
            td = env.reset() if td["next", "done"].any() else step_mdp(td)
    every = by_controller[0] + by_controller[1]
    pct = lambda x: {f"p{q}": round(float(np.percentile(x, q)), 2) for q in (50, 95, 100)} if x else {}  # noqa: E731
    checkpoint = args.checkpoint.resolve()
    shown = checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint
    result = dict(steps=args.steps, checkpoint=str(shown), shield=settings,
                  decision_ms=pct(every), policy_steps_ms=pct(by_controller[0]), mpc_steps_ms=pct(by_controller[1]),
                  mpc_share=round(len(by_controller[1]) / len(every), 4), interventions=shield.stats["interventions"],
                  hold_steps=shield.stats["hold_steps"], predictor_interventions=shield.stats["predictor_interventions"],
                  over_tick=int(sum(t > 100.0 for t in every)), tick_ms=100.0, torch_threads=torch.get_num_threads(),
                  cpu_count=os.cpu_count())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    os.replace(tmp, args.out)
    print(json.dumps(result, indent=2))
    print(f"decision_ms_p50: {result['decision_ms']['p50']} decision_ms_p95: {result['decision_ms']['p95']} tick_ms: 100")


if __name__ == "__main__":
    main()
