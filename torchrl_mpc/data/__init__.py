"""Replay for the learning pipeline: the mixed offline/online buffer, the return-weighted episode sampler,
the next-action transform that Soft-SARSA's targets need, and the safety shield's refusals as failure rows.

Saving and loading buffers and checkpoints is :mod:`torchrl_mpc.persistence`.
"""
from torchrl_mpc.data.episode_sampler import ReturnWeightedEpisodeSampler
from torchrl_mpc.data.mixed_replay import OFFLINE, ONLINE, MixedReplayBuffer
from torchrl_mpc.data.next_action import AddNextAction, add_next_action
from torchrl_mpc.data.refused import REFUSAL_CAUSES, check_refusal_causes, check_refusal_rows, refused_transitions

__all__ = ["AddNextAction", "MixedReplayBuffer", "OFFLINE", "ONLINE", "REFUSAL_CAUSES", "ReturnWeightedEpisodeSampler",
           "add_next_action", "check_refusal_causes", "check_refusal_rows", "refused_transitions"]
