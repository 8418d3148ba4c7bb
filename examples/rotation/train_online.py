"""Stage 3: online SAC with the 10-critic ensemble, mixed replay and MPC-guided collection.

Reads top to bottom like TorchRL's sota scripts: logger -> envs -> model (optionally pretrained) ->
loss -> MPC and schedule -> collector -> replay -> optimisers -> loop. The ablation switches pick the
uses of MPC: R (30 % of every minibatch from the fixed MPC buffer), P (start from the pretrained
actor and critics), G (MPC chunks during collection, decaying to none after K steps).

Every ``eval.every_steps`` online steps, ``eval.episodes`` policy-only episodes run on a separate
plant instance (they count neither as training steps nor as training drops). Metrics go to a TorchRL
logger and to ``evaluations.csv`` against online_minutes (env steps / 10 Hz) and wall time.
Checkpoints (learner, optimisers, schedule, counters, RNG states, online buffer) are written
crash-safely every ``checkpoint_every_steps``; a rerun with ``resume=true`` continues from the last
one (the interrupted episode is lost, as on a rig after a stop: the next episode starts fresh).

    python examples/rotation/train_online.py ablation=full seed=0 online.total_steps=27000

``init_checkpoint`` starts from another run's learner instead (actor, critics, targets, temperature;
fresh optimisers), e.g. to adapt a trained policy to a new object (``examples/adaptation``).
"""
from __future__ import annotations

import json
import random
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from tqdm import tqdm

from torchrl_mpc.collectors import CONTROLLER_KEY, POLICY, ChunkedMixturePolicy, ChunkSchedule
from torchrl_mpc.runtime import configure_cpu_learner
from torchrl_mpc.data import (
    MixedReplayBuffer,
    add_next_action,
    load_learner_state,
    load_replay_buffer,
    save_learner_state,
    save_replay_buffer,
)
from utils import (
    MetricsTable,
    linear_warmup,
    load_mpc_buffer,
    evaluate_task,
    make_learner,
    make_logger,
    make_mpc,
    make_train_env,
    select_transitions,
    fingerprint,
    write_json,
)

ONLINE_EPISODE_OFFSET = 1_000_000  # online episode ids start here (offline ids are 0..N-1)


def check_config(cfg: DictConfig, run_dir: Path) -> None:
    """Fail before any long work: bad schedule, bad ratio, missing inputs, incompatible checkpoint."""
    ChunkSchedule(p0=cfg.schedule.p0, ramp_steps=cfg.schedule.ramp_steps, chunk_length=cfg.schedule.chunk_length)
    if not 0.0 <= cfg.online.offline_ratio < 1.0:
        raise ValueError(f"online.offline_ratio must lie in [0, 1), got {cfg.online.offline_ratio}")
    for key in ("total_steps", "frames_per_batch", "batch_size"):
        if cfg.online[key] < 1:
            raise ValueError(f"online.{key} must be >= 1, got {cfg.online[key]}")
    if any(k % cfg.online.frames_per_batch for k in cfg.snapshot_steps):
        raise ValueError(f"snapshot_steps {list(cfg.snapshot_steps)} must be multiples of online.frames_per_batch "
                         f"({cfg.online.frames_per_batch}): snapshots are taken between collection batches")
    if cfg.env.continuous and cfg.env.task != "rotation":
        raise ValueError(f"env.continuous applies to the rotation task only, env.task is {cfg.env.task!r}")
    if cfg.online.utd < 0 or cfg.online.actor_every < 1:
        raise ValueError(f"need online.utd >= 0 and online.actor_every >= 1, got {cfg.online.utd}, {cfg.online.actor_every}")
    a = cfg.ablation
    if a.replay or a.pretrain:
        if not (run_dir / "mpc_data" / "buffer").exists():
            raise FileNotFoundError(
                f"ablation {a.name!r} uses the MPC dataset (replay={a.replay}, pretrain={a.pretrain}) but "
                f"{run_dir / 'mpc_data' / 'buffer'} does not exist: run collect_mpc_data.py first"
            )
    if cfg.init_checkpoint:
        if a.pretrain:
            raise ValueError("init_checkpoint and ablation.pretrain both choose the starting learner: use one of them")
        if not Path(cfg.init_checkpoint).exists():
            raise FileNotFoundError(f"init_checkpoint {cfg.init_checkpoint} does not exist")
    elif a.pretrain and not (run_dir / cfg.pretrain_dir / "learner.pt").exists():
        raise FileNotFoundError(f"ablation {a.name!r} starts from {run_dir / cfg.pretrain_dir / 'learner.pt'}: "
                                f"run pretrain.py pretrain_dir={cfg.pretrain_dir} first")


