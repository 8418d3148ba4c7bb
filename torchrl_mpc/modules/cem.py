"""The cross-entropy method over a bounded parameter box (the MPC's optimiser), anytime under a deadline.

Each iteration samples ``num_samples`` Gaussian candidates around the mean (the current mean itself
is always candidate 0, so a good warm start is never lost to sampling noise), keeps the
``num_elites`` cheapest, and moves mean and std towards the elites' statistics with smoothing
``alpha``; the std never falls below ``std_min`` (a fraction of the box), so the planner keeps
exploring when the dynamics change. Candidates whose cost is not finite never become elites.

Given a ``deadline`` (a time on ``clock``), :meth:`CEM.optimize` is anytime: it evaluates each
iteration's candidates in sub-batches of ``sub_batch`` and starts the next sub-batch only if, by an
exponential average of the sub-batches before it, it would end by the deadline; then it returns the
best candidate so far. A cut iteration still updates mean and std from what it evaluated, keeping the
elite fraction (``ceil(num_elites * evaluated / num_samples)`` elites). The first sub-batch of the first
iteration always runs (it holds the warm start), so there is always a scored plan; with ``sub_batch``
left at ``None`` a sub-batch is a whole iteration, i.e. at least one full iteration always runs.
Without a deadline the iterations run exactly as without this feature (same draws, same results).
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np

__all__ = ["CEM"]


class CEM:
    """Cross-entropy method with smoothed updates, a std floor, warm starts and an optional deadline.

    Args:
        low, high: bounds of the parameter box (D,).

    Keyword Args:
        num_samples: candidates per iteration (including the current mean).
        num_elites: candidates kept per iteration; ``1 <= num_elites <= num_samples``.
        iterations: iterations per :meth:`optimize` call (the most it runs; fewer when a deadline cuts it).
        alpha: smoothing; ``new = alpha * old + (1 - alpha) * elite statistic``.
        std_init, std_min: initial and minimum std, as fractions of ``high - low``.
        sub_batch: at most this many candidates per ``cost_fn`` call when :meth:`optimize` has a deadline
            (the granularity at which it can stop); ``None``: a whole iteration per call. Unused without a
            deadline.
        cost_smoothing: weight of the newest sub-batch's duration in the running estimate of the next one's
            (an exponential average, kept across calls); in ``(0, 1]``.
        seed: seeds the sampling.

    After each :meth:`optimize` call, :attr:`last_iterations` and :attr:`last_samples` say how many
    iterations it ran (a cut one counts) and how many candidates it evaluated.

    Examples:
        >>> cem = CEM(np.full(2, -1.0), np.full(2, 1.0), num_samples=32, num_elites=4, iterations=5, seed=0)
        >>> best, cost, std = cem.optimize(lambda x: ((x - 0.5) ** 2).sum(axis=1), np.zeros(2))
        >>> bool(np.allclose(best, 0.5, atol=0.1)), cem.last_iterations, cem.last_samples
        (True, 5, 160)
        >>> import time
        >>> cem = CEM(np.full(2, -1.0), np.full(2, 1.0), num_samples=32, iterations=5, sub_batch=8, seed=0)
        >>> _ = cem.optimize(lambda x: ((x - 0.5) ** 2).sum(axis=1), np.zeros(2), deadline=time.monotonic())
        >>> cem.last_iterations, cem.last_samples  # past its deadline: only the first sub-batch runs
        (1, 8)
    """

    def __init__(
        self,
        low: np.ndarray,
        high: np.ndarray,
        *,
        num_samples: int = 32,
        num_elites: int = 4,
        iterations: int = 2,
        alpha: float = 0.1,
        std_init: float = 0.15,
        std_min: float = 0.03,
        sub_batch: int | None = None,
        cost_smoothing: float = 0.3,
        seed: int | None = None,
    ):
        self.low, self.high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        if self.low.shape != self.high.shape or not np.all(self.low < self.high):
            raise ValueError("CEM bounds need low < high element-wise, with equal shapes")
        if num_samples < 2:
            raise ValueError(f"num_samples must be >= 2, got {num_samples}")
        if not 1 <= num_elites <= num_samples:
            raise ValueError(f"num_elites must be in [1, num_samples={num_samples}], got {num_elites}")
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not 0 <= alpha < 1:
            raise ValueError(f"alpha must be in [0, 1), got {alpha}")
        if not 0 < std_min <= std_init:
            raise ValueError(f"need 0 < std_min <= std_init, got std_min={std_min}, std_init={std_init}")
        if sub_batch is not None and not (isinstance(sub_batch, int) and sub_batch >= 1):
            raise ValueError(f"sub_batch must be None (a whole iteration) or an int >= 1, got {sub_batch!r}")
        if not 0 < cost_smoothing <= 1:
            raise ValueError(f"cost_smoothing must be in (0, 1], got {cost_smoothing!r}")
        self.num_samples, self.num_elites, self.iterations, self.alpha = num_samples, num_elites, iterations, alpha
        self.sub_batch = num_samples if sub_batch is None else min(sub_batch, num_samples)
        self.cost_smoothing = cost_smoothing
        span = self.high - self.low
        self.std_init, self.std_min = std_init * span, std_min * span
        self.rng = np.random.default_rng(seed)
        self.batch_s: float | None = None  # running estimate of one sub-batch's evaluation time (s)
        self.last_iterations, self.last_samples = 0, 0

    def sample(self, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
        noise = self.rng.standard_normal((self.num_samples - 1, mean.shape[0])) * std
        return np.clip(np.concatenate([mean[None], mean + noise]), self.low, self.high)

    def optimize(
        self,
        cost_fn: Callable[[np.ndarray], np.ndarray],
        mean: np.ndarray,
        std: np.ndarray | None = None,
        *,
        deadline: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """Run the iterations from ``mean`` (and ``std``, default ``std_init``), until ``deadline`` if given.

        ``cost_fn`` maps candidates (N, D) to costs (N,); non-finite costs mark rejected candidates.
        ``deadline`` is a time on ``clock`` (default ``time.monotonic``, seconds) by which to return.

        Returns:
            the best candidate seen, its cost (``inf`` if every candidate was rejected) and the
            updated std (to warm-start the next call; the caller keeps it, so one CEM can serve
            several independent planning problems, e.g. the envs of a batch).
        """
        mean = np.clip(np.asarray(mean, dtype=float), self.low, self.high)
        std = self.std_init.copy() if std is None else np.asarray(std, dtype=float)
        best, best_cost = mean, np.inf
        self.last_iterations, self.last_samples = 0, 0
        for _ in range(self.iterations):
            candidates = self.sample(mean, std)
            if deadline is None:
                costs = np.asarray(cost_fn(candidates), dtype=float)
            else:
                costs = self._evaluate_until(cost_fn, candidates, deadline, clock)
                if costs is None:  # the deadline left no room for another sub-batch
                    break
            self.last_iterations += 1
            self.last_samples += len(costs)
            candidates = candidates[: len(costs)]
            finite = np.isfinite(costs)
            if finite.any():
                elites = min(math.ceil(self.num_elites * len(costs) / self.num_samples), int(finite.sum()))
                order = np.argsort(np.where(finite, costs, np.inf))[:elites]
                if costs[order[0]] < best_cost:
                    best, best_cost = candidates[order[0]], float(costs[order[0]])
                elites = candidates[order]
                mean = self.alpha * mean + (1 - self.alpha) * elites.mean(axis=0)
                elite_std = elites.std(axis=0) if len(elites) > 1 else std
                std = np.maximum(self.alpha * std + (1 - self.alpha) * elite_std, self.std_min)
            if len(costs) < self.num_samples:  # cut by the deadline
                break
        return best, best_cost, std

    def _evaluate_until(self, cost_fn, candidates: np.ndarray, deadline: float, clock) -> np.ndarray | None:
        """The costs of the leading candidates that fit before ``deadline`` (``None``: not one sub-batch)."""
        costs = []
        for start in range(0, len(candidates), self.sub_batch):
            first = start == 0 and self.last_iterations == 0  # always run: the warm start is in it
            now = clock()
            if not first and (self.batch_s is None or now + self.batch_s > deadline):
                break
            batch = candidates[start:start + self.sub_batch]
            costs.append(np.asarray(cost_fn(batch), dtype=float))
            took = clock() - now
            if self.batch_s is None:
                self.batch_s = took
            elif len(batch) == self.sub_batch:  # a short last sub-batch would bias the estimate low
                self.batch_s = self.cost_smoothing * took + (1 - self.cost_smoothing) * self.batch_s
        return np.concatenate(costs) if costs else None
