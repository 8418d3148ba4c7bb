"""Stage 4: evaluate a trained policy (and optionally the MPC) on fresh plant episodes, and plot.

Loads the actor from the run's last checkpoint, ``<run_dir>/online/<run_name>/checkpoint/`` (``run_name``
defaults to ``<ablation>_seed<seed>``; ``evaluate.checkpoint`` picks another there, e.g. a snapshot file, or
``best.pt``, the best periodic evaluation's learner of a run trained with ``eval.keep_best=true``)
and, on plants seeded apart from training:

- runs ``evaluate.episodes`` policy-only rotation episodes with the deterministic actor, or, with
  ``evaluate.until_successes=N``, episodes until N succeed (the paper's "20 rotations" protocol;
  ``episodes`` then caps the trials), and the same for the MPC when ``evaluate.mpc_episodes > 0``;
- optionally ``evaluate.consecutive_rotations`` rotations in a row on a continuous episode (a drop
  resets and is counted, as on a rig), and with ``shield.enabled=true`` the same test again on the same
  plant seed with the policy behind the MPC safety shield (:class:`~torchrl_mpc.modules.SafetyShield`);
- optionally ``evaluate.time_to_fall_episodes`` fixed-length episodes (``evaluate.time_to_fall_s``, 30 s) on a
  continuous plant: the time until the first drop, the share that hold the object to the end, rotations and speed
  (:func:`~torchrl_mpc.evaluation.evaluate_time_to_fall`), and with ``shield.enabled=true`` the same episodes
  behind the shield, each drop with who was in charge;
- times the policy's and the MPC's decision latency;
- with ``evaluate.video`` set, films the policy alone for ``evaluate.video_steps`` steps on a continuous plant
  (a drop resets and is counted), time, rotations, speed and the controller in charge on every frame, with
  a strip of evenly spaced frames beside it (``<video stem>_strip.png``).

Writes ``final.json`` (``evaluate.output``) next to the checkpoint, and each consecutive test's drops as rows
(``<output stem>.drops.csv``, behind the shield ``<output stem>.shield.drops.csv``; ``online_step`` counts the
test's steps), and the time-to-fall test's as ``<output stem>.time_to_fall[.shield].drops.csv``. The training curves are drawn by
``examples/results/plots.py <run_dir>`` (``run_all.py`` does it after this stage).

    python examples/rotation/evaluate.py ablation=full evaluate.episodes=20 evaluate.mpc_episodes=20
    python examples/rotation/evaluate.py evaluate.checkpoint=snapshot_step12000.pt evaluate.output=extended.json \
        evaluate.episodes=40 evaluate.until_successes=20 evaluate.mpc_episodes=40 evaluate.consecutive_rotations=1000
"""
from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDict

from torchrl_mpc.evaluation import LiveView, LiveViewTap, evaluate_consecutive, evaluate_time_to_fall
from torchrl_mpc.envs import make_env
from torchrl_mpc.persistence import DropLog, load_learner_state
from utils import (evaluate_task, make_learner, make_mpc, make_risk_loss, make_shield, make_train_env,
                   risk_warning, shield_predictor_path, shield_settings, write_json)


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
    if e.episodes < 1 or e.mpc_episodes < 0 or e.consecutive_rotations < 0:
        raise ValueError(f"need evaluate.episodes >= 1, mpc_episodes >= 0 and consecutive_rotations >= 0, got "
                         f"{e.episodes}, {e.mpc_episodes}, {e.consecutive_rotations}")
    if e.consecutive_rotations and cfg.env.task != "rotation":
        raise ValueError(f"evaluate.consecutive_rotations is a rotation test; env.task is {cfg.env.task!r}")
    if e.until_successes is not None and not 1 <= e.until_successes <= e.episodes:
        raise ValueError(f"evaluate.until_successes must lie in [1, evaluate.episodes={e.episodes}] "
                         f"(episodes is then the cap on trials), got {e.until_successes}")
    ttf_episodes, ttf_s = e.time_to_fall_episodes, e.time_to_fall_s
    if isinstance(ttf_episodes, bool) or not isinstance(ttf_episodes, int) or ttf_episodes < 0:
        raise ValueError(f"evaluate.time_to_fall_episodes={ttf_episodes!r} is not allowed: it must be an integer >= 0 "
                         "(0: no time-to-fall test)")
    if ttf_episodes:
        if cfg.env.task != "rotation":
            raise ValueError(f"evaluate.time_to_fall_episodes is a rotation test; env.task is {cfg.env.task!r}")
        if isinstance(ttf_s, bool) or not isinstance(ttf_s, (int, float)) or ttf_s <= 0 \
                or abs(round(ttf_s * 10) - ttf_s * 10) > 1e-6:
            raise ValueError(f"evaluate.time_to_fall_s={ttf_s!r} is not allowed: it must be a duration > 0 s in "
                             "whole control steps (0.1 s)")
    if cfg.shield.enabled and not (e.consecutive_rotations or ttf_episodes):
        raise ValueError("shield.enabled=true runs the consecutive-rotation test (and the time-to-fall test) behind "
                         "the shield: set evaluate.consecutive_rotations (e.g. 1000) or evaluate.time_to_fall_episodes")
    if e.video:
        check_video_settings(e)
    run = Path(cfg.run_dir) / "online" / cfg.run_name
    ckpt = run / e.checkpoint
    if not ckpt.exists():
        hint = (" (checkpoints are now the checkpoint/ directory: evaluate.checkpoint=checkpoint)"
                if e.checkpoint == "checkpoint.pt" else "")
        raise FileNotFoundError(f"no checkpoint at {ckpt}{hint}: run train_online.py ablation={cfg.ablation.name} first "
                                "(snapshot_step<N>.pt files exist for the steps in train's snapshot_steps)")
    actor, sac_loss = make_learner(cfg)
    load_learner_state(ckpt, actor=actor, sac_loss=sac_loss)
    risk_network = None
    if cfg.shield.enabled and risk_warning(cfg):  # the shield warns on the run's risk critic
        risk_loss = make_risk_loss(cfg, actor)
        load_learner_state(ckpt, risk_loss=risk_loss)
        risk_network = risk_loss.risk_network
    # bad shield settings fail before any test
    shield = make_shield(cfg, actor, risk_network=risk_network) if cfg.shield.enabled else None
    view = LiveView(str(cfg.viewer)) if cfg.viewer else None  # off by default
    try:
        return _evaluate(cfg, run, actor, shield, view)
    finally:
        if view is not None:
            view.close()


