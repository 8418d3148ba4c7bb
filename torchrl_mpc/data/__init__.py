"""Data for the learning pipeline: next-action postproc, return-weighted episode sampler, mixed replay, persistence."""
from torchrl_mpc.data.episode_sampler import ReturnWeightedEpisodeSampler
from torchrl_mpc.data.mixed_replay import OFFLINE, ONLINE, MixedReplayBuffer
from torchrl_mpc.data.next_action import AddNextAction, add_next_action
from torchrl_mpc.data.persistence import (
    atomic_torch_save,
    load_learner_state,
    load_replay_buffer,
    save_learner_state,
    save_replay_buffer,
)

__all__ = [
    "AddNextAction",
    "MixedReplayBuffer",
    "OFFLINE",
    "ONLINE",
    "ReturnWeightedEpisodeSampler",
    "add_next_action",
    "atomic_torch_save",
    "load_learner_state",
    "load_replay_buffer",
    "save_learner_state",
    "save_replay_buffer",
]
