"""The pretrained policy's reach on a plant: policy-only rotation episodes, mean action and sampled at std 0.3.

The paper's observable: its pretrained (BC + Soft-SARSA) policy reached 140 deg on average over 10 policy-only
trials and completed 0 of 10 full rotations (whether it sampled or took the mean action is not stated, so both are
run). Reach is the largest rotation psi an episode attains before it ends (full turn, drop or the 900-step timeout).

    nice -n 10 .venv/bin/python experiments/plant_fidelity/calibration/pretrained_reach.py LEARNER --gap hardware-v2 \\
        --name NAME [--episodes 10] [--seed 100] [--action-ema 0.5]

LEARNER is a ``pretrain.py`` output (``<run_dir>/pretrain/learner.pt``) or the shipped
``examples/rotation/pretrained/hex45_seed0.pt``. Every row uses the same plant seed, so the same gap draws.
Writes ``results/pretrained_reach_<NAME>.{json,md}``.

``--action-ema ALPHA`` puts :class:`~torchrl_mpc.envs.ActionEMA` between the policy and the plant (the action
interface of the paper's sim-to-real PPO environment, alpha 0.5): a hypothesis test of whether the paper's
hardware filtered its exploration noise before the joints, not a plant setting.
"""
from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mpc.envs import ActionEMA, get_preset, make_env
from torchrl_mpc.modules import make_actor, set_constant_std
from torchrl_mpc.persistence import load_learner_state

HERE = Path(__file__).resolve().parent


def episodes(actor, *, gap: str, seed: int, n: int, sample: bool, action_ema: float | None = None) -> list[dict]:
    wrappers = [functools.partial(ActionEMA, alpha=action_ema)] if action_ema is not None else []
    env = make_env("rotation", gap=gap, seed=seed, wrappers=wrappers)  # the gap is redrawn every reset
    mode = ExplorationType.RANDOM if sample else ExplorationType.DETERMINISTIC
    out = []
    for _ in range(n):
        with torch.no_grad(), set_exploration_type(mode):
            td = env.rollout(900, actor, break_when_any_done=True)
        nxt = td["next"]
        success = bool(nxt["success"][-1])
        out.append(dict(steps=int(td.shape[-1]), success=success, dropped=bool(nxt["dropped"][-1]),
                        reach_deg=round(float(np.degrees(nxt["psi"].max())), 1)))
    env.close()
    return out


def summary(eps: list[dict]) -> dict:
    return dict(episodes=len(eps), full_rotations=sum(e["success"] for e in eps), drops=sum(e["dropped"] for e in eps),
                mean_reach_deg=round(float(np.mean([e["reach_deg"] for e in eps])), 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("learner", type=Path)
    parser.add_argument("--gap", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=100, help="plant seed (a reported seed, not a calibration one)")
    parser.add_argument("--std", type=float, default=0.3, help="the sampled row's constant std (paper: 0.3)")
    parser.add_argument("--action-ema", type=float, default=None,
                        help="an action EMA between policy and plant (alpha in (0, 1]; default: none)")
    args = parser.parse_args()
    get_preset(args.gap)  # a clear error for an unknown preset before any work
    if args.episodes < 1 or not 0 < args.std <= 5:
        parser.error(f"need --episodes >= 1 and --std in (0, 5], got {args.episodes}, {args.std}")
    if args.action_ema is not None and not 0 < args.action_ema <= 1:
        parser.error(f"--action-ema must lie in (0, 1], got {args.action_ema}")
    torch.set_num_threads(1)
    actor = make_actor(60, 16)
    load_learner_state(args.learner, actor=actor)
    rows = []
    for label, sample in (("mean action", False), (f"sampled, std {args.std}", True)):
        if sample:
            set_constant_std(actor, args.std)
        eps = episodes(actor, gap=args.gap, seed=args.seed, n=args.episodes, sample=sample, action_ema=args.action_ema)
        rows.append(dict(policy=label, **summary(eps), per_episode=eps))
        print({k: v for k, v in rows[-1].items() if k != "per_episode"}, flush=True)
    out = HERE / "results" / f"pretrained_reach_{args.name}"  # a name may hold dots: no with_suffix below
    out.parent.mkdir(parents=True, exist_ok=True)
    Path(f"{out}.json").write_text(json.dumps(dict(learner=str(args.learner), gap=args.gap, seed=args.seed,
                                                        action_ema=args.action_ema, rows=rows), indent=1) + "\n")
    ema = "" if args.action_ema is None else f", action EMA alpha {args.action_ema} between policy and plant"
    lines = [f"Learner `{args.learner}` on `{args.gap}` (plant seed {args.seed}, {args.episodes} episodes per row{ema})",
             "",
             "| policy | full rotations | drops | mean reach (deg) |", "|---|---|---|---|"]
    lines += [f"| {r['policy']} | {r['full_rotations']}/{r['episodes']} | {r['drops']} | {r['mean_reach_deg']} |"
              for r in rows]
    Path(f"{out}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
