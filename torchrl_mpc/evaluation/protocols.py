"""The paper's evaluation protocol: policy-only episodes, success and rotation speed.

:func:`evaluate_rotation` runs ``episodes`` episodes (5 in the paper) of a policy alone, with its
deterministic action (the tanh of the Gaussian mean for the SAC actor), on an env that is *not* the
training env, so evaluation steps and drops never count as training steps or training drops.
Success is a full 2*pi within the env's horizon (90 s) without a drop; ``rotation_speed_deg_s`` is the
mean over successful episodes of 360 deg over the time to success.

With ``until_successes=N`` it runs episodes until N of them succeed (``episodes`` is then the cap on
trials): the paper's extended evaluation reports, e.g., "20 rotations in 28 trials".

:func:`evaluate_time_to_fall` runs fixed-length episodes (30 s by default) on a continuous plant and reports how
long the object stays in the hand, the measure in-hand rotation papers report beside rotation counts.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_mpc.envs.hardware import CONTROL_DT
from torchrl_mpc.keys import CONTROLLER_KEY, POLICY, controller_label
from torchrl_mpc.persistence.drop_log import DropLog

__all__ = ["evaluate_rotation", "evaluate_continuous", "evaluate_consecutive", "evaluate_reorientation",
           "evaluate_time_to_fall"]


def _dropped_by(td) -> str:
    """Who was in charge at the step ``td`` (one step): ``"policy"``, or ``"mpc"`` / ``"hold"`` where the policy
    writes ``controller`` and ``shield_hold`` as the safety shield does."""
    controller = td.get(CONTROLLER_KEY, None)
    return controller_label(POLICY if controller is None else int(controller), bool(td.get("shield_hold", False)))


def _drops_by_controller(dropped_by) -> dict[str, int]:
    """Count drop labels (:func:`_dropped_by`'s; ``None``: no drop) per controller, every controller listed."""
    counts = {"policy": 0, "mpc": 0, "hold": 0}
    for who in dropped_by:
        if who is not None:
            counts[who] += 1
    return counts


def _run_episodes(env: EnvBase, policy, episodes: int, max_steps: int, until_successes: int | None,
                  drop_log: DropLog | None = None, online_step: int = 0):
    """Deterministic policy-only episodes (until ``until_successes`` succeed, if given); returns the
    rollouts and the metrics every task shares: success_rate, eval_drops, eval_return, eval_steps,
    trials, successes. Each episode's drop goes to ``drop_log``, if given, as a row at ``online_step``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if until_successes is not None and not 1 <= until_successes <= episodes:
        raise ValueError(f"until_successes must lie in [1, episodes={episodes}], got {until_successes}")
    rollouts, successes = [], 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            if until_successes is not None and successes >= until_successes:
                break
            rollouts.append(env.rollout(max_steps, policy, break_when_any_done=True))
            if drop_log is not None:
                drop_log.add(rollouts[-1], first_online_step=online_step, step_stride=0)
            successes += bool(rollouts[-1]["next", "success"][-1])
    shared = dict(
        success_rate=successes / len(rollouts),
        eval_drops=sum(bool(td["next", "dropped"][-1]) for td in rollouts),
        eval_return=float(np.mean([float(td["next", "reward"].sum()) for td in rollouts])),
        eval_steps=sum(td.shape[-1] for td in rollouts),
        trials=len(rollouts),
        successes=successes,
    )
    return rollouts, shared


def evaluate_rotation(env: EnvBase, policy, *, episodes: int = 5, max_steps: int = 900,
                      until_successes: int | None = None, drop_log: DropLog | None = None, online_step: int = 0) -> dict:
    """Policy-only rotation episodes; returns success_rate, rotation_speed_deg_s, eval_drops, eval_return.

    Also ``eval_steps``, ``trials`` (episodes run), ``successes``, ``speeds_deg_s`` (one per
    successful episode) and ``max_rotation_deg``: the largest rotation reached per episode, averaged
    over episodes (the paper's pretrained policy reached 140 deg on average over 10 trials). With a
    :class:`~torchrl_mpc.persistence.DropLog`, each drop is a row numbered ``online_step`` (the training step an
    evaluation runs at; its ``episode_step`` says where in the episode it fell).
    """
    rollouts, shared = _run_episodes(env, policy, episodes, max_steps, until_successes, drop_log, online_step)
    speeds = [360.0 / (td.shape[-1] / 10.0) for td in rollouts if bool(td["next", "success"][-1])]
    reached = [math.degrees(float(td["next", "psi"].max())) for td in rollouts]
    return dict(shared, rotation_speed_deg_s=float(np.mean(speeds)) if speeds else 0.0, speeds_deg_s=speeds,
                max_rotation_deg=float(np.mean(reached)))


def evaluate_continuous(env: EnvBase, policy, *, rotations: int, max_steps: int,
                        stall_steps: int | None = None, drop_log: DropLog | None = None, first_step: int = 0) -> dict:
    """One long policy-only run (the env must be built with ``continuous=True``).

    Runs until ``rotations`` full rotations, a drop, ``max_steps``, or (with ``stall_steps``) that many
    steps without completing a rotation: the object is held but no longer turned, where an operator
    would step in. Returns the rotations done, whether it dropped or stalled, who was in charge at the drop
    (``dropped_by``: ``"policy"``, or ``"mpc"`` / ``"hold"`` where ``policy`` writes ``controller`` and
    ``shield_hold`` as the safety shield does; ``None`` without a drop), the mean speed and the duration
    of each rotation (s, for speed-over-time plots). With a :class:`~torchrl_mpc.persistence.DropLog` every
    step is passed to it, numbered from ``first_step``, so that a drop leaves its row (who was in charge,
    the speed before it, the grasp).
    """
    if rotations < 1 or max_steps < 1 or (stall_steps is not None and stall_steps < 1):
        raise ValueError(f"need rotations, max_steps and stall_steps >= 1, got {rotations}, {max_steps}, {stall_steps}")
    completed_at, steps, dropped, stalled, done, dropped_by = [], 0, False, False, 0, None
    pending, logged = [], 0  # steps not yet passed to drop_log, and how many were
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        while steps < max_steps and len(completed_at) < rotations:
            td = env.step(policy(td))
            steps += 1
            nxt = td["next"]
            if drop_log is not None:
                pending.append(td)
                if len(pending) == 50:  # in batches: one stack per 5 s of the plant's time, not one per step
                    drop_log.add(torch.stack(pending), first_online_step=first_step + logged)
                    logged, pending = logged + len(pending), []
            if int(nxt["rotations"]) > done:
                done = int(nxt["rotations"])
                completed_at.append(steps)
            if bool(nxt["done"].any()):
                dropped = bool(nxt["dropped"])
                if dropped:
                    dropped_by = _dropped_by(td)
                break
            if stall_steps is not None and steps - (completed_at[-1] if completed_at else 0) >= stall_steps:
                stalled = True
                break
            td = step_mdp(td)
    if pending:
        drop_log.add(torch.stack(pending), first_online_step=first_step + logged)
    durations = np.diff(np.concatenate([[0], completed_at])) / 10.0
    return dict(
        rotations=len(completed_at),
        dropped=dropped,
        dropped_by=dropped_by,
        stalled=stalled,
        steps=steps,
        speed_deg_s=360.0 * len(completed_at) / (completed_at[-1] / 10.0) if completed_at else 0.0,
        rotation_durations_s=durations.tolist(),
        target_rotations=rotations,
    )


def evaluate_consecutive(env: EnvBase, policy, *, rotations: int, max_steps: int, stall_steps: int = 600,
                         drop_log: DropLog | None = None) -> dict:
    """Rotate ``rotations`` times in a row, as on a rig: a drop costs a reset, is counted, and the count goes on.

    Chains :func:`evaluate_continuous` runs (the env must be built with ``continuous=True`` and a
    horizon long enough for the whole test) until ``rotations`` rotations in total or ``max_steps``
    steps. A run that goes ``stall_steps`` steps (60 s by default) without a rotation is stopped and
    counted as a stall, then reset like a drop. Returns the total rotations, the drops, the stalls, the
    number of runs, the speed over the whole test (``speed_deg_s``: all rotations over all steps,
    the time lost to drops and stalls included) and while rotating (over the completed rotations'
    durations only), every rotation's duration and completion time (s, for speed-over-time plots), and
    the rotations of each run (``rotations_per_run``).

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_mpc.envs import make_env
        >>> env = make_env("rotation", gap="nominal", continuous=True, max_episode_steps=5, seed=0)
        >>> hold = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])
        >>> metrics = evaluate_consecutive(env, hold, rotations=1000, max_steps=20)
        >>> metrics["rotations"], metrics["drops"], metrics["runs"]  # holding still never rotates
        (0, 0, 1)
    """
    if rotations < 1 or max_steps < 1:
        raise ValueError(f"need rotations >= 1 and max_steps >= 1, got {rotations} and {max_steps}")
    durations, drops, stalls, steps, per_run, dropped_by = [], 0, 0, 0, [], []
    while len(durations) < rotations and steps < max_steps:
        run = evaluate_continuous(env, policy, rotations=rotations - len(durations), max_steps=max_steps - steps,
                                  stall_steps=stall_steps, drop_log=drop_log, first_step=steps)
        per_run.append(run["rotations"])
        steps += run["steps"]
        drops += run["dropped"]
        dropped_by.append(run["dropped_by"])
        stalls += run["stalled"]
        durations += run["rotation_durations_s"]
        if not (run["dropped"] or run["stalled"]) and run["rotations"] == 0:
            break  # the episode ran out without a rotation, a drop or a stall: nothing more to learn from it
    times = np.cumsum(durations)
    return dict(
        rotations=len(durations),
        drops=drops,
        stalls=stalls,
        runs=len(per_run),
        steps=steps,
        speed_deg_s=360.0 * len(durations) / (steps / 10.0) if steps else 0.0,
        speed_while_rotating_deg_s=360.0 * len(durations) / float(np.sum(durations)) if durations else 0.0,
        rotation_durations_s=[float(d) for d in durations],
        rotation_completed_at_s=[float(t) for t in times],
        rotations_per_run=per_run,  # where in a run the drops come: before the first rotation, or after
        drops_by_controller=_drops_by_controller(dropped_by),
        target_rotations=rotations,
        max_steps=max_steps,  # the test's cap: with fewer rotations than the target it says why the test ended
        stall_steps=stall_steps,
    )


def evaluate_reorientation(env: EnvBase, policy, *, episodes: int = 5, max_steps: int = 100,
                           until_successes: int | None = None, drop_log: DropLog | None = None,
                           online_step: int = 0) -> dict:
    """Policy-only goal-reaching episodes of the reorientation task (a fresh goal heading each episode).

    Per episode: success (within tolerance for the hold time, no drop), the final |heading error| and
    the reaching speed, |initial heading error| over the time to success. Returns success_rate,
    heading_error_deg (mean final |error| over all episodes), reaching_speed_deg_s and its std (over
    successes), eval_drops, eval_return, eval_steps, trials, successes. ``until_successes`` as in
    :func:`evaluate_rotation`, as are ``drop_log`` and ``online_step``.
    """
    rollouts, shared = _run_episodes(env, policy, episodes, max_steps, until_successes, drop_log, online_step)
    errors = [float(np.degrees(abs(float(td["next", "heading_error"][-1])))) for td in rollouts]
    speeds = [float(np.degrees(abs(float(td["heading_error"][0])))) / (td.shape[-1] / 10.0)
              for td in rollouts if bool(td["next", "success"][-1])]
    return dict(
        shared,
        heading_error_deg=float(np.mean(errors)),
        reaching_speed_deg_s=float(np.mean(speeds)) if speeds else 0.0,
        reaching_speed_std_deg_s=float(np.std(speeds)) if speeds else 0.0,
    )


def evaluate_time_to_fall(env: EnvBase, policy, *, episodes: int, episode_s: float = 30.0,
                          drop_log: DropLog | None = None) -> dict:
    """Fixed-length policy-only episodes on a continuous plant: how long the object stays in the hand.

    Each of ``episodes`` episodes runs ``episode_s`` seconds (300 control steps at 10 Hz by default) from a reset,
    or until the object drops; full rotations do not end it (the env must be built with ``continuous=True`` and
    ``max_episode_steps`` of at least the episode's steps, else the test says so). Per episode: the time to the
    first drop (the time of the step that dropped it; ``episode_s`` when it never drops), the full rotations, the
    mean speed while held (the rotation angle before the drop over the time held) and who was in charge at the drop
    (``"policy"``, or ``"mpc"`` / ``"hold"`` behind the safety shield; ``None`` without a drop).

    Returns ``time_to_fall_mean_s`` and ``time_to_fall_median_s`` (over episodes, the survivors counted at
    ``episode_s``), ``survival_rate`` (the share of episodes that held the object to the end), ``survived``,
    ``drops`` and ``drops_by_controller``, ``rotations`` (in all), ``speed_deg_s`` (mean over episodes), the
    per-episode lists (``times_to_fall_s``, ``rotations_per_episode``, ``speeds_deg_s``, ``dropped_by``),
    ``episodes``, ``episode_s`` and ``steps``. With a :class:`~torchrl_mpc.persistence.DropLog`, each drop is a
    row numbered by the test's steps.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl_mpc.envs import make_env
        >>> env = make_env("rotation", gap="nominal", continuous=True, max_episode_steps=10, seed=0)
        >>> hold = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])
        >>> metrics = evaluate_time_to_fall(env, hold, episodes=2, episode_s=1.0)
        >>> metrics["times_to_fall_s"], metrics["survival_rate"], metrics["steps"]  # held still for the whole second
        ([1.0, 1.0], 1.0, 20)
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(episode_s, bool) or not isinstance(episode_s, (int, float)) or not math.isfinite(episode_s) \
            or episode_s <= 0:
        raise ValueError(f"episode_s must be a duration > 0 s, got {episode_s!r}")
    rate = round(1.0 / CONTROL_DT)  # control steps per second; times are steps / rate (exact tenths, not k * 0.1)
    n_steps = round(episode_s * rate)
    if n_steps < 1 or not math.isclose(n_steps / rate, episode_s, rel_tol=0, abs_tol=1e-9):
        raise ValueError(f"episode_s must be a whole number of control steps ({CONTROL_DT} s each), got {episode_s!r}")
    times, rotations, speeds, dropped_by, steps = [], [], [], [], 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(n_steps, policy, break_when_any_done=True)
            if drop_log is not None:
                drop_log.add(td, first_online_step=steps)
            n, nxt = td.shape[-1], td["next"]
            dropped = bool(nxt["dropped"][-1])
            if n < n_steps and not dropped:
                raise ValueError(f"the episode ended after {n} of its {n_steps} steps without a drop: build the env "
                                 f"with continuous=True (full rotations must not end it) and max_episode_steps >= "
                                 f"{n_steps}")
            steps += n
            # Held until the drop's step: the fall itself twists the object, so the angle is the one before it.
            # The angle turned is the full rotations and psi (which restarts from 0 after each of them).
            held_steps = n - 1 if dropped else n
            angle = (2 * math.pi * int(nxt["rotations"][held_steps - 1]) + float(nxt["psi"][held_steps - 1])
                     if held_steps else 0.0)
            times.append(n / rate if dropped else float(episode_s))
            rotations.append(int(nxt["rotations"].max()))
            speeds.append(math.degrees(angle) / (held_steps / rate) if held_steps else 0.0)
            dropped_by.append(_dropped_by(td[-1]) if dropped else None)
    by_controller = _drops_by_controller(dropped_by)
    survived = sum(who is None for who in dropped_by)
    return dict(
        time_to_fall_mean_s=float(np.mean(times)),
        time_to_fall_median_s=float(np.median(times)),
        survival_rate=survived / episodes,
        survived=survived,
        drops=episodes - survived,
        drops_by_controller=by_controller,
        rotations=int(sum(rotations)),
        speed_deg_s=float(np.mean(speeds)),
        times_to_fall_s=[float(t) for t in times],
        rotations_per_episode=rotations,
        speeds_deg_s=[float(v) for v in speeds],
        dropped_by=dropped_by,
        episodes=episodes,
        episode_s=float(episode_s),
        steps=steps,
    )
