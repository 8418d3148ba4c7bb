"""Stage 3 on the clock: the plant never waits, the learner runs beside it.

The lockstep runner (``train_online.py``) freezes the plant while it learns. A rig does not freeze,
so this runner splits the online stage the way HIL-SERL (and LeRobot's port of it) does:

- **actor processes**: one per plant, each a TorchRL ``Collector`` worker (``backend="process"``,
  ``sync=False``, i.e. TorchRL's ``MultiAsyncCollector``) running the chunked MPC/policy mixture on a
  plant in wall-clock mode (``env.clock=wall``, ``env.time_scale``) at the control rate;
- **the learner** (this process): a background thread takes each batch the workers stream
  (``async_learning.frames_per_batch`` steps, 1 s of robot time by default) and writes it into the
  mixed replay, while the main thread runs SAC updates as fast as it can, capped at
  ``online.utd`` updates per collected step, and publishes the actor's weights every
  ``async_learning.publish_every_updates`` critic updates through TorchRL's
  ``SharedMemWeightSyncScheme(atomic=True)`` (a worker acts with one whole version of the weights, and
  every step records which one: ``weights_version``).

Why a consumer thread, not TorchRL's free-running mode (``collector.start()`` writing straight into a
shared replay buffer): every batch is post-processed by the learner (episode ids across batches,
the next action for Soft-SARSA rows, drops and deadline misses per controller and per plant), and the
learner must own the replay to commit it, with the learner, as one checkpoint generation.

Same config as the lockstep runner (``config/train.yaml``), same checkpoints (``checkpoint/``, a
``CheckpointStore``), same curves (``evaluations.csv``) and drop rows (``drops.csv``, ``eval_drops.csv``);
plus ``plants.csv`` (per-plant steps, drops, controller shares and misses at every evaluation) and
``realtime.json`` (achieved UTD, weight staleness, MPC plan times, CPU share per process). Evaluations run
policy-only episodes on a separate lockstep plant in this process (they pause the learner, never the plants).

    python examples/rotation/train_async.py env.clock=wall env.time_scale=1 seed=0 online.total_steps=27000

Faults: a learner that fails stops the plants (each holds its last joint targets, as the on-board PD
does once commands stop), commits a checkpoint when its state is finite (else saves the replay alone
to ``replay_at_failure/``) and re-raises with the reason; a plant process that dies stops the run
with TorchRL's error after the learner commits its checkpoint. A resumed run restores learner,
optimisers, replay and counters, and starts fresh episodes (wall-clock runs are not bit-exact).
"""
from __future__ import annotations

import copy
import functools
import os
import threading
import time
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tqdm import tqdm

from torchrl_mpc.collectors import CONTROLLER_KEY, ChunkSchedule, MPC, ScaffoldedCollector, WEIGHTS_VERSION_KEY
from torchrl_mpc.persistence import (
    CheckpointError,
    CheckpointStore,
    DropLog,
    LEARNER_FILE,
    NonFiniteError,
    RunLock,
    buffer_payload,
    learner_state,
    save_buffer,
)
from torchrl_mpc.envs import PLANT_ID_KEY, PlantTag
from torchrl_mpc.runtime import configure_cpu_learner
from train_online import (
    REPLAY_PREFIX,
    check_config,
    interval_mpc_share,
    learner_device,
    make_anchor,
    make_optimizers,
    make_replay,
    record_batch,
    restore_run,
    resume_fingerprint,
    rng_state,
    sac_update,
    start_learner,
)
from utils import (
    MetricsTable,
    evaluate_task,
    fingerprint,
    load_mpc_buffer,
    make_learner,
    make_logger,
    make_mpc,
    make_train_env,
    prepare_run_dir,
    require,
    write_json,
)


class MPCActivity(TensorDictModuleBase):
    """The MPC, stamping the (system-wide monotonic) time of its last call into shared memory.

    The learner reads the stamps to share the 2 cores: while some plant's MPC is planning (its CEM
    rollouts use both cores for ~45 ms of every 100 ms tick) the learner runs on fewer threads, and on
    all of them as soon as no MPC has planned for two ticks.
    """

    def __init__(self, mpc: TensorDictModuleBase, plants: int):
        super().__init__()
        self.mpc = mpc
        self.in_keys, self.out_keys = list(mpc.in_keys), list(mpc.out_keys)
        self.last_call = torch.full((plants,), -1e9, dtype=torch.float64).share_memory_()

    @property
    def spec(self):
        return self.mpc.spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        plant = tensordict.get(PLANT_ID_KEY, None)
        self.last_call[0 if plant is None else int(plant.reshape(-1)[0])] = time.monotonic()
        return self.mpc(tensordict)

    def planning(self, within_s: float) -> bool:
        return bool((time.monotonic() - self.last_call).min() < within_s)


