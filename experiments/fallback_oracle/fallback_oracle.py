"""Could any fallback save the object with a perfect warning? Replays each plant drop from before it happened.

The safety shield hands over when its warning fires; every shielded drop so far came with the fallback in
charge. This asks what an earlier warning could buy at best. It runs a learner's deterministic policy on
calibration plants (continuous episodes, seeds apart from every evaluation's) and keeps a copy of the plant
(its MuJoCo state, latency queue and noise generators: the whole gymnasium env) at each of the last
``max(--leads)`` steps. At each drop, for each lead k, it restores the plant as it was k steps before the drop
and lets a fallback take over there, as the shield would, then hands back to the policy:

- ``policy``: nobody takes over (the replay check: it must drop again at the same step);
- ``mpc``: the MPC (the evaluation config's), a 10-step chunk from its prior, as the shield's fallback;
- ``hold``: the last joint command held for 10 steps (the ``hold`` fallback);
- ``mpc_throughout``: the MPC keeps control for the whole window.

A fallback saves the drop when the object is still in the hand ``--after`` steps past the original drop step.
A perfect warning k steps ahead, with these fallbacks, can do no better than the saved share.

    python experiments/fallback_oracle/fallback_oracle.py runs/safety/online/continuous_low_noise_seed0/checkpoint --drops 40
Writes experiments/fallback_oracle/<name>.json and results.md; the last line is the summary.
"""
from __future__ import annotations

import argparse
import copy
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_mpc.persistence import load_learner_state, write_json
from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.measured_state import MEASURED_STATE_KEY
from torchrl_mpc.modules import make_actor
from torchrl_mpc.modules.safety_shield import _holding

HERE = Path(__file__).resolve().parent  # this experiment's folder
ROOT = HERE.parents[1]
FALLBACKS = ("policy", "mpc", "hold", "mpc_throughout")
CHUNK = 10  # the shield's chunk_length (config/shield)


def make_plant(seed: int, steps: int):
    return make_env("rotation", obj="hex45", gap="hardware-like", seed=seed, continuous=True, max_episode_steps=steps)


