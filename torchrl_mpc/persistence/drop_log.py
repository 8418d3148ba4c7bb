"""One row per drop: what was happening when the object fell, for finding where drops come from.

Every online runner passes its collected batches to :class:`DropLog`, which appends a row to
``drops.csv`` for each dropped step: when (online step, episode step), who was in charge (policy or
MPC, or the safety shield's hold; how many steps since the MPC last acted on that plant), how fast the object was turning over
the last second before the dropping step, the grasp (object offset from the palm centre, hand geoms touching it on the step
before the drop) and the episode's reality-gap draw (the plant's hidden parameters; simulation ground
truth, read by no controller). ``examples/rotation/drop_report.py`` summarises the rows.

The rows are appended and flushed one batch at a time, so a stopped run keeps what it logged; a
resumed run first drops the rows past its checkpoint (``keep_until``) and, given the checkpoint's row
count (``keep_rows``), refuses a file that lost rows before it.
"""
from __future__ import annotations

import csv
import math
import os
from collections import deque
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_mpc.keys import CONTROLLER_KEY, MPC, controller_label
from torchrl_mpc.persistence.metrics_table import csv_bytes, missing_rows_error, read_csv_rows
from torchrl_mpc.persistence.safe_io import CheckpointError, fsync_file, write_bytes_atomic

__all__ = ["DropLog", "DROP_FIELDS"]

_GAP = ("size_scale", "object_mass", "object_friction", "fingertip_friction", "hand_friction", "gain_scale",
        "damping_scale", "latency_steps", "init_y_offset", "object_pos_noise", "object_rot_noise", "joint_pos_noise")
DROP_FIELDS = ("online_step", "plant", "episode_id", "episode_step", "controller", "steps_since_mpc",
               "speed_deg_s_1s", "psi_deg", "rotations", "object_dx", "object_dy", "object_dz",
               "tip_contacts", "hand_contacts", *(f"gap_{k}" for k in _GAP))



