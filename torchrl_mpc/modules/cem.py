"""The cross-entropy method over a bounded parameter box (the MPC's optimiser).

Each iteration samples ``num_samples`` Gaussian candidates around the mean (the current mean itself
is always candidate 0, so a good warm start is never lost to sampling noise), keeps the
``num_elites`` cheapest, and moves mean and std towards the elites' statistics with smoothing
``alpha``; the std never falls below ``std_min`` (a fraction of the box), so the planner keeps
exploring when the dynamics change. Candidates whose cost is not finite never become elites.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["CEM"]


class CEM:
    """Cross-entropy method with smoothed updates, a std floor and warm starts.

    Args:
        low, high: bounds of the parameter box (D,).

    Keyword Args:
        num_samples: candidates per iteration (including the current mean).
        num_elites: candidates kept per iteration; ``1 <= num_elites <= num_samples``.
        iterations: iterations per :meth:`optimize` call.
        alpha: smoothing; ``new = alpha * old + (1 - alpha) * elite statistic``.
        std_init, std_min: initial and minimum std, as fractions of ``high - low``.
        seed: seeds the sampling.

    Examples:
        >>> cem = CEM(np.full(2, -1.0), np.full(2, 1.0), num_samples=32, num_elites=4, iterations=5, seed=0)
        >>> best, cost, std = cem.optimize(lambda x: ((x - 0.5) ** 2).sum(axis=1), np.zeros(2))
        >>> bool(np.allclose(best, 0.5, atol=0.1))
        True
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
        self.num_samples, self.num_elites, self.iterations, self.alpha = num_samples, num_elites, iterations, alpha
        span = self.high - self.low
        self.std_init, self.std_min = std_init * span, std_min * span
        self.rng = np.random.default_rng(seed)

    def sample(self, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
        noise = self.rng.standard_normal((self.num_samples - 1, mean.shape[0])) * std
        return np.clip(np.concatenate([mean[None], mean + noise]), self.low, self.high)

    def optimize(
        self, cost_fn: Callable[[np.ndarray], np.ndarray], mean: np.ndarray, std: np.ndarray | None = None
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """Run the iterations from ``mean`` (and ``std``, default ``std_init``).

        ``cost_fn`` maps candidates (N, D) to costs (N,); non-finite costs mark rejected candidates.

        Returns:
            the best candidate seen, its cost (``inf`` if every candidate was rejected) and the
            updated std (to warm-start the next call; the caller keeps it, so one CEM can serve
            several independent planning problems, e.g. the envs of a batch).
        """
        mean = np.clip(np.asarray(mean, dtype=float), self.low, self.high)
        std = self.std_init.copy() if std is None else np.asarray(std, dtype=float)
        best, best_cost = mean, np.inf
        for _ in range(self.iterations):
            candidates = self.sample(mean, std)
            costs = np.asarray(cost_fn(candidates), dtype=float)
            finite = np.isfinite(costs)
            if not finite.any():
                continue
            order = np.argsort(np.where(finite, costs, np.inf))[: min(self.num_elites, int(finite.sum()))]
            if costs[order[0]] < best_cost:
                best, best_cost = candidates[order[0]], float(costs[order[0]])
            elites = candidates[order]
            mean = self.alpha * mean + (1 - self.alpha) * elites.mean(axis=0)
            elite_std = elites.std(axis=0) if len(elites) > 1 else std
            std = np.maximum(self.alpha * std + (1 - self.alpha) * elite_std, self.std_min)
        return best, best_cost, std
