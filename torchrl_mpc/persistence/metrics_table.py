"""A training curve as one CSV that survives stops and resumes exactly."""
from __future__ import annotations

import csv
import io
import os
from pathlib import Path

from torchrl_mpc.persistence.safe_io import CheckpointError, fsync_file, write_bytes_atomic

__all__ = ["MetricsTable"]


def read_csv_rows(path: Path, data: bytes | None = None) -> tuple[list[str] | None, list[dict]]:
    """The header and rows of a CSV file (or of its ``data``), with an error naming the file."""
    try:
        text = path.read_text() if data is None else data.decode()
        reader = csv.DictReader(io.StringIO(text, newline=""))
        rows = list(reader)
        return reader.fieldnames, rows
    except (csv.Error, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path} is not a readable CSV table ({err}); restore it, or start the run again "
                              "(resume=false)") from err


def csv_bytes(path: Path, fields, rows: list[dict]) -> bytes:
    """A header and ``rows`` as CSV bytes (a row with cells past the header: an error naming ``path``)."""
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    try:
        writer.writerows(rows)
    except ValueError as err:
        raise CheckpointError(f"{path} has a row with more cells than its header ({err}); restore it, or start "
                              "the run again (resume=false)") from err
    return buf.getvalue().encode()


def missing_rows_error(path: Path, found: int | None, expected: int) -> CheckpointError:
    """The error of a resumed table holding fewer rows than its checkpoint counted."""
    where = f"{path} is missing" if found is None else f"{path} holds {found} rows"
    return CheckpointError(
        f"{where}, but the checkpoint this run resumes from counted {expected}: rows written before it were lost "
        "(the file was cut short, replaced or deleted, e.g. by a power cut before the rows reached the disk). "
        "Restore the file from a backup, or start the run again (resume=false); it is not resumed with a gap"
    )


class MetricsTable:
    """One tidy CSV of rows (appended and flushed per row, so a stopped run keeps what it logged).

    TorchRL's ``CSVLogger`` writes one file per scalar and appends again the rows a resumed run logs a
    second time; a training curve needs one row per evaluation with every metric, and exactly the rows up
    to the checkpoint it resumes from (``keep_until`` / ``keep_rows``). The stage scripts log to both.

    Args:
        path: the CSV file.
        resume (bool): keep an existing table and append to it; else start a new one. Defaults to ``False``.
        keep_until (tuple, optional): on resume, ``(column, value)``: first drop the rows with
            ``column > value``.
        keep_rows (int, optional): on resume, keep the first ``keep_rows`` rows (those the checkpoint counted,
            ``len(table)`` when it was written) and drop the rest. A file that is missing or holds fewer
            rows raises :class:`~torchrl_mpc.persistence.CheckpointError`: rows before the checkpoint were
            lost, and the curve would resume with a gap.

    Keyword Args:
        saved (bytes, optional): on resume, the table as a checkpoint holds it (:meth:`snapshot` saved as a
            file of the generation): the file is first rewritten from it, whatever is on disk, so rows
            lost or damaged since can never leave a gap. ``keep_until`` / ``keep_rows`` then apply to it.

    Two ways to commit the rows with a checkpoint (the runner picks one):

    * call :meth:`sync` right before :meth:`CheckpointStore.save` and record ``len(table)`` in the
      checkpoint; resume with ``keep_rows=`` that count (a short or missing file is an error), or
    * put ``snapshot()`` into the generation's files and resume with ``saved=`` its bytes (restored).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "curve.csv"
        >>> table = MetricsTable(path)
        >>> for step in (10, 20, 30):
        ...     table.append(dict(step=step, success=step / 30))
        >>> _ = MetricsTable(path, resume=True, keep_until=("step", 20))  # resumed from step 20
        >>> path.read_text().splitlines()
        ['step,success', '10,0.3333333333333333', '20,0.6666666666666666']
        >>> table = MetricsTable(path, resume=True, keep_rows=2)
        >>> table.sync(); saved = table.snapshot(); len(table)  # what a checkpoint commits
        2
        >>> path.unlink()  # lost after the checkpoint
        >>> MetricsTable(path, resume=True, keep_rows=2)
        Traceback (most recent call last):
            ...
        torchrl_mpc.persistence.safe_io.CheckpointError: .../curve.csv is missing, but the checkpoint ... counted 2: ...
        >>> len(MetricsTable(path, resume=True, keep_rows=2, saved=saved))  # restored from the checkpoint
        2
    """

    def __init__(self, path: str | os.PathLike, resume: bool = False, keep_until: tuple[str, float] | None = None,
                 keep_rows: int | None = None, *, saved: bytes | None = None):
        if keep_rows is not None and keep_rows < 0:
            raise ValueError(f"keep_rows must be >= 0 or None, got {keep_rows}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fields = None
        self._rows = 0
        if not resume:
            self.path.unlink(missing_ok=True)
            return
        if saved is not None:
            read_csv_rows(self.path, saved)  # a readable table, before it replaces anything
            write_bytes_atomic(self.path, saved)
        if not self.path.exists():
            if keep_rows:
                raise missing_rows_error(self.path, None, keep_rows)
            return
        fields, rows = read_csv_rows(self.path)
        self.fields = list(fields) if fields else None
        kept = rows
        if keep_until is not None and self.fields:
            column, value = keep_until
            try:
                kept = [r for r in kept if float(r[column]) <= value]
            except (KeyError, TypeError, ValueError) as err:
                raise CheckpointError(f"{self.path}: column {column!r} is missing or not a number in every row "
                                      f"({err!r}); columns: {self.fields}") from err
        if keep_rows is not None:
            if len(kept) < keep_rows:
                raise missing_rows_error(self.path, len(kept), keep_rows)
            kept = kept[:keep_rows]
        if len(kept) != len(rows) and self.fields:
            write_bytes_atomic(self.path, csv_bytes(self.path, self.fields, kept))
        self._rows = len(kept)

    def __len__(self) -> int:
        """Rows in the table (the header not counted)."""
        return self._rows

    def append(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
        with self.path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
        self._rows += 1

    def sync(self) -> None:
        """fsync the table (and its directory): call it right before committing a checkpoint that counts
        its rows, so that a power cut cannot keep the checkpoint and lose the rows (a no-op without rows)."""
        if self.path.exists():
            fsync_file(self.path)

    def snapshot(self) -> bytes:
        """The table's bytes now (``b""`` before its first row): a file for the checkpoint's generation."""
        return self.path.read_bytes() if self.path.exists() else b""
