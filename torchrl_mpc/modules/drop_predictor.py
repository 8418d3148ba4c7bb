"""A drop predictor learned from the plant: how likely the object leaves the hand within the next second.

The safety shield's look-ahead asks the nominal twin, which knows nothing of the reality gap: on the plant it
warns when the object is already lost. :class:`DropPredictor` is the other kind of warning, fitted on the
plant's own rollouts (a rig's logged episodes): a small MLP reads what the rig measures (the measured state,
less its clock) and the action about to be sent, and scores the chance that a drop follows within
``horizon`` control steps. It warns above a threshold set on held-out episodes for a chosen false-alarm
rate on steps far from any drop, so how often it fires is fixed before it is ever used.

:meth:`DropPredictor.fit` trains one from arrays of steps; ``examples/rotation/fit_drop_predictor.py``
collects the rollouts on calibration plant seeds (never the evaluation's) and saves it; the shield takes it
as ``SafetyShield(..., drop_predictor=...)``.
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from torchrl_mpc.envs.measured_state import MEASURED_STATE_DIM

__all__ = ["DropPredictor", "steps_to_drop"]

_ACTION_DIM = 16
#: Features: the measured state without its clock (a rig's time since reset says nothing of the grasp), and the action.
FEATURE_DIM = MEASURED_STATE_DIM - 1 + _ACTION_DIM
#: Steps further than this from a drop count as safe when the false-alarm rate is set.
_SAFE_STEPS = 30
#: Steps to a drop in an episode that does not drop.
_NEVER = int(np.iinfo(np.int32).max)


def steps_to_drop(episode: np.ndarray, dropped_at: dict[int, int], step: np.ndarray) -> np.ndarray:
    """Per row, the control steps until its episode's drop (``dropped_at[episode] - step``); a large
    number (``2**31 - 1``) in episodes that did not drop.

    Examples:
        >>> steps_to_drop(np.array([0, 0, 1]), {0: 1}, np.array([0, 1, 0])).tolist()
        [1, 0, 2147483647]
    """
    return np.array([dropped_at[e] - s if e in dropped_at else _NEVER for e, s in zip(episode.tolist(), step.tolist())],
                    dtype=np.int64)


class DropPredictor(nn.Module):
    """Scores the chance that the plant drops the object within ``horizon`` steps of sending ``action``.

    Args:
        horizon: the control steps a warning looks ahead (a step is a drop-step when a drop follows within it).
        num_cells: hidden layer widths of the MLP.

    The input is normalised by the training set's mean and spread (buffers, saved with the weights);
    :attr:`threshold` is the logit above which :meth:`warns` is true (``inf`` until fitted).

    Examples:
        >>> rng = np.random.default_rng(0)
        >>> measured = rng.normal(size=(4000, 62)).astype(np.float32)
        >>> actions = rng.uniform(-1, 1, size=(4000, 16)).astype(np.float32)
        >>> episode, step = np.repeat(np.arange(40), 100), np.tile(np.arange(100), 40)
        >>> to_drop = steps_to_drop(episode, {e: 99 for e in range(0, 40, 2)}, step)
        >>> predictor, report = DropPredictor.fit(measured, actions, to_drop, episode, horizon=10, iterations=50)
        >>> bool(predictor.warns(torch.as_tensor(measured[:3]), torch.as_tensor(actions[:3])).shape == (3,))
        True
    """

    def __init__(self, horizon: int = 10, num_cells: Sequence[int] = (128, 128)):
        super().__init__()
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive number of control steps, got {horizon!r}")
        self.horizon, self.num_cells = horizon, tuple(int(c) for c in num_cells)
        layers, width = [], FEATURE_DIM
        for cells in self.num_cells:
            layers += [nn.Linear(width, cells), nn.ReLU()]
            width = cells
        self.net = nn.Sequential(*layers, nn.Linear(width, 1))
        self.register_buffer("mean", torch.zeros(FEATURE_DIM))
        self.register_buffer("scale", torch.ones(FEATURE_DIM))
        self.register_buffer("threshold", torch.tensor(math.inf))

    @staticmethod
    def features(measured: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(..., FEATURE_DIM)``: the measured state less its clock, then the action."""
        if measured.shape[-1] != MEASURED_STATE_DIM or action.shape[-1] != _ACTION_DIM:
            raise ValueError(f"DropPredictor reads a {MEASURED_STATE_DIM}-entry measured state and a {_ACTION_DIM}-joint "
                             f"action, got {measured.shape[-1]} and {action.shape[-1]}")
        return torch.cat([measured[..., 1:], action], dim=-1).float()

    def forward(self, measured: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The drop logit, ``(...)``."""
        return self._logits(self.features(measured, action))

    def _logits(self, features: torch.Tensor) -> torch.Tensor:
        return self.net((features - self.mean) / self.scale).squeeze(-1)

    @torch.no_grad()
    def warns(self, measured: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Whether a drop is predicted within :attr:`horizon` steps (``(...)`` bool)."""
        return self(measured, action) > self.threshold

    # -- fitting ------------------------------------------------------------------------------
    @classmethod
    def fit(cls, measured: np.ndarray, actions: np.ndarray, to_drop: np.ndarray, episode: np.ndarray, *,
            horizon: int = 10, false_alarm_rate: float = 0.005, held_out: float = 0.25, iterations: int = 4000,
            batch_size: int = 512, lr: float = 1e-3, num_cells: Sequence[int] = (128, 128),
            seed: int = 0) -> tuple[DropPredictor, dict]:
        """Fit on rows of steps: ``measured`` ``(N, 62)``, ``actions`` ``(N, 16)``, ``to_drop`` (steps until the
        episode's drop, :func:`steps_to_drop`) and ``episode`` (ids: the held-out split is by episode).

        The loss is class-weighted binary cross-entropy (drop-steps are rare). The warning threshold is the
        ``1 - false_alarm_rate`` quantile of the scores on held-out steps more than 30 steps from any drop.
        Returns the predictor and a report on the held-out episodes: the ROC AUC, the false-alarm rate met,
        the share of drops warned of at least 1, 5 and 10 steps ahead, and the counts.
        """
        n = len(measured)
        if not (len(actions) == len(to_drop) == len(episode) == n):
            raise ValueError(f"measured, actions, to_drop and episode need one row per step, got lengths "
                             f"{n}, {len(actions)}, {len(to_drop)}, {len(episode)}")
        if not 0.0 < false_alarm_rate < 1.0 or not 0.0 < held_out < 1.0:
            raise ValueError(f"false_alarm_rate and held_out must lie in (0, 1), got {false_alarm_rate}, {held_out}")
        label = to_drop <= horizon
        episodes = np.unique(episode)
        dropped = np.unique(episode[to_drop < _NEVER])
        if len(dropped) < 4 or label.all():
            raise ValueError(f"fitting a drop predictor needs at least 4 episodes that drop and steps that do not; "
                             f"got {len(dropped)} dropping episodes of {len(episodes)}: collect more rollouts")
        rng = np.random.default_rng(seed)
        # Hold out a share of the dropping episodes and of the others, so both splits see drops.
        test = np.concatenate([rng.choice(ids, max(1, int(round(held_out * len(ids)))), replace=False)
                               for ids in (dropped, np.setdiff1d(episodes, dropped)) if len(ids)])
        is_test = np.isin(episode, test)
        train = np.nonzero(~is_test)[0]
        if not label[train].any():
            raise ValueError("the training split holds no drop-step: collect more dropping episodes")

        torch.manual_seed(seed)
        predictor = cls(horizon, num_cells)
        x = predictor.features(torch.as_tensor(measured), torch.as_tensor(actions))
        predictor.mean.copy_(x[train].mean(0))
        predictor.scale.copy_(x[train].std(0).clamp_min(1e-6))
        y = torch.as_tensor(label, dtype=torch.float32)
        pos_weight = torch.tensor(float((~label[train]).sum()) / float(label[train].sum()))
        optim = torch.optim.Adam(predictor.net.parameters(), lr=lr, weight_decay=1e-4)
        for _ in range(iterations):
            rows = torch.as_tensor(rng.choice(train, batch_size))
            loss = nn.functional.binary_cross_entropy_with_logits(predictor._logits(x[rows]), y[rows],
                                                                  pos_weight=pos_weight)
            optim.zero_grad()
            loss.backward()
            optim.step()

        with torch.no_grad():
            score = predictor._logits(x).numpy()
        safe = is_test & (to_drop > _SAFE_STEPS)
        predictor.threshold.fill_(float(np.quantile(score[safe], 1.0 - false_alarm_rate)))
        return predictor, predictor._report(score, label, to_drop, episode, is_test, safe)

    def _report(self, score, label, to_drop, episode, is_test, safe) -> dict:
        thr = float(self.threshold)
        warned = score > thr
        leads = []  # per held-out drop: how many steps ahead its first warning within twice the horizon came
        for e in np.unique(episode[is_test & (to_drop < _NEVER)]):
            rows = (episode == e) & (to_drop <= 2 * self.horizon) & warned
            leads.append(int(to_drop[rows].max()) if rows.any() else -1)
        leads = np.array(leads)
        return dict(
            horizon=self.horizon,
            threshold=thr,
            roc_auc=_roc_auc(label[is_test], score[is_test]),
            false_alarm_rate=float(warned[safe].mean()),
            held_out_steps=int(is_test.sum()),
            held_out_drops=len(leads),
            warned_ahead={k: float((leads >= k).mean()) if len(leads) else math.nan for k in (1, 5, 10)},
            first_warning_steps_ahead=sorted(leads.tolist()),
        )

    # -- files --------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> None:
        """Write the predictor (settings and weights) crash-safely."""
        from torchrl_mpc.persistence.learner_io import atomic_torch_save

        atomic_torch_save(dict(horizon=self.horizon, num_cells=self.num_cells, state_dict=self.state_dict()), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DropPredictor:
        """A predictor written by :meth:`save`; every error names ``path``, and nothing is unpickled."""
        from torchrl_mpc.persistence.safe_io import check_finite, load_tensors

        if not os.path.exists(path):
            raise FileNotFoundError(f"no drop predictor at {path}: fit one with examples/rotation/fit_drop_predictor.py")
        blob = load_tensors(path, what="DropPredictor file")  # CheckpointError naming the file, never a pickle run
        if not isinstance(blob, dict) or not isinstance(blob.get("state_dict"), dict):
            raise ValueError(f"{path} is not a DropPredictor file (DropPredictor.save writes one)")
        # The weights must be finite; the threshold may be +-inf (inf: never warns, as before fitting).
        weights = {k: v for k, v in blob["state_dict"].items() if k != "threshold"}
        check_finite(weights, where=str(path))
        try:
            predictor = cls(int(blob["horizon"]), blob["num_cells"])
            predictor.load_state_dict(blob["state_dict"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{path} is not a DropPredictor file this version can read ({err}); fit it again with "
                             "examples/rotation/fit_drop_predictor.py") from err
        return predictor.eval()


def _roc_auc(label: np.ndarray, score: np.ndarray) -> float:
    """The area under the ROC curve (the rank statistic; ties get their mean rank)."""
    pos = label.astype(bool)
    if pos.all() or not pos.any():
        return math.nan
    order = np.argsort(score, kind="mergesort")
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    # mean ranks over ties
    _, inverse, counts = np.unique(score, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    ranks = (sums / counts)[inverse]
    n1, n0 = pos.sum(), (~pos).sum()
    return float((ranks[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
