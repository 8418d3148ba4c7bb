"""How early does the risk critic warn before a real drop, and how often does it warn where none follows?

Reads a learner checkpoint that holds a risk critic (``train_online.py ... shield.risk_critic=true``: the
``risk_loss`` entry beside the actor), and a log of plant steps: either one written earlier (``--log``) or one it
collects first with the checkpoint's actor on continuous episodes of a plant preset (``--collect-steps``, one
reality-gap draw per episode from ``--seed`` on; ``--save-log`` keeps it). For every step it scores the risk
critic's drop probability of the action that was sent, and for each threshold it reports:

- ``lead``: per drop, how many steps before it the earliest warning inside the ``--horizon`` steps before it came
  (0: warned on the step whose action dropped it; none: not warned), as the share of drops warned at least 1, 5
  and 10 steps ahead and the median lead of those warned;
- ``false_alarm_rate``: the share of steps further than ``--far-steps`` from any drop (every step of an episode
  without one) on which it warned (the DropPredictor's report counts the same way, 30 steps).

A log is a ``torch.save`` file of a dict of tensors, one row per step: ``observation`` ``(N, 60)``, ``action``
``(N, 16)``, ``episode`` and ``step`` (int64), and ``dropped`` (bool: the step's action ended in a drop). A rig's
own log in that format works too.

    .venv/bin/python experiments/safety_learning/measure_risk_warning.py \\
        --checkpoint runs/rotation/online/full_seed0/checkpoint --collect-steps 20000 --gap hardware-like \\
        --seed 50000 --save-log experiments/safety_learning/logs/full_seed0.pt \\
        --out experiments/safety_learning/results/full_seed0.json

tests/test_safety_learning.py checks its counting on a hand-made log; the README says what has been measured with it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_mpc.envs import TASKS, make_env
from torchrl_mpc.envs.task import HandTaskEnv
from torchrl_mpc.modules import RunningQuantile, make_actor, make_critic
from torchrl_mpc.modules.drop_predictor import steps_to_drop
from torchrl_mpc.objectives import RiskCriticLoss
from torchrl_mpc.persistence import apply_learner_state, load_learner_file, write_json

LOG_KEYS = ("observation", "action", "episode", "step", "dropped")


def load_learner(path: Path):
    """The checkpoint's actor and risk critic, built at the sizes its config names."""
    state = load_learner_file(path)
    if "risk_loss" not in state:
        raise SystemExit(f"{path} holds no risk critic (saved entries: {sorted(state)}): train with "
                         "shield.risk_critic=true")
    config = state.get("config", {})
    cells = tuple(config.get("network", {}).get("num_cells", (256, 256)))
    shield = config.get("shield", {})
    obs_dim = TASKS[config.get("env", {}).get("task", "rotation")].obs_dim
    actor = make_actor(obs_dim, 16, num_cells=cells)
    risk = RiskCriticLoss(make_critic(obs_dim, 16, num_cells=cells, ensemble_size=1, out_key="risk_logit"), actor,
                          gamma=shield.get("risk_gamma", 0.9), failure_reward=HandTaskEnv.drop_penalty)
    apply_learner_state(state, source=str(path), actor=actor, risk_loss=risk)
    return actor, risk


