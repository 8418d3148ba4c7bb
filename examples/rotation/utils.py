"""Factories shared by the rotation pipeline's stage scripts (``make_*(cfg)``, as in TorchRL's sota scripts)."""
from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # quiet TorchRL's storage INFO lines

import torch
from hydra.utils import instantiate
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_mpc.collectors import CONTROLLER_KEY
from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import MPCPolicy, SafetyShield

# The keys every stored transition has, in the offline (MPC) and the online buffer alike.
TRANSITION_KEYS = [
    "observation",
    "action",
    CONTROLLER_KEY,
    "episode_id",
    "episode_return",
    "next_action_valid",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
    ("next", "action"),
]


def make_train_env(cfg, seed_offset: int = 0, continuous: bool = False, on_clock: bool = False):
    """The plant as the task's TorchRL env; ``continuous`` (rotation only) lets episodes go on after a rotation;
    ``on_clock`` gives it ``env.clock`` and ``env.time_scale`` (evaluation plants stay in lockstep)."""
    kwargs = dict(continuous=True) if continuous else {}
    if cfg.env.get("reward_speed_cap_deg_s") is not None:
        kwargs.update(reward_speed_cap_deg_s=cfg.env.reward_speed_cap_deg_s)
    if on_clock and cfg.env.get("clock", "lockstep") != "lockstep":
        kwargs.update(clock=cfg.env.clock, time_scale=cfg.env.time_scale)
    return make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + seed_offset,
                    max_episode_steps=cfg.env.max_steps, **kwargs)


def make_mpc(cfg, obj=None) -> MPCPolicy:
    """The MPC of ``config/mpc`` (hydra-instantiated) for the run's task, on the nominal twin of ``obj``
    (default ``env.obj``), seeded with the run's seed."""
    return instantiate(cfg.mpc, twin=obj or cfg.env.obj, task=cfg.env.task, seed=cfg.seed)


def make_shield(cfg, actor, mpc: MPCPolicy | None = None) -> SafetyShield:
    """The MPC safety shield of ``config/shield`` around ``actor`` (with ``mpc``, or the run's MPC)."""
    settings = dict(shield_settings(cfg), drop_predictor=shield_predictor_path(cfg))
    return SafetyShield(actor, mpc if mpc is not None else make_mpc(cfg), **settings)


def shield_predictor_path(cfg) -> Path | None:
    """``shield.drop_predictor`` as a path; a relative one names a file of the run (fit_drop_predictor.py's output)."""
    if not cfg.shield.get("drop_predictor"):
        return None
    path = Path(cfg.shield.drop_predictor)
    return path if path.is_absolute() else Path(cfg.run_dir) / "online" / cfg.run_name / path


def shield_settings(cfg) -> dict:
    """``config/shield`` as :class:`SafetyShield` keyword arguments (``enabled`` says whether a stage uses it)."""
    from omegaconf import OmegaConf

    return {k: v for k, v in OmegaConf.to_container(cfg.shield).items() if k != "enabled"}


def make_buffer(capacity: int, batch_size: int | None = None, sampler=None) -> ReplayBuffer:
    # A plain ReplayBuffer: a TensorDictReplayBuffer would store an extra "index" key, and the
    # offline and online buffers must hold identical keys.
    return ReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size, sampler=sampler)


def select_transitions(td: TensorDictBase) -> TensorDictBase:
    return td.select(*TRANSITION_KEYS, strict=True)


def label_episode(td: TensorDictBase, *, controller: int, episode_id: int) -> TensorDictBase:
    """Tag one episode's transitions with who acted, its id and its (RL) return."""
    steps = td.shape[-1]
    td.set(CONTROLLER_KEY, torch.full((steps,), controller, dtype=torch.int64))
    td.set("episode_id", torch.full((steps,), episode_id, dtype=torch.int64))
    td.set("episode_return", td["next", "reward"].sum().expand(steps).clone().reshape(steps))
    return td


# -- learner ----------------------------------------------------------------------------------
def make_learner(cfg, action_dim: int = 16):
    """Actor, critic ensemble and the online SAC loss (which owns critics, targets and alpha).

    The observation size is the task's (``cfg.env.task``: 60 for rotation, 61 with the reorientation goal).
    """
    from torchrl_mpc.envs import TASKS
    from torchrl_mpc.modules import make_actor, make_critic
    from torchrl_mpc.objectives import EnsembleSACLoss

    observation_dim = TASKS[cfg.env.task].obs_dim
    torch.manual_seed(cfg.seed)
    n = cfg.network
    actor = make_actor(observation_dim, action_dim, num_cells=tuple(n.num_cells))
    critic = make_critic(observation_dim, action_dim, num_cells=tuple(n.num_cells), ensemble_size=n.ensemble_size)
    s = cfg.sac
    loss = EnsembleSACLoss(actor, critic, gamma=s.gamma, tau=s.tau, alpha_init=s.alpha_init,
                           target_entropy=s.target_entropy, sub_sample_len=s.sub_sample_len)
    return actor, loss


