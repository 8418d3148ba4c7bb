"""How large is SAC's entropy term in the critics' target, against the rewards, at the online stage's exploration std?

SAC backs up ``r + gamma * (min Q(s', a') - alpha * log pi(a' | s'))``. For a tanh-Gaussian policy the log-prob is
``sum_j [log N(u_j) - log(1 - tanh(u_j)^2)]``: far above 0 for a narrow std, so ``-alpha * log pi`` is then a cost
paid at every step that is not terminal. This samples the learner's actor at several stds (its mean kept, the std
made constant as ``online.start_std`` does) on every state of an MPC dataset, and sets the term's mean per step
beside the dataset's mean reward per step and the drop penalty.

    python experiments/critic_conservatism/soft_term_probe.py --mpc-data /work/runs/cql/base_seed71000 \\
        --learner examples/rotation/pretrained/hex45_seed0.pt --out experiments/critic_conservatism/results/soft_term_seed71000
Writes <out>.json and <out>.md; the last line is the summary.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "collapse"))
from collapse_diagnosis import load, mpc_steps  # noqa: E402  (as the collapse study)

from torchrl_mpc.envs.task import HandTaskEnv  # noqa: E402
from torchrl_mpc.modules import set_constant_std  # noqa: E402
from torchrl_mpc.modules.actor import tanh_normal_rsample  # noqa: E402
from torchrl_mpc.persistence import mpc_dataset_path, write_json  # noqa: E402

STDS = (0.3, 0.135, 0.05)  # the paper's BC std, SAC's entropy target -16 here, the small scale's start_std
ALPHAS = (("the online temperature's start (sac.alpha_init)", 0.05),
          ("Soft-SARSA's backup temperature (alpha_eff)", 0.02))
GAMMA = 0.995  # config/sac


def log_probs(actor, observations: torch.Tensor, std: float, samples: int = 4) -> torch.Tensor:
    """``[samples * N]`` log-probs of fresh actions at a constant ``std`` (the loss's own closed form)."""
    set_constant_std(actor, std)
    with torch.no_grad():
        out = actor(TensorDict({"observation": observations}, [len(observations)]))
        loc, scale = out["loc"], out["scale"]
        return torch.cat([tanh_normal_rsample(loc, scale)[1] for _ in range(samples)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mpc-data", type=Path, required=True, help="a run folder with mpc_data/")
    parser.add_argument("--learner", type=Path, required=True, help="a learner file (its actor is sampled)")
    parser.add_argument("--out", type=Path, required=True, help="output path without extension")
    args = parser.parse_args()
    if not args.learner.is_file():
        parser.error(f"--learner {args.learner} is not a file")
    steps = mpc_steps(parser, args.mpc_data)  # read once: the states to sample at and the rewards to compare with
    observations, reward = steps["observation"], steps["next", "reward"].reshape(-1)
    torch.manual_seed(0)
    actor, _ = load(args.learner)
    rows = []
    for std in STDS:
        mean_log_prob = float(log_probs(actor, observations, std).mean())
        rows.append(dict(std=std, entropy=round(-mean_log_prob, 1),
                         term_per_step={name: round(alpha * mean_log_prob, 2) for name, alpha in ALPHAS}))
    result = dict(mpc_data=str(mpc_dataset_path(args.mpc_data)), learner=str(args.learner), states=len(observations),
                  mpc_reward_per_step=round(float(reward.mean()), 3), drop_penalty=HandTaskEnv.drop_penalty,
                  gamma=GAMMA, rows=rows)
    write_json(args.out.with_suffix(".json"), result)
    names = [name for name, _ in ALPHAS]
    lines = [f"# SAC's entropy term in the critics' target: {args.learner.name} on {len(observations)} MPC states", "",
             f"`python experiments/critic_conservatism/soft_term_probe.py --mpc-data {args.mpc_data} "
             f"--learner {args.learner} --out {args.out}`", "",
             f"The MPC data's mean reward per step: {result['mpc_reward_per_step']}; a drop: {HandTaskEnv.drop_penalty:g} "
             f"once, and the episode ends. A cost c at every step sums to c / (1 - gamma) = {1 / (1 - GAMMA):.0f} c "
             "over an endless episode.", "",
             "| std | entropy (tanh's correction included) | " + " | ".join(
                 f"alpha log pi per step at {name}" for name in names) + " |",
             "|---|---|" + "---|" * len(names)]
    for row in rows:
        lines.append(f"| {row['std']:g} | {row['entropy']:g} | " + " | ".join(
            f"{row['term_per_step'][name]:g}" for name in names) + " |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    start = rows[-1]["term_per_step"][names[0]]
    print(f"at std {rows[-1]['std']:g} the entropy term costs {start:g} a step at alpha 0.05 "
          f"(MPC reward per step {result['mpc_reward_per_step']:g})")


if __name__ == "__main__":
    main()
