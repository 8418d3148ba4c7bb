"""The learner's torch intra-op thread count, picked by timing the learner's own update on this machine now.

Why: on an idle machine an update with one thread per core is faster than with one thread. With other
processes on the same cores it is the other way round: at every parallel region the threads wait for one
that the OS has descheduled, and one thread is faster, by far more than the lost core would cost
(``benchmarks/threads.py`` times both, idle and with busy processes beside it). No fixed count is right
on both machines, so :class:`ThreadTuner` measures: a few critic updates' work at each candidate count,
interleaved, and the fastest mean wins. The count is the process's (``torch.set_num_threads``): whatever else runs
torch in it (the plant's actor, say) gets it too.

A different thread count changes the order of the update's floating-point sums, so a run whose picks
differ from another's differs from it in the last bits (and, as training amplifies them, beyond): pin a
count where bit-exact reruns matter.
"""
from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

__all__ = ["ThreadTuner", "critic_update_workload", "default_thread_candidates", "fastest_num_threads"]


# torch's own count, read when this module is first imported (before anything here changes it)
_TORCH_DEFAULT_THREADS = torch.get_num_threads()


def default_thread_candidates() -> tuple[int, ...]:
    """1, torch's default count, the powers of two below the cores this process may run on, and that core count."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    counts = {1, cores, _TORCH_DEFAULT_THREADS}
    n = 2
    while n < cores:
        counts.add(n)
        n *= 2
    return tuple(sorted(counts))


def _check_candidates(candidates: Sequence[int]) -> tuple[int, ...]:
    candidates = tuple(candidates)
    bad = [n for n in candidates if isinstance(n, bool) or not isinstance(n, int) or n < 1]
    if not candidates or bad:
        raise ValueError(f"candidates={candidates!r} is not allowed: it must be a non-empty sequence of integers >= 1")
    return tuple(dict.fromkeys(candidates))  # order kept, repeats dropped


def fastest_num_threads(workload: Callable[[], Any], candidates: Sequence[int] | None = None, *, rounds: int = 5,
                        calls: int = 2, warmup: int = 1, min_rounds: int = 2, clear_margin: float | None = 1.25) -> dict:
    """Time ``workload`` at each candidate ``torch.set_num_threads`` count and leave torch at the fastest.

    The counts take turns, round after round, so that a change of load on the machine hits them all alike;
    each count's time is its mean over every timed call (on shared cores the slow calls are the cost, so no
    median hides them). Ties go to the fewer threads. The rounds stop early, from round ``min_rounds`` on, once
    one count is clearly the fastest (every other count's mean at least ``clear_margin`` times its own): on a busy
    machine the slow counts' calls are what a pick costs, and a count that far behind does not catch up.

    Args:
        workload: what to time (called ``len(candidates) * (warmup + rounds * calls)`` times).
        candidates: thread counts to try. Defaults to :func:`default_thread_candidates`.

    Keyword Args:
        rounds (int): turns per count. Defaults to 5.
        calls (int): calls per turn. Defaults to 2.
        warmup (int): untimed calls per count first. Defaults to 1.
        min_rounds (int): rounds before an early stop can come (with fewer ``rounds`` none does). Defaults to 2.
        clear_margin (float or None): the lead (a factor > 1 on the mean time) that stops the rounds early;
            ``None``: every round runs. Defaults to 1.25.

    Returns:
        ``{"num_threads": fastest, "ms": {count: milliseconds per call}, "rounds": rounds run}``.

    Examples:
        >>> import torch
        >>> x = torch.randn(128, 128)
        >>> pick = fastest_num_threads(lambda: x @ x, candidates=(1,), rounds=1, calls=1)
        >>> pick["num_threads"], torch.get_num_threads()
        (1, 1)
    """
    candidates = _check_candidates(default_thread_candidates() if candidates is None else candidates)
    for name, value, low in (("rounds", rounds, 1), ("calls", calls, 1), ("warmup", warmup, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}={value!r} is not allowed: it must be an integer >= {low}")
    if isinstance(min_rounds, bool) or not isinstance(min_rounds, int) or min_rounds < 1:
        raise ValueError(f"min_rounds={min_rounds!r} is not allowed: it must be an integer >= 1")
    if clear_margin is not None and (isinstance(clear_margin, bool) or not isinstance(clear_margin, (int, float))
                                     or not clear_margin > 1.0):
        raise ValueError(f"clear_margin={clear_margin!r} is not allowed: it must be a factor > 1 (the fastest "
                         "count's lead that stops the rounds early) or None (every round runs)")
    before = torch.get_num_threads()
    times: dict[int, list[float]] = {n: [] for n in candidates}
    try:
        for n in candidates:
            torch.set_num_threads(n)
            for _ in range(warmup):
                workload()
        for done in range(1, rounds + 1):
            for n in candidates:
                torch.set_num_threads(n)
                start = time.perf_counter()
                for _ in range(calls):
                    workload()
                times[n].append((time.perf_counter() - start) / calls)
            if clear_margin is not None and done >= min_rounds and _clear_lead(times, clear_margin):
                break
    except BaseException:
        torch.set_num_threads(before)  # a failed workload leaves torch as it found it
        raise
    ms = {n: 1000.0 * statistics.fmean(t) for n, t in times.items()}
    best = min(sorted(ms), key=ms.__getitem__)  # sorted first: a tie goes to the fewer threads
    torch.set_num_threads(best)
    return dict(num_threads=best, ms=ms, rounds=done)


def _clear_lead(times: dict[int, list[float]], margin: float) -> bool:
    """Whether one count's mean time is at least ``margin`` times below every other count's."""
    means = sorted(statistics.fmean(t) for t in times.values())
    return len(means) == 1 or means[1] >= margin * means[0]


class _CriticStep:
    """One critic update's work on the learner's own loss, without changing it: the loss and its gradients with
    respect to the critics (``torch.autograd.grad``: no ``.grad`` is written), then an Adam step on clones of the
    critics' weights (:attr:`shadow`)."""

    def __init__(self, loss, batch):
        self.loss, self.batch = loss, batch
        self.params = list(loss.qvalue_network_params.values(True, True))
        self.shadow = [p.detach().clone() for p in self.params]
        self.optimizer = torch.optim.Adam(self.shadow, lr=1e-6)

    def __call__(self) -> None:
        with torch.random.fork_rng(devices=[]):  # the loss draws its target critics
            loss_q, _ = self.loss.qvalue_loss(self.batch)
        grads = torch.autograd.grad(loss_q, self.params, allow_unused=True)
        for weight, grad in zip(self.shadow, grads):
            weight.grad = grad
        self.optimizer.step()


def critic_update_workload(learner) -> Callable[[], None] | None:
    """One critic update's work (the loss, its backward, an Adam step) on one sample of ``learner``'s replay, as a
    timing workload: the eager update, whatever ``compile_update`` says.

    The learner, its replay and the random state are left as they were: the gradients go to no ``.grad``, the
    Adam step to clones of the critics' weights, and the sample is drawn, like every call's target critics,
    with the random state forked. ``None`` while the replay cannot sample yet.

    Args:
        learner: an :class:`~torchrl_mpc.trainers.OnlineLearner` (anything with ``loss``, an
            :class:`~torchrl_mpc.objectives.EnsembleSACLoss`-like ``qvalue_loss``, ``replay`` and ``device``).
    """
    replay = learner.replay
    can_sample = getattr(replay, "can_sample", None)
    if not (can_sample() if can_sample is not None else len(replay) > 0):
        return None
    with torch.random.fork_rng(devices=[]):
        batch = replay.sample().to(learner.device)
    return _CriticStep(learner.loss, batch)


class ThreadTuner:
    """Re-picks a CPU learner's thread count with :func:`fastest_num_threads` whenever :meth:`request` asks.

    A driver requests a pick at its stop points (a checkpoint interval's start) and calls :meth:`maybe_tune`
    before each batch of updates; the pick runs there, at the first call whose replay can sample, and leaves
    the learner and the random state untouched (:func:`critic_update_workload`). :attr:`picks` keeps every
    pick this process made, with the online step it was made at.

    Args:
        learner: the :class:`~torchrl_mpc.trainers.OnlineLearner` (on CPU).
        candidates: thread counts to try. Defaults to :func:`default_thread_candidates`.

    Keyword Args:
        rounds (int), calls (int): as in :func:`fastest_num_threads`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.data import MixedReplayBuffer
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss
        >>> from torchrl_mpc.trainers import OnlineLearner
        >>> actor = make_actor(4, 2, num_cells=(8,))
        >>> loss = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(8,), ensemble_size=2), target_entropy=-2.0)
        >>> learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=4),
        ...                         actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4)
        >>> tuner = ThreadTuner(learner, candidates=(1,))
        >>> tuner.maybe_tune(online_step=0) is None  # nothing to sample yet: the pick waits
        True
        >>> n = 8
        >>> learner.replay.extend(TensorDict({
        ...     "observation": torch.randn(n, 4), "action": torch.rand(n, 2),
        ...     "next_action_valid": torch.ones(n, dtype=torch.bool),
        ...     "next": {"observation": torch.randn(n, 4), "action": torch.rand(n, 2), "reward": torch.randn(n, 1),
        ...              "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n]))
        ... # doctest: +ELLIPSIS
        tensor(...)
        >>> tuner.maybe_tune(online_step=8)["num_threads"], tuner.maybe_tune(online_step=16)  # one pick per request
        (1, None)
    """

    def __init__(self, learner, candidates: Sequence[int] | None = None, *, rounds: int = 5, calls: int = 2):
        if torch.device(learner.device).type != "cpu":
            raise ValueError(f"ThreadTuner times a CPU learner's update; this learner is on {learner.device}: "
                             "set the thread count yourself (torch.set_num_threads)")
        self.learner, self.rounds, self.calls = learner, rounds, calls
        self.candidates = _check_candidates(default_thread_candidates() if candidates is None else candidates)
        self.pending = True
        self.picks: list[dict] = []

    def request(self) -> None:
        """Pick again at the next :meth:`maybe_tune` that can sample."""
        self.pending = True

    def maybe_tune(self, online_step: int) -> dict | None:
        """Pick now if one is requested and the replay can sample; returns the pick (``None``: no pick)."""
        if not self.pending:
            return None
        start = time.perf_counter()  # the pick's whole cost: the replay's sample and the timing rounds
        workload = critic_update_workload(self.learner)
        if workload is None:
            return None
        with torch.random.fork_rng(devices=[]):
            result = fastest_num_threads(workload, self.candidates, rounds=self.rounds, calls=self.calls)
        self.pending = False
        pick = dict(online_step=int(online_step), num_threads=result["num_threads"],
                    ms={str(n): round(ms, 2) for n, ms in result["ms"].items()}, rounds=result["rounds"],
                    seconds=round(time.perf_counter() - start, 3))
        self.picks.append(pick)
        return pick
