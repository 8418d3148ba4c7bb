"""Stage 4: evaluate a trained policy (and optionally the MPC) on fresh plant episodes, and plot.

Loads the actor from ``<run_dir>/online/<ablation>_seed<seed>/checkpoint.pt``, runs
``evaluate.episodes`` policy-only rotation episodes (deterministic actor) on plants seeded apart from
training, times the policy's and the MPC's decision latency, writes ``final.json`` (``evaluate.output``)
next to the checkpoint and the training-curve figure ``<run_dir>/curves.png`` over every online run in ``run_dir``.

    python examples/rotation/evaluate.py ablation=full evaluate.episodes=20 evaluate.mpc_episodes=20
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from torchrl_mpc.collectors import evaluate_rotation
from torchrl_mpc.data import load_learner_state
from plots import plot_runs
from utils import make_learner, make_mpc, make_train_env, write_json


def decision_ms(module, env, n: int = 50) -> float:
    """Median wall time of one decision of ``module`` on measured states of ``env``."""
    td = env.reset()
    times = []
    with torch.no_grad():
        for _ in range(n):
            start = time.perf_counter()
            module(td.clone())
            times.append(1e3 * (time.perf_counter() - start))
    return float(torch.tensor(times).median())


def evaluate(cfg: DictConfig) -> dict:
    e = cfg.evaluate
    if e.episodes < 1 or e.mpc_episodes < 0:
        raise ValueError(f"need evaluate.episodes >= 1 and mpc_episodes >= 0, got {e.episodes}, {e.mpc_episodes}")
    run = Path(cfg.run_dir) / "online" / f"{cfg.ablation.name}_seed{cfg.seed}"
    ckpt = run / e.checkpoint
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint at {ckpt}: run train_online.py ablation={cfg.ablation.name} first "
                                "(snapshot_step<N>.pt files exist for the steps in train's snapshot_steps)")
    actor, sac_loss = make_learner(cfg)
    load_learner_state(ckpt, actor=actor, sac_loss=sac_loss)
    env = make_train_env(cfg, seed_offset=e.seed_offset)
    result = dict(policy=evaluate_rotation(env, actor, episodes=e.episodes, max_steps=cfg.env.max_steps),
                  policy_decision_ms=decision_ms(actor, env))
    if e.mpc_episodes:
        mpc = make_mpc(cfg)
        mpc_env = make_train_env(cfg, seed_offset=e.seed_offset)
        result["mpc"] = evaluate_rotation(mpc_env, mpc, episodes=e.mpc_episodes, max_steps=cfg.env.max_steps)
        result["mpc_decision_ms"] = decision_ms(mpc, mpc_env, n=20)
        if result["mpc"]["rotation_speed_deg_s"] > 0:
            result["speed_ratio_policy_over_mpc"] = (
                result["policy"]["rotation_speed_deg_s"] / result["mpc"]["rotation_speed_deg_s"]
            )
    result["checkpoint"] = e.checkpoint
    write_json(run / e.output, result)
    plot_runs(Path(cfg.run_dir), Path(cfg.run_dir) / "curves.png")
    return result


@hydra.main(config_path="config", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(evaluate(cfg))


if __name__ == "__main__":
    main()
