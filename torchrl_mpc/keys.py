"""The names every floor of the package shares: who acted on a step, and what a stored transition holds.

This module sits on the bottom floor with :mod:`torchrl_mpc.envs`: the replay, the modules (the safety
shield tags the steps it hands to the MPC), the collectors and the trainers all import their tags from
here, so no lower layer has to import a higher one to learn a key.

Examples:
    >>> from torchrl_mpc.keys import CONTROLLER_KEY, MPC, POLICY, controller_label
    >>> CONTROLLER_KEY, POLICY, MPC, controller_label(MPC), controller_label(MPC, held=True)
    ('controller', 0, 1, 'mpc', 'hold')
"""
from __future__ import annotations

__all__ = ["CONTROLLER_KEY", "MPC", "POLICY", "PREDICTED_OBSERVATION_KEY", "REFUSED_ACTION_KEY", "RISK_KEY",
           "SHIELD_CAUSES", "SHIELD_CAUSE_KEY", "SHIELD_INTERVENED_KEY", "TRANSITION_KEYS", "WEIGHTS_VERSION_KEY",
           "controller_label"]

CONTROLLER_KEY = "controller"  # on every transition: who acted
POLICY = 0  # the learned policy
MPC = 1  # the scaffold controller (the MPC, or a fallback acting on its behalf)
WEIGHTS_VERSION_KEY = "weights_version"  # per step: the version of the learned weights the step acted with

# What the safety shield writes beside the action, per step, for the learner to read.
SHIELD_INTERVENED_KEY = "shield_intervened"  # a drop was predicted: this step started a fallback chunk
SHIELD_CAUSE_KEY = "shield_cause"  # which signal started it: an index into SHIELD_CAUSES (0 where none did)
SHIELD_CAUSES = ("none", "predictor", "risk", "lookahead")  # in the order the shield checks them
REFUSED_ACTION_KEY = "shield_refused_action"  # the policy's action the shield did not send (zeros elsewhere)
PREDICTED_OBSERVATION_KEY = "shield_predicted_observation"  # the twin's observation one step after that action
RISK_KEY = "shield_risk"  # the risk critic's drop probability for the policy's proposed action

# The keys every stored transition has, in the offline (MPC) and the online replay alike: a merged
# minibatch keeps only the keys both sources hold, so both store exactly these.
TRANSITION_KEYS = (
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
)


def controller_label(controller: int, held: bool = False) -> str:
    """Who was in charge of a step: ``"policy"`` (``controller`` :data:`POLICY`), ``"mpc"`` (:data:`MPC`), or
    ``"hold"`` where the safety shield held the last command on the MPC's behalf (``shield_hold``)."""
    return "policy" if controller != MPC else "hold" if held else "mpc"
