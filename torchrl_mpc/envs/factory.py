"""TorchRL entry point: :func:`make_env` builds a hand task as a TorchRL env.

The env is ``GymWrapper(task)`` with the task's info entries (``measured_state`` and the task's flags)
read into the tensordict, plus ``InitTracker`` (policies with per-episode state, like the MPC's warm
start, reset on ``is_init``) and ``RewardSum`` (``episode_reward``). ``num_envs > 1`` gives a
``SerialEnv`` or ``ParallelEnv`` of independently seeded tasks.
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, GymWrapper, InitTracker, ParallelEnv, RewardSum, SerialEnv, TransformedEnv
from torchrl.envs.libs.gym import default_info_dict_reader

from torchrl_mpc.envs.measured_state import MEASURED_STATE_DIM, MEASURED_STATE_KEY
from torchrl_mpc.envs.objects import ObjectSpec
from torchrl_mpc.envs.reality_gap import GAP_FIELDS, RealityGap
from torchrl_mpc.envs.reorientation import ReorientationEnv
from torchrl_mpc.envs.rotation import RotationEnv

__all__ = ["TASKS", "make_gym_env", "make_env", "info_spec"]

TASKS = {"rotation": RotationEnv, "reorientation": ReorientationEnv}


def info_spec(task: str) -> Composite:
    """Specs of the info entries a task publishes into the tensordict."""
    specs = {
        MEASURED_STATE_KEY: Unbounded((MEASURED_STATE_DIM,), dtype=torch.float32),
        "psi": Unbounded((), dtype=torch.float32),
        "dropped": Binary(shape=(), dtype=torch.bool),
        "success": Binary(shape=(), dtype=torch.bool),
        "drops": Bounded(0, 2**62, shape=(), dtype=torch.int64),
        "deadline_missed": Binary(shape=(), dtype=torch.bool),
        "missed_ticks": Bounded(0, 2**62, shape=(), dtype=torch.int64),
        "slipped_ticks": Bounded(0, 2**62, shape=(), dtype=torch.int64),
        "control_period": Unbounded((), dtype=torch.float32),
        "tick_start": Unbounded((), dtype=torch.float64),
        "episode_step": Bounded(0, 2**62, shape=(), dtype=torch.int64),
        "gap_draw": Unbounded((len(GAP_FIELDS),), dtype=torch.float32),
        "object_contacts": Bounded(0, 2**62, shape=(2,), dtype=torch.int64),
    }
    if task == "rotation":
        specs["rotations"] = Bounded(0, 2**62, shape=(), dtype=torch.int64)
    else:
        specs["goal"] = Unbounded((), dtype=torch.float32)
        specs["heading_error"] = Unbounded((), dtype=torch.float32)
    return Composite(specs, shape=())


def _check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {sorted(TASKS)}")


def make_gym_env(task: str = "rotation", **kwargs):
    """The bare gymnasium task (``RotationEnv`` or ``ReorientationEnv``) with ``kwargs``."""
    _check_task(task)
    return TASKS[task](**kwargs)


def _make_wrapped(task: str, seed: int | None, device, task_kwargs: dict, wrappers=()) -> EnvBase:
    gym_env = make_gym_env(task, **task_kwargs)
    for wrap in wrappers:
        gym_env = wrap(gym_env)
    env = GymWrapper(gym_env, device=device)
    spec = info_spec(task)
    env.set_info_dict_reader(default_info_dict_reader(list(spec.keys()), spec=spec))
    if seed is not None:
        env.set_seed(seed)
    return env


def make_env(
    task: str = "rotation",
    *,
    obj: str | ObjectSpec = "hex45",
    gap: str | RealityGap = "hardware-like",
    seed: int | None = None,
    num_envs: int = 1,
    parallel: bool = False,
    device: str | torch.device = "cpu",
    wrappers: Sequence[Callable] = (),
    **task_kwargs,
) -> TransformedEnv:
    """Build a hand task as a TorchRL env.

    Args:
        task: ``"rotation"`` or ``"reorientation"``.

    Keyword Args:
        obj: object name (``hex45``, ``hex35``, ``cylinder55``) or an ``ObjectSpec``.
        gap: reality-gap preset (``hardware-like``, ``nominal``) or a ``RealityGap``.
        seed: seeds the gap draws, sensor noise and goals; sub-env ``i`` of a batch gets ``seed + i``.
        num_envs: ``> 1`` builds a batched env.
        parallel: ``ParallelEnv`` (one process per env) instead of ``SerialEnv``.
        device: tensordict device.
        wrappers: gymnasium wrappers (callables ``env -> env``, innermost first) put around each task
            before ``GymWrapper``, e.g. ``[ObservationNoise, functools.partial(ActionEMA, alpha=0.5)]``.
        **task_kwargs: passed to the task (``continuous``, ``max_episode_steps``, ``render_mode``,
            ``clock="wall"`` with ``time_scale`` for a plant on the clock, ...).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_env("rotation", gap="nominal", seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(3)
        >>> td["next", "measured_state"].shape
        torch.Size([3, 62])
    """
    _check_task(task)
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    task_kwargs = dict(obj=obj, gap=gap, **task_kwargs)
    if num_envs == 1:
        base = _make_wrapped(task, seed, device, task_kwargs, wrappers)
    else:
        factories = [
            functools.partial(_make_wrapped, task, None if seed is None else seed + i, device, task_kwargs, wrappers)
            for i in range(num_envs)
        ]
        batched = ParallelEnv if parallel else SerialEnv
        base = batched(num_envs, factories, device=device)
    return TransformedEnv(base, Compose(InitTracker(), RewardSum()))