RESUME_KEYS = ("network", "sac", "ablation", "online", "schedule", "env")
LEGACY_OPTIONAL = ("env", "start")  # absent from checkpoints written before they were fingerprinted


def resume_fingerprint(cfg: DictConfig) -> dict:
    """What a resumed run must share with its checkpoint, including where its learner started from."""
    return dict(fingerprint(cfg, RESUME_KEYS), start=dict(init_checkpoint=cfg.init_checkpoint,
                                                           pretrain_dir=cfg.pretrain_dir))


def compatible(saved: dict, mine: dict) -> None:
    """Refuse a checkpoint whose fingerprint ``saved`` differs from this run's ``mine``."""
    for key in mine:
        if key in LEGACY_OPTIONAL and key not in saved:
            continue
        if saved.get(key) != mine[key]:
            raise ValueError(
                f"checkpoint was written with {key}={saved.get(key)}, this run has {key}={mine[key]}: "
                "use a fresh run_dir or the same settings"
            )


def rng_state() -> dict:
    return dict(torch=torch.get_rng_state(), numpy=json.dumps(np.random.get_state()[1].tolist()),
                numpy_pos=int(np.random.get_state()[2]), python=json.dumps(random.getstate()[1]))


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(("MT19937", np.array(json.loads(state["numpy"]), dtype=np.uint32), state["numpy_pos"], 0, 0.0))
    random.setstate((3, tuple(json.loads(state["python"])), None))


