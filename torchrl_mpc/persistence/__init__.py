"""Persistence that never unpickles, and the run's records on disk.

Checkpoints are generations of a :class:`CheckpointStore` (a manifest with sha256, one atomic pointer);
replay buffers are saved as tensors (:func:`save_buffer`); single learner files load with
``weights_only=True``; :class:`RunLock` keeps one process per run; :class:`MetricsTable` and
:class:`DropLog` are the run's CSV records (the learning curve, one row per drop).
"""
from torchrl_mpc.persistence.buffer_io import buffer_payload, load_buffer, restore_buffer, save_buffer
from torchrl_mpc.persistence.drop_log import DROP_FIELDS, DropLog
from torchrl_mpc.persistence.generations import CheckpointStore, DeferredPayload, Generation, InsufficientDiskSpace
from torchrl_mpc.persistence.learner_io import (
    LEARNER_FILE,
    apply_learner_state,
    atomic_torch_save,
    learner_state,
    load_learner_file,
    load_learner_state,
    save_learner_state,
)
from torchrl_mpc.persistence.metrics_table import MetricsTable
from torchrl_mpc.persistence.mpc_dataset import load_mpc_buffer, mpc_dataset_path
from torchrl_mpc.persistence.run_lock import RunLock, RunLockedError
from torchrl_mpc.persistence.safe_io import CheckpointError, NonFiniteError, check_finite, load_tensors, read_json, write_json

__all__ = [
    "CheckpointError",
    "CheckpointStore",
    "DROP_FIELDS",
    "DeferredPayload",
    "DropLog",
    "Generation",
    "InsufficientDiskSpace",
    "LEARNER_FILE",
    "MetricsTable",
    "NonFiniteError",
    "RunLock",
    "RunLockedError",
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
