"""Stage 3: online SAC with the 10-critic ensemble, mixed replay and MPC-guided collection (lockstep).

Reads top to bottom like TorchRL's sota scripts: checks -> run directory -> learner (optionally
pretrained) -> run records -> plant, MPC and shield -> driver. The learner and both drivers are library
code (``torchrl_mpc.trainers``); this script only builds them from ``config/train.yaml``. The ablation
switches pick the uses of MPC: R (30 % of every minibatch from the fixed MPC buffer), P (start from the
pretrained actor and critics), G (MPC chunks during collection, decaying to none after K steps).

Every ``eval.every_steps`` online steps, ``eval.episodes`` policy-only episodes run on a separate plant
(they count neither as training steps nor as training drops); rows go to ``evaluations.csv`` against
online_minutes (env steps / 10 Hz) and wall time, every training drop to ``drops.csv``, every evaluation
drop to ``eval_drops.csv``. Every ``checkpoint_every_steps`` the run commits one checkpoint generation
(``checkpoint/``); a rerun resumes (``resume=true``) bit for bit, ``resume=false`` starts over after moving
the old outputs aside. One process at a time holds a run (``run.lock``).

    python examples/rotation/train_online.py ablation=full seed=0 online.total_steps=27000

``init_checkpoint`` starts from another run's learner instead (actor, critics, targets, temperature; fresh
optimisers), e.g. to adapt a trained policy to a new object (``examples/adaptation``). ``shield.enabled=true``
puts the policy's steps behind the MPC safety shield; ``shield.learn_from_refusals``, ``shield.risk_critic``,
``shield.risk_actor_weight``, ``shield.risk_budget`` and ``shield.risk_threshold`` let the learner learn from it
(``config/shield``).
``viewer=spawn`` (or ``viewer=FILE.rrd`` headless) streams the plant's steps to rerun (``config/train.yaml``).
``train_async.py`` is the same stage on the wall clock.
"""
from __future__ import annotations

from pathlib import Path

import hydra
from omegaconf import DictConfig

from torchrl_mpc.evaluation import LiveView
from torchrl_mpc.persistence import CheckpointStore, RunLock, load_mpc_buffer
from torchrl_mpc.runtime import configure_cpu_learner
from torchrl_mpc.trainers import LockstepRunner, prepare_run_dir
from utils import (check_train_config, learner_threads, make_mpc, make_online_learner, make_online_run, make_schedule,
                   make_shield, make_train_env)


def train(cfg: DictConfig) -> dict:
    run_dir = Path(cfg.run_dir)
    check_train_config(cfg, run_dir)
    out = run_dir / "online" / cfg.run_name
    a = cfg.ablation
    with RunLock(out):
        configure_cpu_learner()  # flush denormals, keep malloc from returning buffers (benchmarks/learner.py)
        store = CheckpointStore(out / "checkpoint")
        resuming = prepare_run_dir(out, store, resume=bool(cfg.resume), outputs=("evaluations.csv", "summary.json"))
        generation = store.load() if resuming else None  # verified; falls back to the previous one, saying so

        # -- learner and its records ------------------------------------------------------------------
        offline, dataset_id = load_mpc_buffer(run_dir) if (a.replay or a.pretrain) else (None, None)
        learner = make_online_learner(cfg, run_dir, offline, start=not resuming)
        run = make_online_run(cfg, out, learner, generation=generation, dataset_id=dataset_id)

        # -- the plant, the MPC and the shield ----------------------------------------------------------
        env = make_train_env(cfg, continuous=cfg.env.continuous, on_clock=True)
        mpc = make_mpc(cfg) if (a.guidance or cfg.shield.enabled) else None
        policy = (make_shield(cfg, learner.plant_actor, mpc, risk_network=learner.plant_risk_network)
                  if cfg.shield.enabled else learner.plant_actor)
        viewer = LiveView(str(cfg.viewer)) if cfg.viewer else None  # off by default
        runner = LockstepRunner(run, env, policy=policy, mpc=mpc if a.guidance else None,
                                schedule=make_schedule(cfg) if a.guidance else None,
                                frames_per_batch=cfg.online.frames_per_batch, total_steps=cfg.online.total_steps,
                                seed=cfg.seed, viewer=viewer, num_threads=learner_threads(cfg))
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
