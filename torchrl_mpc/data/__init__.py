"""Data for the learning pipeline: next-action postproc, return-weighted episode sampler, mixed replay, persistence.

Persistence never unpickles: checkpoints are generations of a :class:`CheckpointStore` (manifest with
sha256, one atomic pointer), replay buffers are saved as tensors (:func:`save_buffer`), and single
learner files load with ``weights_only=True``.
"""
from torchrl_mpc.data.buffer_io import buffer_payload, load_buffer, restore_buffer, save_buffer
from torchrl_mpc.data.drop_log import DROP_FIELDS, DropLog
from torchrl_mpc.data.metrics_table import MetricsTable
from torchrl_mpc.data.episode_sampler import ReturnWeightedEpisodeSampler
from torchrl_mpc.data.generations import CheckpointStore, Generation, InsufficientDiskSpace
from torchrl_mpc.data.mixed_replay import OFFLINE, ONLINE, MixedReplayBuffer
from torchrl_mpc.data.mpc_dataset import load_mpc_buffer, mpc_dataset_path
from torchrl_mpc.data.next_action import AddNextAction, add_next_action
from torchrl_mpc.data.persistence import (
    LEARNER_FILE,
    apply_learner_state,
    atomic_torch_save,
    learner_state,
    load_learner_file,
    load_learner_state,
    save_learner_state,
)
from torchrl_mpc.data.run_lock import RunLock, RunLockedError
from torchrl_mpc.data.safe_io import CheckpointError, NonFiniteError, check_finite, load_tensors, read_json, write_json

__all__ = [
    "AddNextAction",
    "CheckpointError",
    "CheckpointStore",
    "DROP_FIELDS",
    "DropLog",
    "Generation",
    "InsufficientDiskSpace",
    "LEARNER_FILE",
    "MetricsTable",
    "MixedReplayBuffer",
    "NonFiniteError",
    "OFFLINE",
    "ONLINE",
    "ReturnWeightedEpisodeSampler",
    "RunLock",
    "RunLockedError",
    "add_next_action",
    "apply_learner_state",
    "atomic_torch_save",
    "buffer_payload",
    "check_finite",
    "learner_state",
    "load_buffer",
    "load_learner_file",
    "load_learner_state",
    "load_mpc_buffer",
    "load_tensors",
    "mpc_dataset_path",
    "read_json",
    "restore_buffer",
    "save_buffer",
    "save_learner_state",
    "write_json",
]