def make_plant(cfg: DictConfig, plant: int):
    """Plant ``plant`` of the fleet: its own seed, on the clock, tagged with its id."""
    env = make_train_env(cfg, seed_offset=1000 * plant, continuous=cfg.env.continuous, on_clock=True)
    return env.append_transform(PlantTag(plant))


def check_async_config(cfg: DictConfig, run_dir: Path) -> None:
    check_config(cfg, run_dir)
    if cfg.env.clock != "wall":
        raise ValueError(f"train_async.py runs the plants on the clock: env.clock must be wall, got {cfg.env.clock!r} "
                         "(train_online.py is the lockstep runner)")
    if not cfg.ablation.guidance:
        raise ValueError(f"train_async.py runs the MPC-guided mixture; ablation {cfg.ablation.name!r} has no guidance: "
                         "use train_online.py for it")
    if cfg.shield.enabled:
        raise ValueError("shield.enabled=true: the safety shield runs in the lockstep runner (train_online.py) and in "
                         "evaluate.py; train_async.py does not put its plants behind it yet")
    for key in ("async_learning.plants", "async_learning.frames_per_batch", "async_learning.publish_every_updates",
                "async_learning.learner_threads", "async_learning.learner_threads_with_mpc"):
        require(cfg, key, int, lambda v: v >= 1, "an integer >= 1")
    require(cfg, "async_learning.learner_nice", int, lambda v: 0 <= v <= 19, "an integer in [0, 19]")