def _tap(env, view, name: str):
    """``env`` streaming its steps to the live view under ``name`` (as it is without a view)."""
    return env if view is None else env.append_transform(LiveViewTap(view, name))


def _evaluate(cfg: DictConfig, run: Path, actor, shield, view) -> dict:
    """The tests, each plant behind the live view's tap when there is a view."""
    e = cfg.evaluate
    env = _tap(make_train_env(cfg, seed_offset=e.seed_offset), view, "eval_policy")
    result = dict(policy=evaluate_task(cfg, env, actor, episodes=e.episodes, max_steps=cfg.env.max_steps,
                                       until_successes=e.until_successes),
                  policy_decision_ms=decision_ms(actor, env))
    if e.consecutive_rotations:
        stem = Path(e.output).stem
        result["consecutive"] = consecutive_test(cfg, actor, run / f"{stem}.drops.csv", view=view)
        if shield is not None:
            result["consecutive_shield"] = consecutive_test(cfg, shield, run / f"{stem}.shield.drops.csv", view=view,
                                                            name="consecutive_shield")
            result["consecutive_shield"].update(
                shield=shield_settings(cfg), intervention_rate=shield.intervention_rate,
                mpc_share=shield.stats["mpc_steps"] / max(result["consecutive_shield"]["steps"], 1),
                decision_ms_p50=shield.decision_ms(50), decision_ms_p95=shield.decision_ms(95),
                decision_ms_max=shield.decision_ms(100), **shield.stats)
            predictor = shield_predictor_path(cfg)
            report = predictor.with_suffix(".json") if predictor is not None else None
            if report is not None and report.exists():  # what the predictor's fit measured on its held-out episodes
                result["consecutive_shield"]["drop_predictor_report"] = json.loads(report.read_text())
    if e.time_to_fall_episodes:
        stem = Path(e.output).stem
        result["time_to_fall"] = time_to_fall_test(cfg, actor, run / f"{stem}.time_to_fall.drops.csv", view=view)
        if shield is not None:
            shield.reset()  # its counters and timings from here on are this test's (the consecutive test's are above);
            # an adaptive risk threshold keeps its window: the same plant, as on a rig that runs the tests back to back
            shielded = time_to_fall_test(cfg, shield, run / f"{stem}.time_to_fall.shield.drops.csv", view=view,
                                         name="time_to_fall_shield")
            shielded.update(shield=shield_settings(cfg), intervention_rate=shield.intervention_rate,
                            mpc_share=shield.stats["mpc_steps"] / max(shielded["steps"], 1),
                            decision_ms_p50=shield.decision_ms(50), decision_ms_p95=shield.decision_ms(95),
                            decision_ms_max=shield.decision_ms(100), **shield.stats)
            result["time_to_fall_shield"] = shielded
    if e.mpc_episodes:
        mpc = make_mpc(cfg)
        mpc_env = _tap(make_train_env(cfg, seed_offset=e.seed_offset), view, "eval_mpc")
        result["mpc"] = evaluate_task(cfg, mpc_env, mpc, episodes=e.mpc_episodes, max_steps=cfg.env.max_steps,
                                      until_successes=min(e.until_successes, e.mpc_episodes)
                                      if e.until_successes else None)
        result["mpc_decision_ms"] = decision_ms(mpc, mpc_env, n=20)
        if result["mpc"].get("rotation_speed_deg_s", 0) > 0:
            result["speed_ratio_policy_over_mpc"] = (
                result["policy"]["rotation_speed_deg_s"] / result["mpc"]["rotation_speed_deg_s"]
            )
    if e.video:
        result["video"] = record_policy_video(cfg, actor, Path(cfg.run_dir) / e.video, e.video_steps)
    result["checkpoint"] = e.checkpoint
    write_json(run / e.output, result)
    return result


