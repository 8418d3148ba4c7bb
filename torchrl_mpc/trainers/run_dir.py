"""Whether a run resumes: decided once, under the run's lock, before anything is written."""
from __future__ import annotations

import os
import time
from pathlib import Path

from torchrl_mpc.persistence import CheckpointStore

__all__ = ["prepare_run_dir"]


def prepare_run_dir(out: str | os.PathLike, store: CheckpointStore, *, resume: bool, outputs=()) -> bool:
    r"""Decide, under the run's lock, whether a run resumes; returns True to resume from ``store``.

    Leftovers of killed checkpoint writes are removed first. A run directory holding ``outputs`` (or an
    older run's files) but no checkpoint is never silently restarted: with ``resume`` it is an error, and
    ``resume=False`` starts over after moving everything there to ``<out>.old-<time>``.

    Examples:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp())
        >>> prepare_run_dir(out, CheckpointStore(out / "checkpoint"), resume=True, outputs=("evaluations.csv",))
        False
        >>> _ = (out / "evaluations.csv").write_text("online_steps\n0\n")  # outputs, but no checkpoint
        >>> prepare_run_dir(out, CheckpointStore(out / "checkpoint"), resume=True, outputs=("evaluations.csv",))
        Traceback (most recent call last):
        ...
        RuntimeError: ... holds the outputs of an earlier run (evaluations.csv) but no checkpoint: refusing to start over ...
    """
    out = Path(out)
    removed = store.clean()
    if removed:
        print(f"removed leftovers of an interrupted checkpoint write in {store.root}: {removed}")
    if resume and store.exists():
        return True
    legacy = ("checkpoint.pt", "replay")  # an older torchrl_mpc's checkpoint: not loaded (it unpickles)
    found = [name for name in (*outputs, *legacy) if (out / name).exists()] + (["checkpoint"] if store.exists() else [])
    if not found:
        return False
    aside = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
    if resume:
        why = ("an older torchrl_mpc's checkpoint.pt, which is not loaded (its replay dump unpickles code)"
               if "checkpoint.pt" in found else "no checkpoint")
        raise RuntimeError(
            f"{out} holds the outputs of an earlier run ({', '.join(found)}) but {why}: refusing to start over "
            f"silently. Run with resume=false to start over (the old outputs are moved to {aside.name}), or restore "
            "the checkpoint"
        )
    aside.mkdir()
    for p in out.iterdir():
        if p.name != "run.lock":
            os.replace(p, aside / p.name)
    print(f"resume=false: the earlier outputs of {out} were moved to {aside}")
    return False
