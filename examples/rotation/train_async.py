"""Stage 3 on the clock: the plants never wait, the learner runs beside them.

The lockstep runner (``train_online.py``) freezes the plant while it learns. A rig does not freeze, so this
runner uses :class:`torchrl_mpc.trainers.AsyncRunner`: one TorchRL worker process per plant runs the chunked
MPC/policy mixture (behind the safety shield with ``shield.enabled=true``) on a plant in wall-clock mode
(``env.clock=wall``, ``env.time_scale``) at the control rate, streaming ``async_learning.frames_per_batch``
steps at a time; the learner (this process) stores them, learns as fast as it can up to ``online.utd``
updates per collected step, and publishes the actor's weights every ``async_learning.publish_every_updates``
updates.

Same config as the lockstep runner (``config/train.yaml``), same checkpoints, curves and drop rows; plus
``plants.csv`` (per-plant steps, drops, controller shares and misses at every evaluation) and
``realtime.json`` (achieved UTD, weight staleness, MPC plan times, CPU share per process). Evaluations run
policy-only episodes on a separate lockstep plant in this process (they pause the learner, never the plants).

    python examples/rotation/train_async.py env.clock=wall env.time_scale=1 seed=0 online.total_steps=27000

With ``async_learning.backend=ray`` each plant is a Ray actor instead, on whichever node of a Ray cluster has
the resources it asks for (``async_learning.ray_plant_resources``); the learner joins the cluster this node
belongs to (``ray start``, or ``RAY_ADDRESS``), else starts a local Ray instance. See ``docs/ray.md``:

    python examples/rotation/train_async.py env.clock=wall async_learning.backend=ray async_learning.plants=4

A learner that fails stops the plants (each holds its last joint targets) and commits its checkpoint; so does a
plant that is lost (its process or its Ray node): the run stops rather than going on with fewer plants. A
resumed run restores learner, optimisers, replay and counters and starts fresh episodes.

``viewer=spawn`` (or ``viewer=runs/live.rrd`` headless) streams the plants to rerun as the learner receives
them: the hand's joints, the object's pose, who is in charge, the shield's interventions, reward, rotation.
"""
from __future__ import annotations

import functools
import sys
from collections.abc import Mapping
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from torchrl_mpc.envs import PlantTag
from torchrl_mpc.evaluation import LiveView
from torchrl_mpc.persistence import CheckpointStore, MetricsTable, RunLock, load_mpc_buffer
from torchrl_mpc.runtime import configure_cpu_learner
from torchrl_mpc.trainers import AsyncRunner, prepare_run_dir
from utils import (check_train_config, make_mpc, make_online_learner, make_online_run, make_schedule, make_shield,
                   make_train_env, require, risk_warning)


def make_plant(cfg: DictConfig, plant: int):
    """Plant ``plant`` of the fleet: its own seed, on the clock, tagged with its id."""
    env = make_train_env(cfg, seed_offset=1000 * plant, continuous=cfg.env.continuous, on_clock=True)
    return env.append_transform(PlantTag(plant))


def check_async_config(cfg: DictConfig, run_dir: Path) -> None:
    if cfg.learner.threads is not None:
        raise ValueError(f"learner.threads={cfg.learner.threads!r} is train_online.py's: train_async.py sets its learner's "
                         "threads with async_learning.learner_threads and learner_threads_with_mpc; leave learner.threads "
                         "null here")
    check_train_config(cfg, run_dir)
    if cfg.env.clock != "wall":
        raise ValueError(f"train_async.py runs the plants on the clock: env.clock must be wall, got {cfg.env.clock!r} "
                         "(train_online.py is the lockstep runner)")
    if not cfg.ablation.guidance:
        raise ValueError(f"train_async.py runs the MPC-guided mixture; ablation {cfg.ablation.name!r} has no guidance: "
                         "use train_online.py for it")
    if risk_warning(cfg):
        raise ValueError("shield.risk_threshold and shield.risk_quantile are not for train_async.py: its plants would "
                         "warn with the risk critic "
                         "they started with, never the learner's (train_online.py shares it)")
    for key in ("async_learning.plants", "async_learning.frames_per_batch", "async_learning.publish_every_updates",
                "async_learning.learner_threads", "async_learning.learner_threads_with_mpc"):
        require(cfg, key, int, lambda v: v >= 1, "an integer >= 1")
    require(cfg, "async_learning.learner_nice", int, lambda v: 0 <= v <= 19, "an integer in [0, 19]")
    if cfg.async_learning.mpc_deadline is not None:
        require(cfg, "async_learning.mpc_deadline", float, lambda v: 0 < v <= 1,
                "null (the MPC's fixed budget) or a share of the control tick in (0, 1]")
    require(cfg, "async_learning.utd_warning", float, lambda v: 0 <= v <= 1, "a share in [0, 1]")
    require(cfg, "async_learning.backend", str, lambda v: v in ("process", "ray"), "process or ray")
    resources = cfg.async_learning.ray_plant_resources
    if resources is not None and (cfg.async_learning.backend != "ray" or not isinstance(resources, Mapping)):
        raise ValueError(f"async_learning.ray_plant_resources={resources} is not allowed: it is a mapping of Ray "
                         "resources (ray.remote options) for async_learning.backend=ray, or null")
    if cfg.async_learning.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as err:
            raise ValueError("async_learning.backend=ray needs Ray: pip install -e '.[ray]' (or pip install ray)") from err