def train(cfg: DictConfig) -> dict:
    run_dir = Path(cfg.run_dir)
    check_config(cfg, run_dir)
    a, o = cfg.ablation, cfg.online
    configure_cpu_learner()  # flush denormals, keep malloc from returning buffers (benchmarks/learner.py)
    out = run_dir / "online" / cfg.run_name
    ckpt_path, buffer_path = out / "checkpoint.pt", out / "replay"
    resuming = bool(cfg.resume) and ckpt_path.exists()
    logger = make_logger(cfg, out, "online")
    table = MetricsTable(out / "evaluations.csv", resume=resuming)

    # -- model -----------------------------------------------------------------------------------
    actor, sac_loss = make_learner(cfg)
    start_from = None
    if cfg.init_checkpoint:
        start_from = Path(cfg.init_checkpoint)
    elif a.pretrain:
        start_from = run_dir / cfg.pretrain_dir / "learner.pt"
    if start_from is not None and not resuming:
        # P starts from the pretrained learner; init_checkpoint from another run's (adaptation to a new object).
        compatible(torch.load(start_from, weights_only=True)["config"], fingerprint(cfg))
        load_learner_state(start_from, actor=actor, sac_loss=sac_loss)
    actor_params = list(sac_loss.actor_network_params.values(True, True))
    critic_params = list(sac_loss.qvalue_network_params.values(True, True))
    optimizers = dict(
        actor=torch.optim.Adam(actor_params, lr=cfg.optim.actor_lr),
        critic=torch.optim.Adam(critic_params, lr=cfg.optim.critic_lr),
        alpha=torch.optim.Adam([sac_loss.log_alpha], lr=cfg.optim.alpha_lr),
    )
    actor_warmup = linear_warmup(optimizers["actor"], cfg.optim.actor_warmup_updates)

    # -- collection: the plant, the MPC and the schedule ------------------------------------------
    env = make_train_env(cfg, continuous=cfg.env.continuous)
    eval_env = make_train_env(cfg, seed_offset=10_000)  # its own plant: eval never touches training counters
    if a.guidance:
        mpc = make_mpc(cfg)
        s = cfg.schedule
        spec = Composite(
            action=Bounded(-1, 1, shape=(16,)), loc=Unbounded((16,)), scale=Unbounded((16,)),
            action_log_prob=Unbounded(()), **{k: v for k, v in mpc.spec.items() if k != "action"},
        )
        policy = ChunkedMixturePolicy(actor, mpc, ChunkSchedule(p0=s.p0, ramp_steps=s.ramp_steps, chunk_length=s.chunk_length),
                                      spec=spec, seed=cfg.seed)
    else:
        policy = actor

    # -- replay ----------------------------------------------------------------------------------
    offline = load_mpc_buffer(run_dir) if (a.replay or a.pretrain) else None
    replay = MixedReplayBuffer(offline if a.replay else None, offline_ratio=o.offline_ratio if a.replay else 0.0,
                               batch_size=o.batch_size, online_capacity=o.replay_capacity,
                               min_online=None if a.replay else o.learning_starts)

    # Everything with a state_dict that a checkpoint saves and a resume restores.
    learner_state = dict(actor=actor, sac_loss=sac_loss, actor_warmup=actor_warmup,
                         **{f"optim_{k}": v for k, v in optimizers.items()},
                         **({"schedule": policy} if a.guidance else {}))
    counters = dict(online_steps=0, updates=0, actor_updates=0, drops=0, mpc_drops=0, episodes=0, mpc_steps=0, wall_s=0.0,
                    next_eval=0,
                    next_checkpoint=cfg.checkpoint_every_steps)
    if resuming:
        compatible(torch.load(ckpt_path, weights_only=True)["config"], resume_fingerprint(cfg))
        rest = load_learner_state(ckpt_path, **learner_state)
        counters.update(rest["counters"])
        set_rng_state(rest["rng"])
        load_replay_buffer(replay, buffer_path)
        print(f"resumed at {counters['online_steps']} online steps, {counters['updates']} updates")

    def checkpoint() -> None:
        save_replay_buffer(replay, buffer_path)
        save_learner_state(ckpt_path, **learner_state, counters=dict(counters), rng=rng_state(),
                           config=resume_fingerprint(cfg))

    def snapshot() -> None:
        # The learner as it was at a chosen online step (e.g. 20 minutes, for the extended evaluation).
        step = counters["online_steps"]
        save_learner_state(out / f"snapshot_step{step}.pt", actor=actor, sac_loss=sac_loss,
                           config=fingerprint(cfg), counters=dict(counters))

    def evaluate() -> None:
        metrics = evaluate_task(cfg, eval_env, actor, episodes=cfg.eval.episodes, max_steps=cfg.eval.max_steps)
        metrics.pop("speeds_deg_s", None)  # per-episode list: the table keeps scalars
        row = dict(online_steps=counters["online_steps"], online_minutes=counters["online_steps"] / 600.0,
                   wall_s=counters["wall_s"], updates=counters["updates"], drops=counters["drops"],
                   mpc_drops=counters["mpc_drops"],
                   mpc_fraction=policy.mpc_fraction if a.guidance else 0.0,
                   mpc_steps=counters["mpc_steps"], **metrics, **last_losses)
        table.append(row)
        for key, value in row.items():
            logger.log_scalar(key, float(value), step=counters["online_steps"])
        bar.set_postfix(success=row["success_rate"], drops=row["drops"])

    def update(batch) -> dict:
        """One critic update; every ``actor_every``-th also updates the actor and alpha (REDQ's schedule)."""
        loss_q, _ = sac_loss.qvalue_loss(batch)
        optimizers["critic"].zero_grad(set_to_none=True)
        loss_q.backward()
        optimizers["critic"].step()
        sac_loss.update_target_params()
        counters["updates"] += 1
        out = dict(loss_qvalue=loss_q.item())
        if counters["updates"] % o.actor_every == 0:
            loss_pi, meta = sac_loss.actor_loss(batch)
            loss_alpha, _ = sac_loss.alpha_loss(meta["log_prob"])
            for key in ("actor", "alpha"):
                optimizers[key].zero_grad(set_to_none=True)
            (loss_pi + loss_alpha).backward()
            optimizers["actor"].step()
            optimizers["alpha"].step()
            actor_warmup.step()
            counters["actor_updates"] += 1
            out.update(loss_actor=loss_pi.item(), loss_alpha=loss_alpha.item(), alpha=sac_loss.alpha.item())
        return out

    remaining = o.total_steps - counters["online_steps"]
    last_losses = dict(loss_actor=float("nan"), loss_qvalue=float("nan"), loss_alpha=float("nan"), alpha=float("nan"))
    bar = tqdm(total=o.total_steps, initial=counters["online_steps"], desc=f"online {a.name}", unit="step",
               mininterval=2.0)
    if counters["online_steps"] == 0 and counters["next_eval"] == 0:
        evaluate()  # the starting point of every curve
        counters["next_eval"] = cfg.eval.every_steps
    if remaining > 0:
        env.set_seed(cfg.seed + counters["online_steps"])  # a resumed run starts a fresh episode
        collector = Collector(env, policy, frames_per_batch=o.frames_per_batch,
                              total_frames=-(-remaining // o.frames_per_batch) * o.frames_per_batch)
        start = time.perf_counter() - counters["wall_s"]
        traj_offset = counters["episodes"]  # the new collector numbers trajectories from 0 again
        for batch in collector:
            steps = batch.numel()
            prev = counters["online_steps"]
            if not a.guidance:
                batch.set(CONTROLLER_KEY, torch.full(batch.shape, POLICY, dtype=torch.int64))
            traj = batch["collector", "traj_ids"] + traj_offset
            counters["episodes"] = max(counters["episodes"], int(traj.max()) + 1)
            batch.set("episode_id", traj + ONLINE_EPISODE_OFFSET)
            batch.set("episode_return", batch["next", "episode_reward"].reshape(batch.shape))
            add_next_action(batch)
            replay.extend(select_transitions(batch).reshape(-1))
            counters["online_steps"] += steps
            dropped = batch["next", "dropped"].reshape(batch.shape)
            counters["drops"] += int(dropped.sum())
            counters["mpc_drops"] += int((dropped & (batch[CONTROLLER_KEY] != POLICY)).sum())  # in MPC chunks
            counters["mpc_steps"] += int((batch[CONTROLLER_KEY] != POLICY).sum())
            bar.update(steps)

            if replay.can_sample():
                for _ in range(o.utd * steps):
                    last_losses.update(update(replay.sample()))
            counters["wall_s"] = time.perf_counter() - start
            if counters["online_steps"] >= counters["next_eval"]:
                evaluate()
                counters["next_eval"] += cfg.eval.every_steps
            if any(prev < k <= counters["online_steps"] for k in cfg.snapshot_steps):
                snapshot()
            if counters["online_steps"] >= counters["next_checkpoint"]:
                checkpoint()
                counters["next_checkpoint"] += cfg.checkpoint_every_steps
        collector.shutdown()
        checkpoint()
    bar.close()
    summary = dict(ablation=OmegaConf.to_container(a), seed=cfg.seed, obj=cfg.env.obj, init_checkpoint=cfg.init_checkpoint,
                   **counters,
                   online_minutes=counters["online_steps"] / 600.0)
    write_json(out / "summary.json", summary)
    return summary


@hydra.main(config_path="config", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(train(cfg))


if __name__ == "__main__":
    main()