def evaluate_task(cfg, env, policy, *, episodes: int, max_steps: int, until_successes: int | None = None,
                  drop_log=None, online_step: int = 0) -> dict:
    """The task's evaluation protocol: full rotations (rotation) or goal reaching (reorientation); each drop
    a row of ``drop_log`` (a ``DropLog``), if given, at ``online_step``."""
    from torchrl_mpc.evaluation import evaluate_reorientation, evaluate_rotation

    evaluate = evaluate_rotation if cfg.env.task == "rotation" else evaluate_reorientation
    return evaluate(env, policy, episodes=episodes, max_steps=max_steps, until_successes=until_successes,
                    drop_log=drop_log, online_step=online_step)


def linear_warmup(optimizer, steps: int):
    """LambdaLR that ramps the learning rate linearly from ~0 to its value over ``steps`` updates."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: min(1.0, (k + 1) / max(steps, 1)))


def make_logger(cfg, out_dir: Path, name: str):
    """A TorchRL logger: CSV files (``<out_dir>/logs/<name>/scalars/*.csv``) or an offline wandb run."""
    from torchrl.record.loggers import CSVLogger, WandbLogger

    backend = cfg.logger.backend
    if backend == "csv":
        return CSVLogger(exp_name=name, log_dir=str(Path(out_dir) / "logs"))
    if backend == "wandb":
        return WandbLogger(exp_name=name, offline=True, save_dir=str(Path(out_dir) / "logs"), project="torchrl_mpc")
    raise ValueError(f"logger.backend must be 'csv' or 'wandb', got {backend!r}")





def fingerprint(cfg, keys=("network", "sac")) -> dict:
    """The settings a checkpoint must share with the run that loads it (``online.total_steps`` may grow)."""
    from omegaconf import DictConfig, ListConfig, OmegaConf

    out = {}
    for key in keys:
        value = cfg[key]
        out[key] = OmegaConf.to_container(value) if isinstance(value, (DictConfig, ListConfig)) else value
    if "online" in out:
        out["online"].pop("total_steps")
    return out


def require(cfg, key: str, kind: type, check, allowed: str) -> None:
    """Raise a ``ValueError`` naming ``key``, its value and what is ``allowed`` unless it is a ``kind`` that passes ``check``.

    ``kind`` is ``int`` or ``float`` (an int is a float here; a bool is neither).
    """
    from omegaconf import OmegaConf

    value = OmegaConf.select(cfg, key)
    kinds = (int, float) if kind is float else (kind,)
    if isinstance(value, bool) or not isinstance(value, kinds) or not check(value):
        raise ValueError(f"{key}={value!r} is not allowed: it must be {allowed}")


def prepare_run_dir(out: Path, store, *, resume: bool, outputs=()) -> bool:
    """Decide, under the run's lock, whether a run resumes; returns True to resume from ``store``.

    Leftovers of killed checkpoint writes are removed first. A run directory holding ``outputs`` (or an
    older run's files) but no checkpoint is never silently restarted: with ``resume`` it is an error, and
    ``resume=False`` starts over after moving everything there to ``<out>.old-<time>``.
    """
    import time

    removed = store.clean()
    if removed:
        print(f"removed leftovers of an interrupted checkpoint write in {store.root}: {removed}")
    if resume and store.exists():
        return True
    legacy = ("checkpoint.pt", "replay")  # an older torchrl_mpc's checkpoint: not loaded (it unpickles)
    found = [name for name in (*outputs, *legacy) if (out / name).exists()] + (["checkpoint"] if store.exists() else [])
    if not found:
        return False
    aside = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
    if resume:
        why = ("an older torchrl_mpc's checkpoint.pt, which is not loaded (its replay dump unpickles code)"
               if "checkpoint.pt" in found else "no checkpoint")
        raise RuntimeError(
            f"{out} holds the outputs of an earlier run ({', '.join(found)}) but {why}: refusing to start over "
            f"silently. Run with resume=false to start over (the old outputs are moved to {aside.name}), or restore "
            "the checkpoint"
        )
    aside.mkdir()
    for p in out.iterdir():
        if p.name != "run.lock":
            os.replace(p, aside / p.name)
    print(f"resume=false: the earlier outputs of {out} were moved to {aside}")
    return False