class DropLog:
    """Append a ``drops.csv`` row for every dropped step of the batches it is given.

    Args:
        path: the CSV file.

    Keyword Args:
        resume (bool): keep an existing file (appending), else start a new one. Defaults to ``False``.
        keep_until (int, optional): on resume, first drop the rows with ``online_step`` above this
            (those logged after the checkpoint the run resumes from).
        keep_rows (int, optional): on resume, the rows the checkpoint counted (``len(log)`` when it was
            written): the first ``keep_rows`` rows (after ``keep_until``) are kept, and a file that is
            missing or holds fewer raises :class:`~torchrl_mpc.persistence.CheckpointError` (drop rows were
            lost; the run is not resumed with a gap).
        saved (bytes, optional): on resume, the log as a checkpoint holds it (:meth:`snapshot`): the file
            is first rewritten from it, whatever is on disk; ``keep_until`` / ``keep_rows`` then apply.
        history (int): steps of ``psi`` kept per plant for the speed over the last second. Defaults
            to ``10`` (1 s at 10 Hz).

    As with :class:`~torchrl_mpc.persistence.MetricsTable`, a runner commits the rows with its checkpoint
    either by calling :meth:`sync` right before saving it and resuming with ``keep_rows=len(log)`` as
    counted then, or by saving :meth:`snapshot` in the generation and resuming with ``saved=``.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> from tensordict import TensorDict
        >>> steps = 4
        >>> batch = TensorDict({
        ...     "controller": torch.tensor([1, 1, 0, 0]), "is_init": torch.tensor([[True], [False], [False], [False]]),
        ...     "episode_id": torch.zeros(steps, dtype=torch.int64),
        ...     "next": {"dropped": torch.tensor([False, False, False, True]),
        ...              "psi": torch.tensor([0.1, 0.2, 0.4, 0.7])},
        ... }, [steps])
        >>> log = DropLog(Path(tempfile.mkdtemp()) / "drops.csv")
        >>> log.add(batch, first_online_step=100)
        1
        >>> row = log.rows()[0]
        >>> row["online_step"], row["controller"], row["steps_since_mpc"], row["speed_deg_s_1s"]
        ('103', 'policy', '2', '76.4')
        >>> log.sync(); len(log)  # right before a checkpoint that records 1 drop row
        1
        >>> len(DropLog(log.path, resume=True, keep_until=103, keep_rows=1))
        1
    """

    def __init__(self, path: str | os.PathLike, *, resume: bool = False, keep_until: int | None = None,
                 keep_rows: int | None = None, saved: bytes | None = None, history: int = 10):
        if keep_rows is not None and keep_rows < 0:
            raise ValueError(f"keep_rows must be >= 0 or None, got {keep_rows}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.history = int(history)
        self._psi: dict[int, deque] = {}
        self._since_mpc: dict[int, int] = {}
        self._rows = 0
        if resume and saved is not None:
            read_csv_rows(self.path, saved)  # a readable table, before it replaces anything
            write_bytes_atomic(self.path, saved)
        if not resume or not self.path.exists() or not self.path.stat().st_size:
            if resume and keep_rows:
                raise missing_rows_error(self.path, None, keep_rows)
            self._write([], mode="w")
            return
        rows = kept = self.rows()
        if keep_until is not None:
            try:
                kept = [r for r in kept if int(r["online_step"]) <= keep_until]
            except (KeyError, TypeError, ValueError) as err:
                raise CheckpointError(f"{self.path}: a row without an integer online_step ({err!r}); restore "
                                      "the file, or start the run again (resume=false)") from err
        if keep_rows is not None:
            if len(kept) < keep_rows:
                raise missing_rows_error(self.path, len(kept), keep_rows)
            kept = kept[:keep_rows]
        if len(kept) != len(rows):
            self._write(kept, mode="w")
        self._rows = len(kept)

    def __len__(self) -> int:
        """Drop rows in the file."""
        return self._rows

    def _write(self, rows: list[dict], mode: str) -> None:
        if mode == "w":  # the whole file, atomically
            write_bytes_atomic(self.path, csv_bytes(self.path, DROP_FIELDS,
                                                    [{k: r.get(k, "") for k in DROP_FIELDS} for r in rows]))
            return
        with self.path.open(mode, newline="") as f:
            csv.DictWriter(f, fieldnames=DROP_FIELDS, extrasaction="ignore").writerows(rows)

    def rows(self) -> list[dict]:
        return read_csv_rows(self.path)[1]

    def sync(self) -> None:
        """fsync the file (and its directory): call it right before committing a checkpoint that counts
        its rows, so that a power cut cannot keep the checkpoint and lose the rows."""
        fsync_file(self.path)

    def snapshot(self) -> bytes:
        """The log's bytes now: a file for the checkpoint's generation (see ``saved``)."""
        return self.path.read_bytes()

    def add(self, batch: TensorDictBase, first_online_step: int, *, step_stride: int = 1) -> int:
        """Log the drops of a ``[T]`` batch (one plant's consecutive steps) whose first step is the run's
        ``first_online_step``-th; returns how many rows were written. With ``step_stride=0`` every row gets
        ``first_online_step`` (an evaluation run at that online step; ``episode_step`` says where it fell)."""
        flat = batch.reshape(-1)
        keys = set(flat.keys(True, True))
        get = lambda key, default=None: flat.get(key) if key in keys else default  # noqa: E731
        dropped = flat.get(("next", "dropped")).reshape(-1)
        controller = get(CONTROLLER_KEY, torch.zeros(len(flat), dtype=torch.int64)).reshape(-1).tolist()
        held = get("shield_hold", torch.zeros(len(flat), dtype=torch.bool)).reshape(-1).tolist()
        is_init = get("is_init", torch.zeros(len(flat), 1, dtype=torch.bool)).reshape(len(flat), -1).any(-1).tolist()
        psi = get(("next", "psi"), torch.zeros(len(flat))).reshape(-1).tolist()
        plant_ids = get("plant_id", torch.zeros(len(flat), dtype=torch.int64)).reshape(-1).tolist()
        rows = []
        for t in range(len(flat)):
            plant = int(plant_ids[t])
            if is_init[t] or plant not in self._psi:
                self._psi[plant] = deque([0.0], maxlen=self.history + 1)  # psi is 0 at every episode's start
                self._since_mpc.setdefault(plant, 10**9)
            self._since_mpc[plant] = 0 if controller[t] == MPC else self._since_mpc[plant] + 1
            # The speed and psi before the dropping step (the fall itself twists the object).
            hist = list(self._psi[plant])
            self._psi[plant].append(psi[t])
            if not bool(dropped[t]):
                continue
            seconds = (len(hist) - 1) / 10.0
            row = dict(online_step=first_online_step + step_stride * t, plant=plant,
                       episode_id=int(get("episode_id")[t]) if "episode_id" in keys else "",
                       episode_step=_item(get(("next", "episode_step")), t),
                       controller=controller_label(controller[t], held[t]),
                       steps_since_mpc="" if self._since_mpc[plant] >= 10**9 else self._since_mpc[plant],
                       speed_deg_s_1s=round(math.degrees(hist[-1] - hist[0]) / seconds, 1) if seconds else "",
                       psi_deg=round(math.degrees(hist[-1]), 1),
                       rotations=_item(get(("next", "rotations")), t))
            offset = get("observation")  # the step before the drop: observation[16:19] is object - palm (m)
            if offset is not None and offset.shape[-1] >= 19:
                row.update(object_dx=round(float(offset[t, 16]), 4), object_dy=round(float(offset[t, 17]), 4),
                           object_dz=round(float(offset[t, 18]), 4))
            contacts = get("object_contacts")
            if contacts is not None:
                row.update(tip_contacts=int(contacts[t, 0]), hand_contacts=int(contacts[t, 1]))
            gap = get(("next", "gap_draw"))
            if gap is not None:
                row.update({f"gap_{k}": round(float(v), 4) for k, v in zip(_GAP, gap[t].tolist())})
            rows.append(row)
        if rows:
            self._write(rows, mode="a")
            self._rows += len(rows)
        return len(rows)


def _item(values, t):
    return "" if values is None else int(values.reshape(-1)[t])
