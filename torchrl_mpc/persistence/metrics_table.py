"""A training curve as one CSV that survives stops and resumes exactly."""
from __future__ import annotations

import csv
import os
from pathlib import Path

__all__ = ["MetricsTable"]


class MetricsTable:
    """One tidy CSV of rows (appended and flushed per row, so a stopped run keeps what it logged).

    TorchRL's ``CSVLogger`` writes one file per scalar and appends again the rows a resumed run logs a
    second time; a training curve needs one row per evaluation with every metric, and exactly the rows up
    to the checkpoint it resumes from (``keep_until`` / ``keep_rows``). The stage scripts log to both.

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "curve.csv"
        >>> table = MetricsTable(path)
        >>> for step in (10, 20, 30):
        ...     table.append(dict(step=step, success=step / 30))
        >>> _ = MetricsTable(path, resume=True, keep_until=("step", 20))  # resumed from step 20
        >>> path.read_text().splitlines()
        ['step,success', '10,0.3333333333333333', '20,0.6666666666666666']
    """

    def __init__(self, path: Path, resume: bool = False, keep_until: tuple[str, float] | None = None,
                 keep_rows: int | None = None):
        """``resume`` appends to an existing table; ``keep_until=(column, value)`` first drops its rows
        with ``column > value``, ``keep_rows=n`` all but its first ``n`` rows (those logged after the
        checkpoint a resumed run starts from)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fields = None
        if resume and self.path.exists():
            with self.path.open() as f:
                header = f.readline().strip()
            self.fields = header.split(",") if header else None
            if (keep_until is not None or keep_rows is not None) and self.fields:
                with self.path.open(newline="") as f:
                    rows = list(csv.DictReader(f))
                if keep_until is not None:
                    column, value = keep_until
                    rows = [r for r in rows if float(r[column]) <= value]
                if keep_rows is not None:
                    rows = rows[:keep_rows]
                tmp = self.path.with_suffix(".tmp")
                with tmp.open("w", newline="") as f:
                    writer = csv.DictWriter(f, fieldnames=self.fields)
                    writer.writeheader()
                    writer.writerows(rows)
                os.replace(tmp, self.path)
        elif self.path.exists():
            self.path.unlink()

    def append(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
