"""Where a run keeps its fixed MPC dataset, and loading it: ``<run_dir>/mpc_data/dataset``.

``examples/rotation/collect_mpc_data.py`` writes the MPC demonstrations there with
:func:`~torchrl_mpc.persistence.save_buffer`; pretraining, the online stage and the analysis scripts read them
back with :func:`load_mpc_buffer`, which also gives the dataset's identity (its manifest's sha256) so a
checkpoint can tell which dataset it was trained on.
"""
from __future__ import annotations

import os
from pathlib import Path

from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_mpc.persistence.buffer_io import load_buffer
from torchrl_mpc.persistence.generations import CheckpointStore
from torchrl_mpc.persistence.safe_io import CheckpointError

__all__ = ["load_mpc_buffer", "mpc_dataset_path"]


def mpc_dataset_path(run_dir: str | os.PathLike) -> Path:
    """``<run_dir>/mpc_data/dataset`` (a checkpoint store), or a clear error saying how to make it."""
    path = Path(run_dir) / "mpc_data" / "dataset"
    if CheckpointStore(path).exists():
        return path
    if (path.parent / "buffer").exists():
        raise CheckpointError(
            f"{path.parent / 'buffer'} is an MPC dataset in TorchRL's dump format, written by an older torchrl_mpc; "
            "it holds a pickle that would run code when loaded, so it is not read. Collect the dataset again "
            f"(examples/rotation/collect_mpc_data.py run_dir={run_dir})"
        )
    raise FileNotFoundError(
        f"no MPC dataset at {path}: run examples/rotation/collect_mpc_data.py run_dir={run_dir} first "
        "(or turn offline replay R and pretraining P off)"
    )


def load_mpc_buffer(run_dir: str | os.PathLike, capacity: int = 100_000) -> tuple[ReplayBuffer, str]:
    """The fixed offline buffer of ``run_dir`` and its identity (the manifest's sha256).

    A plain ``ReplayBuffer``: a ``TensorDictReplayBuffer`` would store an extra ``"index"`` key, and the
    offline and online buffers must hold identical keys.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mpc.persistence import save_buffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(100))
        >>> _ = rb.extend(TensorDict({"observation": torch.zeros(4, 60)}, [4]))
        >>> with tempfile.TemporaryDirectory() as run_dir:
        ...     _ = save_buffer(rb, Path(run_dir) / "mpc_data" / "dataset")
        ...     buffer, dataset_id = load_mpc_buffer(run_dir)
        >>> len(buffer), len(dataset_id)
        (4, 64)
        >>> try:
        ...     load_mpc_buffer("no/such/run")
        ... except FileNotFoundError as error:
        ...     print(str(error).split(":")[0])
        no MPC dataset at no/such/run/mpc_data/dataset
    """
    buffer = ReplayBuffer(storage=LazyTensorStorage(capacity))
    meta = load_buffer(buffer, mpc_dataset_path(run_dir))
    return buffer, meta["manifest_sha256"]
