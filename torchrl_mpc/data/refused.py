"""The blocked action is data: the safety shield's refusals as failure transitions for the learner.

When the :class:`~torchrl_mpc.modules.SafetyShield` (``record_refused=True``) takes a step from the policy, the
step itself is acted by the fallback and stored as the MPC's, like any MPC step. What the policy would have done
is lost to it, and so it steers into the same states again once it is handed back. Post-posed shielding
(Alshiekh et al., "Safe Reinforcement Learning via Shielding", AAAI 2018) gives the learner the blocked action
with a penalty instead; :func:`refused_transitions` builds those rows from what the shield wrote:

.. math::

    (s, a_\\text{refused}, r_\\text{fail}, s'_\\text{twin}, \\text{terminated} = 1)

one per step that started a fallback chunk (``shield_intervened``): ``s`` the step's observation,
``a_refused`` the policy's proposal (``shield_refused_action``), ``r_fail`` the drop penalty, and ``s'`` the
twin's predicted observation one step after the proposal (``shield_predicted_observation``), or ``s`` itself
with ``next_observation="same"``. Terminal, so the critic's target is the penalty alone: the row teaches
:math:`Q(s, a_\\text{refused}) \\to r_\\text{fail}`, a predicted drop counted as a drop. The rows are tagged as
the policy's (it proposed the action) and carry no next action (``next_action_valid`` false).

:class:`~torchrl_mpc.trainers.OnlineLearner` (``learn_from_refusals=True``) adds them to the online replay
beside the batch's own transitions.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> n = 4
    >>> batch = TensorDict({"observation": torch.randn(n, 3), "action": torch.zeros(n, 2),
    ...     "controller": torch.ones(n, dtype=torch.int64), "episode_id": torch.zeros(n, dtype=torch.int64),
    ...     "episode_return": torch.zeros(n), "next_action_valid": torch.ones(n, dtype=torch.bool),
    ...     "shield_intervened": torch.tensor([False, True, False, False]),
    ...     "shield_refused_action": torch.tensor([[0.0, 0.0], [0.5, -0.5], [0.0, 0.0], [0.0, 0.0]]),
    ...     "shield_predicted_observation": torch.randn(n, 3),
    ...     "next": {"observation": torch.randn(n, 3), "reward": torch.zeros(n, 1), "action": torch.zeros(n, 2),
    ...              "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
    ...              "truncated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])
    >>> rows = refused_transitions(batch, reward=-50.0)
    >>> rows.shape, rows["action"].tolist(), rows["next", "reward"].tolist(), rows["next", "terminated"].tolist()
    (torch.Size([1]), [[0.5, -0.5]], [[-50.0]], [[True]])
    >>> rows["controller"].tolist(), rows["next_action_valid"].tolist()
    ([0], [False])
"""
from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from torchrl_mpc.keys import (
    CONTROLLER_KEY,
    POLICY,
    PREDICTED_OBSERVATION_KEY,
    REFUSED_ACTION_KEY,
    SHIELD_CAUSE_KEY,
    SHIELD_CAUSES,
    SHIELD_INTERVENED_KEY,
    TRANSITION_KEYS,
)

__all__ = ["NEXT_OBSERVATIONS", "REFUSAL_CAUSES", "check_refusal_causes", "check_refusal_rows", "refused_transitions"]

NEXT_OBSERVATIONS = ("predicted", "same")  # what a refused transition's next observation is
REFUSAL_CAUSES = SHIELD_CAUSES[1:]  # the signals whose refusals can be stored (every SHIELD_CAUSES entry but "none")


def check_refusal_causes(causes) -> tuple[str, ...] | None:
    """``causes`` as a tuple of :data:`REFUSAL_CAUSES` names (``None``: every cause), or a ``ValueError`` naming
    what is wrong."""
    if causes is None:
        return None
    # a string is iterable too, but "risk" is a name, not a list of names
    names = tuple(causes) if isinstance(causes, Iterable) and not isinstance(causes, str) else ()
    if not names or any(c not in REFUSAL_CAUSES for c in names):
        raise ValueError(f"refusal causes must be a list of names from {REFUSAL_CAUSES} (at least one) or None "
                         f"(every cause), got {causes!r}")
    return names