def consecutive_test(cfg: DictConfig, policy, drops_csv: Path, view=None, name: str = "consecutive") -> dict:
    """The consecutive-rotation test of ``policy`` on a fresh continuous plant, its seed the same for every policy;
    each drop is a row of ``drops_csv`` (``examples/results/drop_report.py`` reads it as a run's drops.csv)."""
    e = cfg.evaluate
    env = _tap(make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + e.seed_offset + 1,
                        continuous=True, max_episode_steps=e.consecutive_max_steps), view, name)
    start = time.perf_counter()
    out = evaluate_consecutive(env, policy, rotations=e.consecutive_rotations, max_steps=e.consecutive_max_steps,
                               stall_steps=e.consecutive_stall_steps, drop_log=DropLog(drops_csv))
    out["wall_s"] = time.perf_counter() - start
    return out


def time_to_fall_test(cfg: DictConfig, policy, drops_csv: Path, view=None, name: str = "time_to_fall") -> dict:
    """``evaluate.time_to_fall_episodes`` episodes of ``evaluate.time_to_fall_s`` on a fresh continuous plant, its
    seed the same for every policy (and apart from the consecutive test's); each drop is a row of ``drops_csv``."""
    e = cfg.evaluate
    steps = round(e.time_to_fall_s * 10)
    env = _tap(make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + e.seed_offset + 3,
                        continuous=True, max_episode_steps=steps), view, name)
    start = time.perf_counter()
    out = evaluate_time_to_fall(env, policy, episodes=e.time_to_fall_episodes, episode_s=float(e.time_to_fall_s),
                                drop_log=DropLog(drops_csv))
    out["wall_s"] = time.perf_counter() - start
    return out


def check_video_settings(e) -> None:
    """Bad ``evaluate.video_*`` settings fail before any test (the video is recorded last)."""
    def count(value) -> bool:
        return isinstance(value, int) and not isinstance(value, bool)

    if not (count(e.video_steps) and e.video_steps >= 1):
        raise ValueError(f"evaluate.video_steps={e.video_steps!r} is not allowed: it must be an integer >= 1 "
                         "(control steps, 10 a second)")
    size = list(e.video_size) if isinstance(e.video_size, Sequence) else e.video_size
    if not (isinstance(size, list) and len(size) == 2 and all(count(n) and n > 0 for n in size)
            and size[0] <= 480 and size[1] <= 640):
        raise ValueError(f"evaluate.video_size={size!r} is not allowed: it must be [height, width] in pixels, at "
                         "most [480, 640] (MuJoCo's offscreen buffer)")
    if not (count(e.video_strip_frames) and e.video_strip_frames >= 0):
        raise ValueError(f"evaluate.video_strip_frames={e.video_strip_frames!r} is not allowed: it must be an integer "
                         ">= 0 (0: no strip)")


def record_policy_video(cfg: DictConfig, actor, path: Path, max_steps: int) -> dict:
    """``max_steps`` steps of the policy alone (deterministic actor) on a fresh plant, rendered to ``path``.

    On the rotation task the plant is continuous, so the video runs on past full rotations, as the opening minute
    of a consecutive-rotation test would (at the default 600 steps), a drop reset and counted; each frame shows the
    time, the rotations, the speed and the controller in charge. A strip of ``evaluate.video_strip_frames`` frames
    is written beside it (``<stem>_strip.png``) for the report.
    """
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_mpc.envs import make_gym_env
    from torchrl_mpc.envs.video import record_episode

    e = cfg.evaluate
    # On the rotation task the horizon is the video's length: before it only a drop (then a reset) ends an episode
    # of the continuous task. Reorientation episodes keep theirs (env.max_steps) and follow one another.
    rotation = cfg.env.task == "rotation"
    task = dict(continuous=True, max_episode_steps=max_steps) if rotation else dict(max_episode_steps=cfg.env.max_steps)
    env = make_gym_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, render_mode="rgb_array",
                       render_size=tuple(e.video_size), **task)

    def policy(obs, info):
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = actor(TensorDict({"observation": torch.as_tensor(obs)}, []))
        return td["action"].numpy()

    strip = path.with_name(f"{path.stem}_strip.png") if e.video_strip_frames else None
    try:
        return record_episode(env, policy, path, seed=cfg.seed + e.seed_offset + 2, max_steps=max_steps,
                              reset_on_end=True, controller="policy", strip_path=strip,
                              strip_frames=max(e.video_strip_frames, 1))
    finally:
        env.close()


@hydra.main(config_path="config", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(evaluate(cfg))


if __name__ == "__main__":
    main()
