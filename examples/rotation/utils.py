"""Factories shared by the rotation pipeline's stage scripts (``make_*(cfg)``, as in TorchRL's sota scripts)."""
from __future__ import annotations

import json
import os
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # quiet TorchRL's storage INFO lines

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_mpc.collectors import CONTROLLER_KEY
from torchrl_mpc.envs import DigitalTwin, make_env
from torchrl_mpc.modules import MPCPolicy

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


def make_train_env(cfg, seed_offset: int = 0):
    return make_env(cfg.env.task, obj=cfg.env.obj, gap=cfg.env.gap, seed=cfg.seed + seed_offset,
                    max_episode_steps=cfg.env.max_steps)


def make_mpc(cfg, obj=None) -> MPCPolicy:
    m = cfg.mpc
    twin = DigitalTwin(obj or cfg.env.obj, timestep=m.twin_timestep)
    return MPCPolicy(twin, task=cfg.env.task, horizon=m.horizon, num_samples=m.num_samples,
                     num_elites=m.num_elites, iterations=m.iterations,
                     target_speed_deg_s=m.target_speed_deg_s, seed=cfg.seed)


def make_buffer(capacity: int, batch_size: int | None = None, sampler=None) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=batch_size, sampler=sampler)


def select_transitions(td: TensorDictBase) -> TensorDictBase:
    return td.select(*TRANSITION_KEYS, strict=True)


def write_json(path: str | os.PathLike, payload: dict) -> None:
    """Crash-safe JSON write (temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    os.replace(tmp, path)


def label_episode(td: TensorDictBase, *, controller: int, episode_id: int) -> TensorDictBase:
    """Tag one episode's transitions with who acted, its id and its (RL) return."""
    steps = td.shape[-1]
    td.set(CONTROLLER_KEY, torch.full((steps,), controller, dtype=torch.int64))
    td.set("episode_id", torch.full((steps,), episode_id, dtype=torch.int64))
    td.set("episode_return", td["next", "reward"].sum().expand(steps).clone().reshape(steps))
    return td
