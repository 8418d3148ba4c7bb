"""Fit a drop predictor on the plant's own rollouts of a trained policy, for the MPC safety shield.

The shield's look-ahead asks the nominal twin whether the policy drops the object; the twin knows nothing of
the reality gap and warns late. This script learns the earlier warning a rig would learn from its logs: it
rolls the run's policy out on calibration plants (``fit.seed_offset``, apart from every evaluation's seeds),
``fit.steps_per_mode`` steps with the deterministic actor and as many with sampled actions (more drops, wider
states), each continuous episode on a fresh reality-gap draw until it drops or runs ``fit.episode_steps``;
labels every step by whether a drop follows within ``fit.horizon`` steps; and fits
:class:`~torchrl_mpc.modules.DropPredictor`, its warning threshold set on held-out episodes for
``fit.false_alarm_rate``. Writes ``online/<run_name>/drop_predictor.pt`` and its report ``drop_predictor.json``
(held-out ROC AUC, false alarms, how far ahead drops were warned of).

    python examples/rotation/fit_drop_predictor.py run_dir=runs/rotation run_name=full_seed0
    python examples/rotation/evaluate.py run_dir=runs/rotation run_name=full_seed0 evaluate.consecutive_rotations=1000 \
        shield.enabled=true shield.drop_predictor=drop_predictor.pt
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from tqdm import tqdm

from torchrl_mpc.persistence import load_learner_state
from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.measured_state import MEASURED_STATE_KEY
from torchrl_mpc.modules import DropPredictor
from torchrl_mpc.modules.drop_predictor import steps_to_drop

from utils import make_learner, write_json


def collect(cfg: DictConfig, actor, exploration: ExplorationType, steps: int, first_seed: int) -> dict:
    """``steps`` plant steps of ``actor``: per step the measured state, the action sent, the episode, its step."""
    f = cfg.fit
    rows = dict(measured=[], action=[], episode=[], step=[])
    dropped_at, episode, total = {}, 0, 0
    with tqdm(total=steps, desc=f"rollouts ({exploration.name.lower()})", mininterval=10) as bar, torch.no_grad(), \
            set_exploration_type(exploration):
        while total < steps:
            env = make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=first_seed + episode,
                           continuous=True, max_episode_steps=f.episode_steps)
            td = env.reset()
            for t in range(min(f.episode_steps, steps - total)):
                td = actor(td)
                rows["measured"].append(td[MEASURED_STATE_KEY].numpy().astype(np.float32))
                rows["action"].append(td["action"].numpy().astype(np.float32))
                rows["episode"].append(episode)
                rows["step"].append(t)
                td = env.step(td)
                total += 1
                bar.update()
                if bool(td["next", "done"]):
                    if bool(td["next", "dropped"]):
                        dropped_at[episode] = t
                    break
                td = step_mdp(td)
            env.close()
            episode += 1
    out = {k: np.stack(v) if k in ("measured", "action") else np.asarray(v) for k, v in rows.items()}
    out["to_drop"] = steps_to_drop(out["episode"], dropped_at, out["step"])
    out["episodes"], out["drops"] = episode, len(dropped_at)
    return out


def fit(cfg: DictConfig) -> dict:
    f = cfg.fit
    if f.steps_per_mode < f.episode_steps or f.episode_steps < 1:
        raise ValueError(f"need fit.episode_steps >= 1 and fit.steps_per_mode >= fit.episode_steps, got "
                         f"{f.episode_steps} and {f.steps_per_mode}")
    if not 0.0 < f.false_alarm_rate < 1.0:
        raise ValueError(f"fit.false_alarm_rate must lie in (0, 1), got {f.false_alarm_rate}")
    if cfg.env.task != "rotation":
        raise ValueError(f"the drop predictor is fitted on the rotation task's continuous episodes; env.task is "
                         f"{cfg.env.task!r}")
    run = Path(cfg.run_dir) / "online" / cfg.run_name
    ckpt = run / f.checkpoint
    if not ckpt.exists():
        raise FileNotFoundError(f"no checkpoint at {ckpt}: train the run first (train_online.py run_name=...)")
    actor, sac_loss = make_learner(cfg)
    load_learner_state(ckpt, actor=actor, sac_loss=sac_loss)
    start = time.perf_counter()
    parts = []
    for i, mode in enumerate((ExplorationType.DETERMINISTIC, ExplorationType.RANDOM)):
        # Each mode on its own seed range (one seed per episode), all above the evaluations' offsets.
        part = collect(cfg, actor, mode, f.steps_per_mode, cfg.seed + f.seed_offset + 10_000 * i)
        part["episode"] = part["episode"] + 10_000 * i  # ids unique across the modes
        parts.append(part)
    collect_s = time.perf_counter() - start
    data = {k: np.concatenate([p[k] for p in parts]) for k in ("measured", "action", "episode", "step", "to_drop")}
    predictor, report = DropPredictor.fit(data["measured"], data["action"], data["to_drop"], data["episode"],
                                          horizon=f.horizon, false_alarm_rate=f.false_alarm_rate,
                                          iterations=f.iterations, seed=cfg.seed)
    out = run / f.output
    predictor.save(out)
    report.update(
        run=cfg.run_name, checkpoint=f.checkpoint, seed_offset=f.seed_offset,
        rollouts={mode: dict(steps=len(p["step"]), episodes=p["episodes"], drops=p["drops"])
                  for mode, p in zip(("deterministic", "sampled"), parts)},
        collect_wall_s=collect_s, fit_wall_s=time.perf_counter() - start - collect_s,
    )
    write_json(out.with_suffix(".json"), report)
    return report


@hydra.main(config_path="config", config_name="fit_drop_predictor", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(json.dumps(fit(cfg), indent=1))


if __name__ == "__main__":
    main()
