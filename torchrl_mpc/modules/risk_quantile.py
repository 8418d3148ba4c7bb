"""A risk threshold that adapts to the plant at hand: a quantile of the risk critic's own recent values.

A fixed probability threshold on the risk critic does not carry over from one set of plant seeds to another: the
critic's level of risk differs by several times between them while its ranking of states holds better
(``experiments/safety_learning``). :class:`RunningQuantile` keeps the last ``window`` risk values the shield has
scored and warns on a value above their ``quantile``: on a stationary stream it warns on about ``1 - quantile``
of the steps, whatever the critic's scale, which bounds the share of steps the risk warning hands to the fallback.

The threshold is causal: a step is judged against the values scored before it, then joins them. Until
``min_values`` have been seen it warns on nothing (no basis for a quantile yet).

Examples:
    >>> import torch
    >>> rq = RunningQuantile(0.9, window=100, min_values=10)
    >>> rq.warn(torch.full((5,), 0.5)).tolist()  # too few values seen: no warning
    [False, False, False, False, False]
    >>> _ = rq.warn(torch.linspace(0.0, 0.1, 100))  # the stream's recent values
    >>> rq.warn(torch.tensor([0.05, 0.2])).tolist()  # judged against them: only the outlier warns
    [False, True]
"""
from __future__ import annotations

import torch

__all__ = ["RunningQuantile"]


class RunningQuantile:
    """Warns where a value is above the ``quantile`` of the last ``window`` values it has seen.

    Args:
        quantile (float): in ``(0, 1)``; about ``1 - quantile`` of a stationary stream's values warn.

    Keyword Args:
        window (int): how many recent values the quantile is taken over (``>= 1``). Defaults to ``2000``
            (200 s of control at 10 Hz).
        min_values (int): values to see before any warning, in ``[1, window]``. Defaults to ``window``.
    """

    def __init__(self, quantile: float, *, window: int = 2000, min_values: int | None = None):
        if isinstance(quantile, bool) or not isinstance(quantile, (int, float)) or not 0.0 < quantile < 1.0:
            raise ValueError(f"quantile must lie in (0, 1), got {quantile!r}")
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ValueError(f"window must be an int >= 1, got {window!r}")
        min_values = window if min_values is None else min_values
        if isinstance(min_values, bool) or not isinstance(min_values, int) or not 1 <= min_values <= window:
            raise ValueError(f"min_values must be an int in [1, window={window}], got {min_values!r}")
        self.quantile, self.window, self.min_values = float(quantile), window, min_values
        self._values = torch.empty(window)
        self._next, self._seen = 0, 0  # ring-buffer position; values seen (capped at window)

    @property
    def threshold(self) -> float | None:
        """The current threshold (``None`` before ``min_values`` values were seen)."""
        if self._seen < self.min_values:
            return None
        return float(torch.quantile(self._values[: self._seen], self.quantile))

    def warn(self, values: torch.Tensor) -> torch.Tensor:
        """Whether each of ``values`` (e.g. one risk per env, flattened) is above the threshold of the values seen
        before them; then add them to the window. Returns a 1-D bool tensor, one entry per value. A value that is
        not finite (a broken critic) does not join the window, which it would spoil (a NaN does not warn)."""
        values = torch.as_tensor(values, dtype=torch.float32).detach().reshape(-1).cpu()
        threshold = self.threshold
        warns = values > threshold if threshold is not None else torch.zeros(values.shape, dtype=torch.bool)
        self.add(values)
        return warns

    def add(self, values: torch.Tensor) -> None:
        """Add ``values`` to the window without judging them (:meth:`warn` judges, then adds); values that are not
        finite are left out."""
        values = torch.as_tensor(values, dtype=torch.float32).detach().reshape(-1).cpu()
        for value in values[torch.isfinite(values)][-self.window:]:  # a batch longer than the window: its last
            self._values[self._next] = value
            self._next = (self._next + 1) % self.window
            self._seen = min(self._seen + 1, self.window)

    def state_dict(self) -> dict:
        """The window's values in their order of arrival (oldest first), for a checkpoint."""
        if self._seen < self.window:
            return dict(values=self._values[: self._seen].clone())
        return dict(values=torch.cat([self._values[self._next:], self._values[: self._next]]))

    def load_state_dict(self, state: dict) -> None:
        values = torch.as_tensor(state["values"], dtype=torch.float32).reshape(-1)[-self.window:]
        self._values.zero_()
        self._values[: len(values)] = values
        self._seen, self._next = len(values), len(values) % self.window