def plant_mpc_deadline_s(cfg: DictConfig) -> float | None:
    """The plants' MPC time budget (s): ``mpc.deadline_s`` when set, else ``async_learning.mpc_deadline`` of the
    wall-clock tick (``0.1 / env.time_scale`` s), else none (the fixed budget)."""
    if cfg.mpc.deadline_s is not None:
        return float(cfg.mpc.deadline_s)
    share = cfg.async_learning.mpc_deadline
    return None if share is None else float(share) * 0.1 / cfg.env.time_scale


def ray_options(cfg: DictConfig) -> dict:
    """AsyncRunner's Ray settings: each plant's resources, and ``utils.py`` shipped to every node (the plant
    constructor below builds its env with it; Ray copies this script's own functions by value)."""
    resources = cfg.async_learning.ray_plant_resources
    return dict(ray_plant_resources=None if resources is None else OmegaConf.to_container(resources),
                ray_init_config=dict(runtime_env={"py_modules": [sys.modules[make_train_env.__module__]]}))


def train(cfg: DictConfig) -> dict:
    run_dir = Path(cfg.run_dir)
    check_async_config(cfg, run_dir)
    out = run_dir / "online" / cfg.run_name
    a, al = cfg.ablation, cfg.async_learning
    with RunLock(out):
        configure_cpu_learner()
        store = CheckpointStore(out / "checkpoint")
        resuming = prepare_run_dir(out, store, resume=bool(cfg.resume),
                                   outputs=("evaluations.csv", "summary.json", "plants.csv"))
        generation = store.load() if resuming else None

        # -- the learner (this process) and its records ------------------------------------------------
        offline, dataset_id = load_mpc_buffer(run_dir) if (a.replay or a.pretrain) else (None, None)
        learner = make_online_learner(cfg, run_dir, offline, start=not resuming)
        run = make_online_run(cfg, out, learner, generation=generation, dataset_id=dataset_id, runner="async")

        # -- the plants: one TorchRL worker process each -----------------------------------------------
        # Against the tick, not a fixed amount of work: the same config stays on time on a slower, busier machine.
        mpc = make_mpc(cfg, deadline_s=plant_mpc_deadline_s(cfg))
        policy = make_shield(cfg, learner.plant_actor, mpc) if cfg.shield.enabled else learner.plant_actor
        viewer = LiveView(str(cfg.viewer)) if cfg.viewer else None  # off by default
        runner = AsyncRunner(
            run, [functools.partial(make_plant, cfg, i) for i in range(al.plants)], mpc=mpc,
            schedule=make_schedule(cfg), policy=policy, frames_per_batch=al.frames_per_batch,
            total_steps=cfg.online.total_steps, seed=cfg.seed, publish_every_updates=al.publish_every_updates,
            learner_threads=al.learner_threads, learner_threads_with_mpc=al.learner_threads_with_mpc,
            learner_nice=al.learner_nice, tick_s=0.1 / cfg.env.time_scale, utd_warning=al.utd_warning,
            plants_table=MetricsTable(out / "plants.csv", resume=resuming), backend=al.backend, viewer=viewer,
            **(ray_options(cfg) if al.backend == "ray" else {}))
        try:
            return runner.run()
        finally:
            if viewer is not None:
                viewer.close()


@hydra.main(config_path="config", config_name="train", version_base="1.3")
def main(cfg: DictConfig) -> None:
    print(train(cfg))


if __name__ == "__main__":
    main()