def collect(actor, steps: int, *, gap: str, seed: int, episode_steps: int) -> dict:
    """``steps`` plant steps of the deterministic actor on continuous episodes, one plant seed per episode."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    rows = {k: [] for k in LOG_KEYS}
    episode, total = 0, 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while total < steps:
            env = make_env("rotation", gap=gap, seed=seed + episode, continuous=True, max_episode_steps=episode_steps)
            td = env.reset()
            for t in range(min(episode_steps, steps - total)):
                td = actor(td)
                rows["observation"].append(td["observation"].clone())
                rows["action"].append(td["action"].clone())
                td = env.step(td)
                rows["episode"].append(episode)
                rows["step"].append(t)
                rows["dropped"].append(bool(td["next", "dropped"]))
                total += 1
                if bool(td["next", "done"]):
                    break
                td = step_mdp(td)
            env.close()
            episode += 1
    return dict(observation=torch.stack(rows["observation"]), action=torch.stack(rows["action"]),
                episode=torch.tensor(rows["episode"]), step=torch.tensor(rows["step"]),
                dropped=torch.tensor(rows["dropped"]))


def risk_of(risk: RiskCriticLoss, log: dict, batch: int = 4096) -> np.ndarray:
    with torch.no_grad():
        parts = []
        for i in range(0, len(log["action"]), batch):
            obs, action = log["observation"][i:i + batch].float(), log["action"][i:i + batch].float()
            parts.append(risk.risk(TensorDict({"observation": obs, "action": action}, [len(action)])))
    return torch.cat(parts).numpy()


def warning_report(score: np.ndarray, to_drop: np.ndarray, threshold, *, horizon: int, far_steps: int) -> dict:
    """The lead of the warnings before each drop and the false alarms, at one threshold (a number, or one per row).

    ``to_drop`` is :func:`~torchrl_mpc.modules.drop_predictor.steps_to_drop` (0 on the step whose action dropped it).

    Examples:
        >>> to_drop = np.array([5, 4, 3, 2, 1, 0, 99, 99])  # one drop at row 5; rows 6-7 far from any
        >>> score = np.array([0.0, 0.0, 0.9, 0.9, 0.0, 0.9, 0.9, 0.0])
        >>> r = warning_report(score, to_drop, 0.5, horizon=4, far_steps=30)
        >>> r["drops"], r["leads"], r["false_alarm_rate"]
        (1, [3], 0.5)
    """
    warn = score > threshold
    leads = []
    for end in np.flatnonzero(to_drop == 0):  # each drop's last row
        window = []
        for row in range(end, max(end - horizon - 1, -1), -1):
            if to_drop[row] > horizon or (row < end and to_drop[row] <= to_drop[row + 1]):
                break  # out of the window, or another episode
            window.append(row)
        warned = [int(to_drop[r]) for r in window if warn[r]]
        leads.append(max(warned) if warned else None)
    far = to_drop > far_steps
    warned_leads = [lead for lead in leads if lead is not None]
    return dict(threshold=threshold, drops=len(leads), leads=leads,
                warned_share={f">={k}": (sum(lead >= k for lead in warned_leads) / len(leads) if leads else None)
                              for k in (1, 5, 10)},
                median_lead=float(np.median(warned_leads)) if warned_leads else None,
                false_alarm_rate=float(warn[far].mean()) if far.any() else None, far_steps_counted=int(far.sum()))


def running_thresholds(score: np.ndarray, quantile: float, window: int) -> np.ndarray:
    """The shield's adaptive threshold at each step of the log (``shield.risk_quantile``): the ``quantile`` of the
    scores of the ``window`` steps before it, as :class:`~torchrl_mpc.modules.RunningQuantile` computes it (``inf``
    until the window is full: no warning yet). The log's rows are the plant's steps in order, episodes one after
    another, as one shield would see them on a rig that runs them back to back.

    Examples:
        >>> running_thresholds(np.array([0.0, 1.0, 2.0, 3.0]), 0.5, 2).tolist()
        [inf, inf, 0.5, 1.5]
    """
    rq = RunningQuantile(quantile, window=window)
    out = np.empty(len(score))
    for i, value in enumerate(score):
        threshold = rq.threshold
        out[i] = np.inf if threshold is None else threshold
        rq.add(torch.tensor([value]))  # the shield's warn(): judged against the threshold above, then added
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a learner checkpoint (directory or file)")
    parser.add_argument("--log", type=Path, help="a log of plant steps (see above); else --collect-steps")
    parser.add_argument("--collect-steps", type=int, default=0, help="plant steps to collect with the actor first")
    parser.add_argument("--gap", default="hardware-like", help="the plant preset of the collected episodes")
    parser.add_argument("--seed", type=int, default=50_000, help="the first plant seed (one per episode)")
    parser.add_argument("--episode-steps", type=int, default=3000, help="the longest collected episode")
    parser.add_argument("--save-log", type=Path, help="keep the collected log here")
    parser.add_argument("--thresholds", default="0.1,0.3,0.5,0.7,0.9")
    parser.add_argument("--quantiles", default="", help="also the adaptive rule (shield.risk_quantile) at these "
                        "quantiles, e.g. 0.95,0.99")
    parser.add_argument("--window", type=int, default=2000, help="the adaptive rule's window (shield.risk_window)")
    parser.add_argument("--horizon", type=int, default=30, help="steps before a drop in which a warning counts")
    parser.add_argument("--far-steps", type=int, default=30, help="steps further than this from a drop are negatives")
    parser.add_argument("--out", type=Path, help="write the report (JSON) here")
    args = parser.parse_args(argv)
    if (args.log is None) == (args.collect_steps <= 0):
        parser.error("give a --log or --collect-steps N, one of them")
    try:  # bad rules fail here, before any step is collected
        quantiles = [float(q) for q in filter(None, args.quantiles.split(","))]
        for q in quantiles:
            RunningQuantile(q, window=args.window)
    except ValueError as err:
        parser.error(f"--quantiles {args.quantiles!r} --window {args.window}: {err}")
    actor, risk = load_learner(args.checkpoint)
    if args.log is not None:
        log = torch.load(args.log, weights_only=True)
        missing = [k for k in LOG_KEYS if k not in log]
        if missing:
            raise SystemExit(f"{args.log} lacks {missing}: a log holds {list(LOG_KEYS)}")
    else:
        log = collect(actor, args.collect_steps, gap=args.gap, seed=args.seed, episode_steps=args.episode_steps)
        if args.save_log is not None:
            args.save_log.parent.mkdir(parents=True, exist_ok=True)
            torch.save(log, args.save_log)
    episode, step, dropped = (log[k].numpy() for k in ("episode", "step", "dropped"))
    dropped_at = {int(e): int(s) for e, s in zip(episode[dropped], step[dropped])}
    to_drop = steps_to_drop(episode, dropped_at, step)
    score = risk_of(risk, log)
    report = dict(checkpoint=str(args.checkpoint), log=str(args.log) if args.log else None,
                  collected=dict(steps=args.collect_steps, gap=args.gap, seed=args.seed) if args.log is None else None,
                  steps=int(len(score)), episodes=int(len(np.unique(episode))), drops=len(dropped_at),
                  horizon=args.horizon, far_steps=args.far_steps,
                  risk_quantiles={q: float(np.quantile(score, q)) for q in (0.5, 0.9, 0.99)},
                  thresholds=[warning_report(score, to_drop, float(t), horizon=args.horizon, far_steps=args.far_steps)
                              for t in args.thresholds.split(",")],
                  window=args.window,
                  quantiles=[dict(warning_report(score, to_drop, running_thresholds(score, q, args.window),
                                                 horizon=args.horizon, far_steps=args.far_steps),
                                  threshold=None, quantile=q)
                             for q in quantiles])
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    result = main()
    json.dump({k: v for k, v in result.items() if k != "thresholds"}, sys.stdout, indent=1)
    for row in result["thresholds"] + result["quantiles"]:
        rule = f"threshold {row['threshold']}" if row["threshold"] is not None else f"quantile {row['quantile']}"
        print(f"\n{rule}: warned {row['warned_share']}, median lead {row['median_lead']}, "
              f"false alarms {row['false_alarm_rate']}")
