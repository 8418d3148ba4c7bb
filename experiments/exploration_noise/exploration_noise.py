"""How much exploration noise does the plant take? A learner's policy at several constant stds, on the plant.

The online stage collects with the actor's stochastic policy: after pretraining, a tanh-Gaussian with the
constant std set after BC (paper: 0.3). This runs a learner's policy for EPISODES rotation episodes per
std on the hardware-like plant (the same seeds for every std), sampling its actions as the collector does,
and once with the mean action (the evaluation protocol). It also gives the policy's entropy at each std on
the states of an MPC dataset, against SAC's target entropy (config/sac: -16).

    python experiments/exploration_noise/exploration_noise.py examples/rotation/pretrained/hex45_seed0.pt --mpc-data runs/demo
Writes experiments/exploration_noise/<name>.json and <name>.md; the last line is the summary.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_mpc.persistence import CheckpointError, load_learner_state, load_mpc_buffer, write_json
from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import make_actor, set_constant_std

OUT = Path(__file__).resolve().parent  # this experiment's folder


def episodes(actor, *, seed: int, n: int, sample: bool) -> list[dict]:
    """``n`` policy-only episodes on one hardware-like plant (its gap redrawn per episode, as in evaluation)."""
    env = make_env("rotation", gap="hardware-like", seed=seed)
    mode = ExplorationType.RANDOM if sample else ExplorationType.DETERMINISTIC
    out = []
    for _ in range(n):
        with torch.no_grad(), set_exploration_type(mode):
            td = env.rollout(900, actor, break_when_any_done=True)
        success = bool(td["next", "success"][-1])
        out.append(dict(steps=td.shape[-1], success=success,
                        drop=bool(td["next", "terminated"][-1]) and not success,
                        max_rotation_deg=round(float(np.degrees(td["next", "psi"].max())), 1)))
    env.close()
    return out


def entropy(actor, observations: torch.Tensor, samples: int = 8) -> float:
    """Monte-Carlo entropy of the tanh-Gaussian policy, averaged over ``observations``."""
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = TensorDict({"observation": observations}, [len(observations)])
        return float(-torch.stack([actor(td.clone())["action_log_prob"] for _ in range(samples)]).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("learner", type=Path, help="a learner file or a run's checkpoint/ directory")
    parser.add_argument("--mpc-data", type=Path, required=True, help="a run_dir with mpc_data/dataset (for the entropy)")
    parser.add_argument("--stds", type=float, nargs="+", default=[0.05, 0.1, 0.135, 0.2, 0.3])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=100, help="plant seed (evaluation uses seed + 10,000 in training)")
    parser.add_argument("--name", default="pretrained_hex45_seed0")
    args = parser.parse_args()
    if args.episodes < 1 or any(not 0 < s <= 5 for s in args.stds):
        parser.error(f"need --episodes >= 1 and stds in (0, 5], got {args.episodes} and {args.stds}")
    try:
        buffer, _ = load_mpc_buffer(args.mpc_data)
    except (FileNotFoundError, CheckpointError) as error:
        parser.error(str(error))
    torch.set_num_threads(1)
    observations = buffer[: len(buffer)]["observation"]

    actor = make_actor(60, 16)
    load_learner_state(args.learner, actor=actor)
    rows = [dict(std="mean action", sampled=False, **summary(episodes(actor, seed=args.seed, n=args.episodes, sample=False)))]
    for std in args.stds:
        set_constant_std(actor, std)
        eps = episodes(actor, seed=args.seed, n=args.episodes, sample=True)
        rows.append(dict(std=std, sampled=True, entropy=round(entropy(actor, observations), 2), **summary(eps)))
        print(rows[-1], flush=True)
    result = dict(learner=str(args.learner), plant="hardware-like", seed=args.seed, episodes=args.episodes,
                  sac_target_entropy=-16, rows=rows)
    OUT.mkdir(parents=True, exist_ok=True)
    write_json(OUT / f"{args.name}.json", result)
    lines = [f"# Exploration noise on the plant: {args.name}", "",
             f"`python experiments/exploration_noise/exploration_noise.py {args.learner} --mpc-data {args.mpc_data} "
             f"--episodes {args.episodes} --seed {args.seed} --name {args.name}`", "",
             f"{args.episodes} policy-only rotation episodes per row on the hardware-like plant (seed {args.seed}, the same "
             "draws for every row); actions sampled from the tanh-Gaussian at a constant std, as the collector does, or "
             "the mean action, as evaluation does. Entropy: on the MPC dataset's states (SAC's target: -16).", "",
             "| std | entropy | successes | drops | mean max rotation (deg) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['std']} | {r.get('entropy', '')} | {r['successes']}/{r['episodes']} | {r['drops']} | "
                     f"{r['mean_max_rotation_deg']} |")
    (OUT / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("; ".join(f"std {r['std']}: {r['successes']}/{r['episodes']} successes, {r['drops']} drops" for r in rows))


def summary(eps: list[dict]) -> dict:
    return dict(episodes=len(eps), successes=sum(e["success"] for e in eps), drops=sum(e["drop"] for e in eps),
                mean_max_rotation_deg=round(float(np.mean([e["max_rotation_deg"] for e in eps])), 1))


if __name__ == "__main__":
    main()