def check_refusal_rows(next_observation: str, terminal: bool, *, prefix: str = "") -> None:
    """A ``ValueError`` naming what is wrong unless ``next_observation`` and ``terminal`` make valid refusal rows
    (``prefix`` names the arguments as the caller calls them, e.g. ``"refusal_"``)."""
    if next_observation not in NEXT_OBSERVATIONS:
        raise ValueError(f"{prefix}next_observation={next_observation!r} is not allowed: it must be one of "
                         f"{NEXT_OBSERVATIONS}")
    if not isinstance(terminal, bool):
        raise ValueError(f"{prefix}terminal={terminal!r} is not allowed: it must be True or False")
    if not terminal and next_observation != "predicted":
        raise ValueError(f"{prefix}terminal=False bootstraps from the refused action's next observation: it needs "
                         f"{prefix}next_observation='predicted', got {next_observation!r}")


def refused_transitions(batch: TensorDictBase, *, reward: float, next_observation: str = "predicted",
                        causes=None, terminal: bool = True, keys=TRANSITION_KEYS) -> TensorDictBase:
    """The shield's refusals in ``batch`` as failure transitions (flat, holding ``keys``; terminal by default).

    Args:
        batch: a labelled collector batch (the replay's ``keys`` present) from a shield with
            ``record_refused=True``: it holds ``shield_intervened``, ``shield_refused_action`` and
            ``shield_predicted_observation``.

    Keyword Args:
        reward: the failure's reward (:class:`~torchrl_mpc.trainers.OnlineLearner` gives a tenth of the hand
            tasks' drop penalty by default; the full penalty makes each refusal a drop to a risk critic).
        next_observation: ``"predicted"`` (the twin's observation one step after the refused action) or
            ``"same"`` (the step's own observation; a terminal row's is never read by a critic).
        causes: which of the shield's signals (:data:`REFUSAL_CAUSES`, read from ``shield_cause``) make a refusal
            a failure row; ``None`` (the default): every one. A relative warning (the risk critic's quantile rule
            warns on a fixed share of steps whatever the policy does) is no evidence of a drop, where the twin's
            look-ahead is: ``causes=("lookahead",)`` keeps the predicted drops alone.
        terminal: the rows end their episode (``True``, the default: the refused action's value is ``reward``), or
            not (``False``: its value is ``reward`` plus the discounted value of the next observation, a penalty on
            the refused action that leaves the value of where it leads to the real steps; needs
            ``next_observation="predicted"``, since bootstrapping from the step's own observation would count
            the state's value twice).
        keys: the keys of the rows (the replay's stored keys). Defaults to
            :data:`~torchrl_mpc.keys.TRANSITION_KEYS`.

    Returns:
        one row per step that started a fallback chunk by one of ``causes`` (zero rows when none did).
    """
    check_refusal_rows(next_observation, terminal)
    causes = check_refusal_causes(causes)
    present = set(batch.keys(include_nested=True))
    needed = (SHIELD_INTERVENED_KEY, REFUSED_ACTION_KEY, PREDICTED_OBSERVATION_KEY) + (() if causes is None else
                                                                                        (SHIELD_CAUSE_KEY,))
    missing = [k for k in needed if k not in present]
    if missing:
        raise KeyError(f"the batch lacks {missing}: collect behind a SafetyShield(record_refused=True) to learn "
                       "from its refusals")
    flat = batch.reshape(-1)
    refused = flat.get(SHIELD_INTERVENED_KEY).reshape(flat.shape[0], -1).any(-1)
    if causes is not None:
        cause = flat.get(SHIELD_CAUSE_KEY).reshape(flat.shape[0], -1)[:, 0]
        wanted = torch.tensor([SHIELD_CAUSES.index(c) for c in causes], device=cause.device)
        refused &= torch.isin(cause, wanted)
    rows = refused.nonzero().squeeze(-1)
    out = flat.select(*keys, strict=True)[rows].clone()
    m = rows.numel()
    out.set("action", flat.get(REFUSED_ACTION_KEY)[rows].to(out.get("action").dtype))
    observation = flat.get("observation")[rows] if next_observation == "same" else flat.get(PREDICTED_OBSERVATION_KEY)[rows]
    out.set(("next", "observation"), observation.to(out.get(("next", "observation")).dtype))
    nxt = out.get("next")
    nxt.set("reward", torch.full_like(nxt.get("reward"), float(reward)))
    for key, value in (("done", terminal), ("terminated", terminal), ("truncated", False)):
        if key in nxt.keys():
            nxt.set(key, torch.full_like(nxt.get(key), value))
    if ("next", "action") in out.keys(include_nested=True):
        nxt.set("action", torch.zeros_like(nxt.get("action")))
    if "next_action_valid" in out.keys():
        out.set("next_action_valid", torch.zeros_like(out.get("next_action_valid")))
    if CONTROLLER_KEY in out.keys():
        out.set(CONTROLLER_KEY, torch.full((m,), POLICY, dtype=out.get(CONTROLLER_KEY).dtype))
    return out
