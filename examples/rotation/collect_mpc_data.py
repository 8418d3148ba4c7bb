"""Stage 1: collect MPC demonstrations into the fixed offline buffer.

Runs the MPC on the hardware-like plant until ``collect.num_trajectories`` episodes have succeeded
(a full 2*pi rotation; for the reorientation task, the goal heading reached and held), or until
``collect.max_minutes`` simulated minutes of MPC interaction (the paper's "about 7 minutes" of
reorientation data). Every transition is labelled with the RL reward of the task (not the MPC cost)
and carries observation, action, reward, next observation, done flags, ``controller`` (1 = MPC),
``episode_id``, ``episode_return`` and the recorded next action (for Soft-SARSA). Failed attempts
(drop, timeout) are counted in the summary but not kept.

Writes ``<run_dir>/mpc_data/dataset`` (a checkpoint store of tensors and JSON that loads without
unpickling; see ``torchrl_mpc.persistence.save_buffer``) and ``summary.json``. After every attempt the buffer
and the progress (attempts so far) are committed together as one generation, so a stopped collection
resumes exactly where it was (``resume=true``, default) and never holds half an episode. One process at
a time holds the collection (``mpc_data/run.lock``).

    python examples/rotation/collect_mpc_data.py collect.num_trajectories=20
"""
from __future__ import annotations

import time
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig
from tqdm import tqdm

from torchrl_mpc.collectors import MPC
from torchrl_mpc.data import add_next_action
from torchrl_mpc.persistence import CheckpointStore, RunLock, load_buffer, save_buffer
from torchrl_mpc.trainers import prepare_run_dir
from utils import label_episode, make_buffer, make_mpc, make_train_env, require, select_transitions, write_json


@hydra.main(config_path="config", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    c = cfg.collect
    if c.max_minutes is not None:
        require(cfg, "collect.max_minutes", float, lambda v: v > 0, "a number > 0, or null")
    for key in ("collect.num_trajectories", "collect.capacity", "env.max_steps"):
        require(cfg, key, int, lambda v: v >= 1, "an integer >= 1")
    require(cfg, "collect.max_attempts", int, lambda v: v >= c.num_trajectories, "an integer >= collect.num_trajectories")
    out = Path(cfg.run_dir) / "mpc_data"
    with RunLock(out):
        collect(cfg, out)


def collect(cfg: DictConfig, out: Path) -> None:
    c = cfg.collect
    store = CheckpointStore(out / "dataset")
    buffer = make_buffer(c.capacity)
    progress = dict(attempts=[], kept=0)
    if prepare_run_dir(out, store, resume=cfg.get("resume", True), outputs=("summary.json", "progress.json", "buffer")):
        progress = load_buffer(buffer, store.root)["progress"]
        print(f"resuming: {progress['kept']} trajectories kept after {len(progress['attempts'])} attempts")

    # Each attempt gets its own env seed, so a resumed run draws the gaps it would have drawn.
    mpc = make_mpc(cfg)
    start = time.perf_counter()
    bar = tqdm(total=c.num_trajectories, initial=progress["kept"], desc="MPC trajectories", unit="traj")
    def minutes() -> float:
        return sum(a["steps"] for a in progress["attempts"]) / 600.0

    def more() -> bool:
        in_time = c.max_minutes is None or minutes() < c.max_minutes
        return progress["kept"] < c.num_trajectories and len(progress["attempts"]) < c.max_attempts and in_time

    while more():
        attempt = len(progress["attempts"])
        env = make_train_env(cfg, seed_offset=1000 * attempt)
        t0 = time.perf_counter()
        td = env.rollout(cfg.env.max_steps, mpc, break_when_any_done=True)
        env.close()
        nxt = td["next"]
        success = bool(nxt["success"][-1])
        record = dict(
            success=success,
            dropped=bool(nxt["dropped"][-1]),
            steps=td.shape[0],
            return_=float(nxt["reward"].sum()),
            speed_deg_s=float(np.degrees(nxt["psi"][-1].item())) / (td.shape[0] / 10),
            **({"final_heading_error_deg": float(np.degrees(abs(nxt["heading_error"][-1].item())))}
               if cfg.env.task == "reorientation" else {}),
            plan_ms=td["mpc_plan_ms"].tolist(),
            wall_s=time.perf_counter() - t0,
        )
        if success:
            label_episode(td, controller=MPC, episode_id=progress["kept"])
            add_next_action(td, traj_key=None, time_dim=0)
            buffer.extend(select_transitions(td))
            progress["kept"] += 1
            bar.update(1)
        progress["attempts"].append(record)
        # Buffer and progress in one generation: a kill never splits an episode from its count.
        save_buffer(buffer, store.root, meta=dict(progress=progress))
        bar.set_postfix(success=success, steps=record["steps"], speed=f"{record['speed_deg_s']:.1f}")
    bar.close()

    attempts = progress["attempts"]
    plan = np.concatenate([a["plan_ms"] for a in attempts]) if attempts else np.zeros(1)
    kept = [a for a in attempts if a["success"]]
    # Rotation: mean speed of the kept full turns. Reorientation: mean final |heading error| instead.
    if cfg.env.task == "rotation":
        task_metric = dict(speed_deg_s=float(np.mean([360.0 / (a["steps"] / 10) for a in kept])) if kept else 0.0)
    else:
        task_metric = dict(final_heading_error_deg=float(np.mean([a["final_heading_error_deg"] for a in kept]))
                           if kept else None)
    summary = dict(
        trajectories=progress["kept"],
        attempts=len(attempts),
        successes=len(kept),
        drops=sum(a["dropped"] for a in attempts),
        transitions=len(buffer),
        **task_metric,
        mean_return=float(np.mean([a["return_"] for a in kept])) if kept else 0.0,
        online_minutes=sum(a["steps"] for a in attempts) / 600.0,
        plan_ms_p50=float(np.percentile(plan, 50)),
        plan_ms_p95=float(np.percentile(plan, 95)),
        wall_s_this_run=time.perf_counter() - start,
        config=dict(env=dict(cfg.env), mpc=dict(cfg.mpc), seed=cfg.seed),
    )
    write_json(out / "summary.json", summary)
    print({k: v for k, v in summary.items() if k != "config"})
    if progress["kept"] < c.num_trajectories and (c.max_minutes is None or minutes() < c.max_minutes):
        raise SystemExit(f"only {progress['kept']} of {c.num_trajectories} trajectories after {len(attempts)} attempts")


if __name__ == "__main__":
    main()