def _cpu_seconds(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class PlantStats:
    """Per-plant counts from the batches the learner receives (drops, controller steps, misses)."""

    FIELDS = ("steps", "policy_steps", "mpc_steps", "drops", "mpc_drops", "misses_policy", "misses_mpc")

    def __init__(self, plants: int):
        self.rows = [dict.fromkeys(self.FIELDS, 0) for _ in range(plants)]
        self.plan_ms: list[float] = []  # MPC plan times while the learner runs (a sample, for p50/p95)
        self.staleness: list[int] = []  # learner updates done between a weights version and each step using it
        self.misses: list[dict] = []     # the first missed ticks: where in the run and in the episode, by whom
        self.plant_steps = [0] * plants

    def add(self, batch, updates_now: int) -> None:
        plant = int(batch[PLANT_ID_KEY].reshape(-1)[0])
        row = self.rows[plant]
        by_mpc = (batch[CONTROLLER_KEY] == MPC).reshape(-1)
        dropped = batch["next", "dropped"].reshape(-1)
        missed = batch["next", "deadline_missed"].reshape(-1)
        row["steps"] += by_mpc.numel()
        row["mpc_steps"] += int(by_mpc.sum())
        row["policy_steps"] += int((~by_mpc).sum())
        row["drops"] += int(dropped.sum())
        row["mpc_drops"] += int((dropped & by_mpc).sum())
        row["misses_policy"] += int((missed & ~by_mpc).sum())
        row["misses_mpc"] += int((missed & by_mpc).sum())
        first_step = batch["is_init"].reshape(-1)
        for i in missed.nonzero().reshape(-1).tolist()[: max(0, 200 - len(self.misses))]:
            self.misses.append(dict(plant=plant, plant_step=row["steps"] - by_mpc.numel() + i,
                                    controller="mpc" if bool(by_mpc[i]) else "policy",
                                    first_step_of_episode=bool(first_step[i]),
                                    missed_ticks=int(batch["next", "missed_ticks"].reshape(-1)[i]),
                                    mpc_plan_ms=round(float(batch["mpc_plan_ms"].reshape(-1)[i]), 2)))
        if by_mpc.any():
            self.plan_ms.extend(batch["mpc_plan_ms"].reshape(-1)[by_mpc].tolist())
        versions = batch[WEIGHTS_VERSION_KEY].reshape(-1)[~by_mpc]
        self.staleness.extend((updates_now - versions).tolist())

    def table(self, online_steps: int) -> list[dict]:
        return [dict(online_steps=online_steps, plant=i, **row,
                     mpc_fraction=row["mpc_steps"] / max(row["steps"], 1)) for i, row in enumerate(self.rows)]


def train(cfg: DictConfig) -> dict:
    run_dir = Path(cfg.run_dir)
    check_async_config(cfg, run_dir)
    out = run_dir / "online" / cfg.run_name
    with RunLock(out):
        return _train(cfg, run_dir, out)


def async_fingerprint(cfg: DictConfig) -> dict:
    return dict(resume_fingerprint(cfg), runner="async", async_learning=fingerprint(cfg, ("async_learning",)))


def _train(cfg: DictConfig, run_dir: Path, out: Path) -> dict:
    a, o, al = cfg.ablation, cfg.online, cfg.async_learning
    configure_cpu_learner()
    store = CheckpointStore(out / "checkpoint")
    resuming = prepare_run_dir(out, store, resume=bool(cfg.resume),
                               outputs=("evaluations.csv", "summary.json", "plants.csv"))
    generation = store.load() if resuming else None
    logger = make_logger(cfg, out, "online_async")

    # -- learner (this process) --------------------------------------------------------------------
    device = learner_device(cfg)
    actor, sac_loss = make_learner(cfg)
    if not resuming:
        start_learner(cfg, run_dir, actor, sac_loss)
    actor, sac_loss = actor.to(device), sac_loss.to(device)
    # The plants act with a CPU copy of the actor (the weights travel through shared CPU memory),
    # refreshed before every publish; on a CPU learner it is the learner's actor itself.
    plant_actor = actor if device.type == "cpu" else copy.deepcopy(actor).cpu()
    optimizers, actor_warmup = make_optimizers(cfg, sac_loss)
    anchor = make_anchor(cfg, actor)
    offline, dataset_id = load_mpc_buffer(run_dir) if (a.replay or a.pretrain) else (None, None)
    replay = make_replay(cfg, offline)
    components = dict(actor=actor, sac_loss=sac_loss, actor_warmup=actor_warmup,
                      **{f"optim_{k}": v for k, v in optimizers.items()})
    counters = dict(online_steps=0, updates=0, actor_updates=0, drops=0, mpc_drops=0, episodes=0, mpc_steps=0,
                    wall_s=0.0, misses_policy=0, misses_mpc=0, publishes=0, next_eval=0, eval_rows=0,
                    next_checkpoint=cfg.checkpoint_every_steps, learner_wait_s=0.0, eval_s=0.0, thread_switches=0)
    if resuming:
        restore_run(generation, cfg, run_dir, run_fingerprint=async_fingerprint(cfg), dataset_id=dataset_id,
                    components=components, counters=counters, replay=replay)
    table = MetricsTable(out / "evaluations.csv", resume=resuming, keep_rows=counters["eval_rows"])
    plant_table = MetricsTable(out / "plants.csv", resume=resuming)
    drop_log = DropLog(out / "drops.csv", resume=resuming, keep_until=counters["online_steps"])
    # The periodic evaluations' drops, each at the online step its evaluation ran at; a resume reruns the
    # evaluations from next_eval on, so their rows go.
    eval_drop_log = DropLog(out / "eval_drops.csv", resume=resuming, keep_until=counters["next_eval"] - 1)
    eval_env = make_train_env(cfg, seed_offset=10_000)

    # -- actors: one TorchRL worker process per plant ---------------------------------------------
    s = cfg.schedule
    schedule = ChunkSchedule(p0=s.p0, ramp_steps=s.ramp_steps, chunk_length=s.chunk_length)
    remaining = max(o.total_steps - counters["online_steps"], al.frames_per_batch)
    mpc = MPCActivity(make_mpc(cfg), al.plants)
    collector = ScaffoldedCollector(
        [functools.partial(make_plant, cfg, i) for i in range(al.plants)], plant_actor, mpc, schedule,
        frames_per_batch=al.frames_per_batch, total_frames=-(-remaining // al.frames_per_batch) * al.frames_per_batch,
        seed=cfg.seed + counters["online_steps"], backend="process", sync=False,
        # A resumed run goes on where the schedule was: each plant has run its share of the steps.
        schedule_step=counters["online_steps"] // al.plants, weights_version=counters["updates"],
    )
    stats = PlantStats(al.plants)  # per-plant counts of this process's lifetime (they restart with a resume)
    traj_offset = counters["episodes"]  # a new collector numbers its trajectories from 0 again
    lock = threading.Lock()   # the replay and the counters: written by the feed thread, read by the learner
    failure: list[BaseException] = []
    arrived = threading.Event()

    def feed() -> None:
        """Every batch a plant streams: label it, count it, store it (TorchRL pipes and shared buffers)."""
        try:
            for batch in collector:
                with lock:
                    first = counters["online_steps"]
                    transitions = record_batch(batch, counters, traj_offset=traj_offset)
                    drop_log.add(batch, first_online_step=first)
                    replay.extend(transitions)
                    stats.add(batch, counters["updates"])
                arrived.set()
        except BaseException as err:  # a plant process died, or a batch could not be stored
            failure.append(err)
        finally:
            arrived.set()

    def checkpoint() -> None:
        with lock:  # a consistent cut: no batch lands while the replay and the counters are written
            files, replay_meta = buffer_payload(replay.online_buffer, REPLAY_PREFIX)
            files[LEARNER_FILE] = learner_state(**components, counters=dict(counters), rng=rng_state(),
                                                config=async_fingerprint(cfg))
            store.save(files, meta=dict(counters=dict(counters), replay=replay_meta, mpc_dataset=dataset_id))

    def evaluate() -> None:
        t0 = time.perf_counter()
        with lock:
            step = counters["online_steps"]
        eval_env.set_seed(cfg.seed + 10_000 + step)
        if plant_actor is not actor:
            plant_actor.load_state_dict(actor.state_dict())
        metrics = evaluate_task(cfg, eval_env, plant_actor, episodes=cfg.eval.episodes, max_steps=cfg.eval.max_steps,
                                drop_log=eval_drop_log, online_step=counters["online_steps"])
        metrics.pop("speeds_deg_s", None)
        with lock:
            row = dict(online_steps=step, online_minutes=step / 600.0, wall_s=time.perf_counter() - start,
                       updates=counters["updates"], drops=counters["drops"], mpc_drops=counters["mpc_drops"],
                       mpc_fraction=interval_mpc_share(counters),  # measured: MPC steps since the last row
                       mpc_prob=1.0 - schedule.policy_prob(step // al.plants),  # scheduled
                       mpc_steps=counters["mpc_steps"], misses_policy=counters["misses_policy"],
                       misses_mpc=counters["misses_mpc"],
                       achieved_utd=counters["updates"] / max(step, 1), **metrics, **last_losses)
            for plant_row in stats.table(step):
                plant_table.append(plant_row)
        table.append(row)
        counters["eval_rows"] += 1
        for key, value in row.items():
            logger.log_scalar(key, float(value), step=step)
        bar.set_postfix(success=row["success_rate"], drops=row["drops"], utd=round(row["achieved_utd"], 2))
        counters["eval_s"] += time.perf_counter() - t0

    def update() -> None:
        with lock:
            batch = replay.sample()
        last_losses.update(sac_update(batch.to(device), sac_loss, optimizers, actor_warmup, counters, o,
                                      cfg.optim.actor_warmup_unit, anchor))

    last_losses = dict(loss_actor=float("nan"), loss_qvalue=float("nan"), loss_alpha=float("nan"), alpha=float("nan"))
    if anchor is not None:
        last_losses.update(loss_anchor=float("nan"))
    bar = tqdm(total=o.total_steps, initial=counters["online_steps"], desc=f"async {a.name}", unit="step",
               mininterval=2.0)
    start = time.perf_counter() - counters["wall_s"]
    if not resuming:
        checkpoint()
    if counters["online_steps"] == 0 and counters["next_eval"] == 0:
        evaluate()
        counters["next_eval"] = cfg.eval.every_steps
    worker_pids = [p.pid for p in getattr(collector.collector, "procs", [])]
    threads = al.learner_threads_with_mpc
    torch.set_num_threads(threads)
    tick_s = 0.1 / cfg.env.time_scale
    if al.learner_nice:
        os.nice(al.learner_nice)  # after the workers started (they inherit the priority at spawn)
    cpu0 = {pid: _cpu_seconds(pid) for pid in [os.getpid(), *worker_pids]}
    wall0 = time.perf_counter()
    feeder = threading.Thread(target=feed, name="plant-feed", daemon=True)
    feeder.start()
    seen = counters["online_steps"]
    try:
        while True:
            if failure:
                raise RuntimeError(f"a plant stopped: {failure[0]}") from failure[0]
            with lock:
                steps = counters["online_steps"]
            if steps >= o.total_steps or not feeder.is_alive():
                break
            wanted = al.learner_threads_with_mpc if mpc.planning(within_s=2 * tick_s) else al.learner_threads
            if wanted != threads:  # fewer threads while an MPC plans, all once none has for two ticks
                threads = wanted
                torch.set_num_threads(threads)
                counters["thread_switches"] += 1
            bar.update(steps - seen)
            seen = steps
            if steps >= counters["next_eval"]:
                evaluate()
                counters["next_eval"] += cfg.eval.every_steps
            if steps >= counters["next_checkpoint"]:
                counters["wall_s"] = time.perf_counter() - start
                checkpoint()
                while counters["next_checkpoint"] <= steps:
                    counters["next_checkpoint"] += cfg.checkpoint_every_steps
            if not replay.can_sample() or counters["updates"] >= o.utd * steps:
                t0 = time.perf_counter()  # nothing to learn from yet, or at the UTD cap: wait for data
                arrived.wait(timeout=0.05)
                arrived.clear()
                counters["learner_wait_s"] += time.perf_counter() - t0
                continue
            update()
            if counters["updates"] % al.publish_every_updates == 0:
                if plant_actor is not actor:
                    plant_actor.load_state_dict(actor.state_dict())
                collector.publish(counters["updates"])
                counters["publishes"] += 1
        feeder.join(timeout=30)
        if failure:
            raise RuntimeError(f"a plant stopped: {failure[0]}") from failure[0]
    except BaseException as err:
        _stop_safely(collector, feeder, checkpoint, replay, out, err)
        raise
    wall = time.perf_counter() - wall0
    cpu1 = {pid: _cpu_seconds(pid) for pid in cpu0}
    cpu_share = {("learner" if pid == os.getpid() else f"plant{worker_pids.index(pid)}"):
                 (None if cpu0[pid] is None or cpu1[pid] is None else round((cpu1[pid] - cpu0[pid]) / wall, 3))
                 for pid in cpu0}
    collector.shutdown()
    bar.close()
    counters["wall_s"] = time.perf_counter() - start
    if counters["online_steps"] >= counters["next_eval"]:
        evaluate()  # the end point of the curve
        counters["next_eval"] += cfg.eval.every_steps
    checkpoint()
    realtime = realtime_summary(cfg, counters, stats, cpu_share, wall)
    write_json(out / "realtime.json", realtime)
    summary = dict(ablation=dict(a), seed=cfg.seed, obj=cfg.env.obj, runner="async", **counters,
                   online_minutes=counters["online_steps"] / 600.0, realtime=realtime)
    write_json(out / "summary.json", summary)
    return summary


def realtime_summary(cfg, counters: dict, stats: PlantStats, cpu_share: dict, wall_s: float) -> dict:
    steps = max(counters["online_steps"], 1)
    misses = counters["misses_policy"] + counters["misses_mpc"]
    mpc_steps = max(counters["mpc_steps"], 1)
    plan = np.asarray(stats.plan_ms) if stats.plan_ms else np.asarray([np.nan])
    stale = np.asarray(stats.staleness) if stats.staleness else np.asarray([np.nan])
    policy_steps = max(steps - counters["mpc_steps"], 1)
    return dict(
        clock=cfg.env.clock, time_scale=float(cfg.env.time_scale), plants=int(cfg.async_learning.plants),
        online_steps=counters["online_steps"], online_minutes=counters["online_steps"] / 600.0, wall_s=wall_s,
        deadline_miss_pct=100.0 * misses / steps,
        policy_miss_pct=100.0 * counters["misses_policy"] / policy_steps,
        mpc_miss_pct=100.0 * counters["misses_mpc"] / mpc_steps,
        misses_policy=counters["misses_policy"], misses_mpc=counters["misses_mpc"],
        achieved_utd=counters["updates"] / steps, target_utd=int(cfg.online.utd),
        updates=counters["updates"], publishes=counters["publishes"],
        mpc_plan_ms_p50=float(np.nanpercentile(plan, 50)), mpc_plan_ms_p95=float(np.nanpercentile(plan, 95)),
        staleness_updates_p50=float(np.nanpercentile(stale, 50)), staleness_updates_p95=float(np.nanpercentile(stale, 95)),
        learner_wait_s=counters["learner_wait_s"], eval_s=counters["eval_s"], cpu_share=cpu_share,
        plants_table=stats.table(counters["online_steps"]), first_misses=stats.misses,
    )


def _stop_safely(collector, feeder, checkpoint, replay, out: Path, err: BaseException) -> None:
    """The learner failed: stop the plants (they hold their last targets), keep what was learned and collected."""
    print(f"train_async: stopping the plants after {type(err).__name__}: {err}")
    try:
        collector.shutdown()
    except Exception as shutdown_err:  # a dead worker may make shutdown itself fail
        print(f"train_async: collector shutdown: {shutdown_err}")
    feeder.join(timeout=10)
    try:
        checkpoint()
        print("train_async: checkpoint committed; rerun the same command to resume")
    except (NonFiniteError, CheckpointError, OSError) as save_err:
        path = out / "replay_at_failure"
        save_buffer(replay.online_buffer, path)
        print(f"train_async: the learner could not be checkpointed ({save_err}); the online replay is in {path}")


@hydra.main(config_path="config", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(train(cfg))


if __name__ == "__main__":
    main()