def replay(spare, snapshot, td, fallback: str, steps: int, actor, mpc) -> int | None:
    """Run ``steps`` steps from ``snapshot`` (the gym env) and ``td`` with ``fallback`` in charge first; the step
    (from the snapshot) at which the object dropped, or None."""
    spare.base_env._env = copy.deepcopy(snapshot)
    td = td.clone()
    for step in range(steps):
        in_charge = fallback if (fallback == "mpc_throughout" or step < CHUNK) else "policy"
        if in_charge in ("mpc", "mpc_throughout"):
            td["is_init"] = torch.tensor([step == 0])  # a new chunk starts from the MPC's prior, as in the shield
            td = mpc(td)
        elif in_charge == "hold":  # the shield's hold fallback
            td["action"] = torch.as_tensor(_holding(td[MEASURED_STATE_KEY].numpy()), dtype=torch.float32)
        else:
            td = actor(td)
        td = spare.step(td)
        if bool(td["next", "done"]):
            return step if bool(td["next", "dropped"]) else None
        td = step_mdp(td)
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a learner: a run's checkpoint/ directory or a learner file")
    parser.add_argument("--drops", type=int, default=40, help="stop after this many drops")
    parser.add_argument("--leads", type=int, nargs="+", default=[2, 5, 10, 20, 30])
    parser.add_argument("--after", type=int, default=30, help="steps past the drop the object must still be held")
    parser.add_argument("--episode-steps", type=int, default=3000)
    parser.add_argument("--max-steps", type=int, default=200_000, help="cap on the policy's plant steps")
    parser.add_argument("--seed", type=int, default=60_000, help="first calibration plant seed (one per episode)")
    parser.add_argument("--name", default="continuous_low_noise_seed0")
    args = parser.parse_args()
    if args.drops < 1 or min(args.leads) < 1 or args.after < 1:
        raise ValueError(f"need --drops, --leads and --after >= 1, got {args.drops}, {args.leads}, {args.after}")
    with initialize_config_dir(config_dir=str(ROOT / "examples" / "rotation" / "config"), version_base="1.3"):
        cfg = compose("evaluate")  # the evaluation's MPC and network settings
    actor = make_actor(60, 16, num_cells=tuple(cfg.network.num_cells))
    load_learner_state(args.checkpoint, actor=actor)  # fails here, before any rollout, on a bad checkpoint
    mpc = instantiate(cfg.mpc, twin=cfg.env.obj, task=cfg.env.task, seed=cfg.seed)
    spare = make_plant(args.seed - 1, args.episode_steps)
    spare.reset()
    lead_max = max(args.leads)
    drops, steps, episode, start = [], 0, 0, time.perf_counter()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while len(drops) < args.drops and steps < args.max_steps:
            plant = make_plant(args.seed + episode, args.episode_steps)
            td = plant.reset()
            history = deque(maxlen=lead_max)  # (gym env copy, tensordict) before each of the last steps
            dropped, drop_step = False, None
            for t in range(args.episode_steps):
                history.append((copy.deepcopy(plant.base_env._env), td.clone()))
                td = plant.step(actor(td))
                steps += 1
                if bool(td["next", "done"]):
                    dropped, drop_step = bool(td["next", "dropped"]), t
                    break
                td = step_mdp(td)
            if dropped:
                row = dict(episode=episode, seed=args.seed + episode, step=drop_step, outcome={})
                for k in args.leads:
                    if k > len(history):
                        continue
                    snapshot, before = history[-k]
                    # the drop came at replay step k - 1; saved = no drop within k - 1 + after steps
                    row["outcome"][k] = {f: replay(spare, snapshot, before, f, k + args.after, actor, mpc)
                                         for f in FALLBACKS}
                drops.append(row)
                print(f"drop {len(drops)} (episode {episode}, step {drop_step}):",
                      {k: {f: v for f, v in o.items()} for k, o in row["outcome"].items()},
                      f"{time.perf_counter() - start:.0f} s", flush=True)
            episode += 1

    saved = {k: {f: [r["outcome"][k][f] is None for r in drops if k in r["outcome"]] for f in FALLBACKS}
             for k in args.leads}
    reproduced = [r["outcome"][k]["policy"] == k - 1 for r in drops for k in r["outcome"]]
    result = dict(checkpoint=str(args.checkpoint), drops=len(drops), policy_steps=steps, leads=args.leads,
                  after=args.after, chunk=CHUNK, first_seed=args.seed, episodes=episode,
                  replays_reproducing_the_drop=f"{sum(reproduced)} of {len(reproduced)}",
                  saved_share={k: {f: float(np.mean(v)) if v else None for f, v in by.items()}
                               for k, by in saved.items()},
                  saved_count={k: {f: f"{sum(v)} of {len(v)}" for f, v in by.items()} for k, by in saved.items()},
                  per_drop=drops, wall_s=time.perf_counter() - start)
    write_json(HERE / f"{args.name}.json", result)
    write_results(HERE)
    best = max(args.leads)
    print(f"saved_share_at_lead{best}: " + " ".join(f"{f}={result['saved_share'][best][f]:.2f}" for f in FALLBACKS))


def write_results(out: Path) -> None:
    import json

    rows = ["# Could a fallback save the object with a perfect warning?", "",
            "Made by `experiments/fallback_oracle/fallback_oracle.py` (its docstring has the protocol): each plant drop of "
            "the learner's deterministic policy on calibration plants is replayed from a copy of the plant k steps "
            f"before it, with a fallback taking over there ({CHUNK}-step chunk, then the policy; or the MPC throughout). "
            "Saved: the object still in the hand the stated number of steps after the original drop step. The policy column is "
            "the replay check: a replay with nobody taking over must drop again.", ""]
    for f in sorted(out.glob("*.json")):
        r = json.loads(f.read_text())
        rows += [f"## {f.stem}", "",
                 f"{r['drops']} drops in {r['policy_steps']} policy steps ({r['episodes']} episodes from seed "
                 f"{r['first_seed']}); saved = held {r['after']} steps past the drop; replays that dropped again at "
                 f"the same step with nobody taking over: {r['replays_reproducing_the_drop']}.", "",
                 "| lead (steps before the drop) | " + " | ".join(FALLBACKS) + " |",
                 "|---|" + "---|" * len(FALLBACKS)]
        for k, by in r["saved_count"].items():
            rows.append(f"| {k} | " + " | ".join(by[f] for f in FALLBACKS) + " |")
        rows.append("")
    (out / "results.md").write_text("\n".join(rows))


if __name__ == "__main__":
    main()
