"""What an online run keeps on disk beside its learner: the curve, the drop rows, checkpoints and snapshots.

:class:`OnlineRun` is the bookkeeping both drivers share. Every ``eval_every`` online steps it runs the
caller's evaluation (policy-only episodes on a plant that training never touches) and appends a row of
counters, metrics and the last losses to ``evaluations.csv`` (and to a TorchRL logger, if given); every
training drop is a row of ``drops.csv`` and every evaluation drop one of ``eval_drops.csv``
(:class:`~torchrl_mpc.persistence.DropLog`); every ``checkpoint_every`` steps the learner commits one
checkpoint generation; at ``snapshot_steps`` the learner alone is kept as ``snapshot_step<N>.pt``; with
``keep_best`` the learner of the best evaluation so far is kept as ``best.pt`` (what a lab deploys after a run whose
last minutes went worse than an earlier one, as SB3's ``EvalCallback`` keeps its best model).

The cadence lives in the learner's counters (``next_eval``, ``next_checkpoint``, ``eval_rows``), so a resumed
run evaluates and checkpoints at the same steps as an uninterrupted one, and rows logged after the
checkpoint it resumes from are dropped from the CSV files before it goes on.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tensordict import TensorDictBase
from tqdm import tqdm

from torchrl_mpc.atomic_files import write_bytes_atomic
from torchrl_mpc.persistence import CheckpointError, CheckpointStore, DropLog, Generation, MetricsTable, write_json
from torchrl_mpc.trainers.online_learner import OnlineLearner

__all__ = ["Evaluate", "OnlineRun"]

RECORDS = "records/"  # the run's CSV records inside a checkpoint generation, as they were when it was committed
BEST_FILE = "best.pt"  # the best evaluation's learner: in the run's folder, and in every generation since it

#: ``evaluate(policy, online_step=..., drop_log=...) -> metrics``: policy-only episodes on an evaluation plant,
#: each drop a row of ``drop_log``; the metrics are scalars (``success_rate``, ``rotation_speed_deg_s``, ...).
Evaluate = Callable[..., Mapping[str, Any]]


class OnlineRun:
    """The run directory of one online stage: evaluations, drop rows, checkpoints, snapshots, progress.

    Args:
        learner: the :class:`~torchrl_mpc.trainers.OnlineLearner` (its counters carry the run's cadence).
        out_dir: the run's folder (``evaluations.csv``, ``drops.csv``, ``eval_drops.csv``, ``checkpoint/``).

    Keyword Args:
        evaluate (Evaluate): the evaluation protocol, e.g. a partial of
            :func:`~torchrl_mpc.evaluation.evaluate_rotation` on its own plant.
        eval_every (int): online steps between evaluations (600: one simulated minute).
        checkpoint_every (int): online steps between checkpoint generations.
        fingerprint (Mapping): the settings that define the run; a resume must match them.
        resume_from (Generation, optional): the verified generation to resume from (``None``: a fresh run).
        retired (Mapping, optional): settings a later version removed, with the value that reproduces it;
        introduced (Mapping, optional): settings a later version added, with their neutral value
            (both: see :func:`~torchrl_mpc.trainers.check_fingerprint`).
        extra (Mapping, optional): more components with a state to checkpoint (e.g. the chunk schedule).
        meta (Mapping, optional): more manifest metadata (e.g. the MPC dataset's id); a resume refuses a
            checkpoint whose metadata differs (the data changed under the run).
        snapshot_steps (Sequence[int]): also keep the learner alone as it was at these online steps.
        logger: a TorchRL logger (``log_scalar``) that every row also goes to.
        total_steps (int): the run's length, for the progress bar.
        desc (str): the progress bar's label.
        summary (Mapping, optional): fixed entries of ``summary.json`` beside the counters (e.g. the ablation).
        keep_best (Sequence[str]): evaluation metrics to rank the evaluations by, in order (higher is better,
            compared as a tuple, NaN lowest), e.g. ``("success_rate", "rotation_speed_deg_s")``; the learner of the
            best one so far is kept as ``best.pt`` (a :meth:`OnlineLearner.save_snapshot` file with a ``best``
            entry: its step and scores) and ``best.json`` beside it. Ties keep the earlier one. Every checkpoint
            generation holds it too, so a resumed run's ``best.pt`` is the one of the timeline it resumes.
            Defaults to ``()``: none kept.

    Examples:
        >>> import tempfile
        >>> from torchrl_mpc.data import MixedReplayBuffer
        >>> from torchrl_mpc.modules import make_actor, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss
        >>> actor = make_actor(4, 2, num_cells=(8,))
        >>> loss = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(8,), ensemble_size=2), target_entropy=-2.0)
        >>> learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8),
        ...                         actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4)
        >>> run = OnlineRun(learner, tempfile.mkdtemp(), evaluate=lambda policy, **kw: {"success_rate": 1.0},
        ...                 eval_every=600, checkpoint_every=600, fingerprint={"seed": 0})
        >>> run.begin()  # a fresh run: a checkpoint first, then minute 0 of the curve  # doctest: +ELLIPSIS
        ...
        >>> run.store.exists(), (run.out / "evaluations.csv").read_text().splitlines()[1].split(",")[:2]
        (True, ['0', '0.0'])
        >>> learner.counters["next_eval"], learner.counters["next_checkpoint"]
        (600, 600)

        Keeping the learner of the best evaluation (a fresh learner: this one's minute 0 is done):

        >>> learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=8),
        ...                         actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4)
        >>> run = OnlineRun(learner, tempfile.mkdtemp(), evaluate=lambda policy, **kw: {"success_rate": 0.5},
        ...                 eval_every=600, checkpoint_every=600, fingerprint={"seed": 0}, keep_best=("success_rate",))
        >>> run.begin()  # doctest: +ELLIPSIS
        ...
        >>> run.best
        {'online_step': 0, 'scores': {'success_rate': 0.5}}
    """

    def __init__(
        self,
        learner: OnlineLearner,
        out_dir: str | Path,
        *,
        evaluate: Evaluate,
        eval_every: int,
        checkpoint_every: int,
        fingerprint: Mapping,
        resume_from: Generation | None = None,
        retired: Mapping | None = None,
        introduced: Mapping | None = None,
        extra: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
        snapshot_steps: Sequence[int] = (),
        logger=None,
        total_steps: int = 0,
        desc: str = "online",
        summary: Mapping[str, Any] | None = None,
        keep_best: Sequence[str] = (),
    ):
        if isinstance(keep_best, str) or not all(isinstance(k, str) and k for k in keep_best):
            raise ValueError(f"keep_best={keep_best!r} is not allowed: it must be a sequence of metric names, e.g. "
                             "('success_rate', 'rotation_speed_deg_s'), or () to keep none")
        for name, value in dict(eval_every=eval_every, checkpoint_every=checkpoint_every).items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is not allowed: it must be an integer >= 1")
        self.learner, self.out = learner, Path(out_dir)
        self.store = CheckpointStore(self.out / "checkpoint")
        self.evaluate_fn, self.eval_every, self.checkpoint_every = evaluate, eval_every, checkpoint_every
        self.fingerprint, self.extra, self.meta = dict(fingerprint), dict(extra or {}), dict(meta or {})
        self.snapshot_steps, self.logger = tuple(snapshot_steps), logger
        counters = learner.counters
        for key, value in dict(next_eval=0, eval_rows=0, next_checkpoint=checkpoint_every, wall_s=0.0,
                               row_online_steps=0, row_mpc_steps=0).items():
            counters.setdefault(key, value)
        self.resume_from, self.retired, self.introduced = resume_from, retired, introduced
        self.total_steps, self.desc, self.summary = total_steps, desc, dict(summary or {})
        self.keep_best = tuple(keep_best)
        self._best: dict | None = None  # online_step, scores, the file's bytes
        self.table = self.drop_log = self.eval_drop_log = self.bar = None  # opened by begin()
        self._start = time.perf_counter()

    @property
    def resuming(self) -> bool:
        return self.resume_from is not None

    @property
    def best(self) -> dict | None:
        """The best evaluation so far (``online_step`` and ``scores``), ``None`` before any or without ``keep_best``."""
        return None if self._best is None else dict(online_step=self._best["online_step"], scores=self._best["scores"])

    @property
    def wall_s(self) -> float:
        """Wall time of the run so far, resumed runs included."""
        return time.perf_counter() - self._start

    def begin(self, row_extra: Callable[[], Mapping[str, Any]] | None = None) -> None:
        """Restore the checkpoint (when resuming) and open the records; a fresh run then commits a checkpoint
        before any output (a run with outputs always has one to resume from) and evaluates its starting
        learner (minute 0 of every curve).

        Call it once every component in ``extra`` exists (a driver builds its collector first), right
        before collecting: restoring sets the random states the rest of the run draws from.
        """
        learner, counters = self.learner, self.learner.counters
        if self.resuming:
            for key, value in self.meta.items():
                if self.resume_from.meta.get(key) != value:
                    raise CheckpointError(f"{self.resume_from.path} was written with {key}="
                                          f"{self.resume_from.meta.get(key)}, this run has {key}={value}: the data "
                                          "changed under the run; restore it or start a fresh run")
            learner.restore(self.resume_from, fingerprint=self.fingerprint, extra=self.extra, retired=self.retired,
                            introduced=self.introduced)
            if self.total_steps and counters["online_steps"] > self.total_steps:
                raise ValueError(f"{self.resume_from.path} is at {counters['online_steps']} online steps, past this "
                                 f"run's total of {self.total_steps}: raise the total to go on (nothing was changed)")
            print(f"resumed from {self.resume_from.path} at {counters['online_steps']} online steps, "
                  f"{counters['updates']} updates")
        # The records are restored as the checkpoint holds them (rows appended since are dropped, rows lost
        # since, e.g. never flushed to disk before a power cut, come back); a checkpoint of an older version
        # without them keeps what the files hold up to the checkpoint, and refuses a file cut short.
        saved = {name: self.resume_from.read_bytes(RECORDS + name)
                 for name in ("evaluations.csv", "drops.csv", "eval_drops.csv")
                 if self.resuming and RECORDS + name in self.resume_from.files}
        self.table = MetricsTable(self.out / "evaluations.csv", resume=self.resuming, keep_rows=counters["eval_rows"],
                                  saved=saved.get("evaluations.csv"))
        self.drop_log = DropLog(self.out / "drops.csv", resume=self.resuming, keep_until=counters["online_steps"],
                                saved=saved.get("drops.csv"))
        # A resume reruns the evaluations from next_eval on, so their drop rows go.
        self.eval_drop_log = DropLog(self.out / "eval_drops.csv", resume=self.resuming,
                                     keep_until=counters["next_eval"] - 1, saved=saved.get("eval_drops.csv"))
        self.bar = tqdm(total=self.total_steps, initial=counters["online_steps"], desc=self.desc, unit="step",
                        mininterval=2.0)
        self._start = time.perf_counter() - counters["wall_s"]
        if self.keep_best:
            self._restore_best()
        elif self.resuming and BEST_FILE in self.resume_from.files:
            raise ValueError(f"{self.resume_from.path} kept its best evaluation's learner, this run has no keep_best: "
                             "resume with the same keep_best")
        if not self.resuming:
            self.checkpoint()
        if counters["online_steps"] == 0 and counters["next_eval"] == 0:
            self.evaluate(row_extra)

    def record(self, batch: TensorDictBase) -> TensorDictBase:
        """The learner records a collected batch (replay, counters); its drops become rows of ``drops.csv``."""
        first = self.learner.counters["online_steps"]
        transitions = self.learner.record(batch)
        self.drop_log.add(batch, first_online_step=first)
        self.bar.update(batch.numel())
        return transitions

    def after_steps(self, previous_steps: int, row_extra: Callable[[], Mapping[str, Any]] | None = None,
                    *, at: int | None = None) -> None:
        """Evaluate when one is due and keep the snapshots crossed since ``previous_steps`` online steps
        (``at``: the step count to judge by, default the learner's)."""
        counters = self.learner.counters
        steps = counters["online_steps"] if at is None else at
        counters["wall_s"] = self.wall_s
        if steps >= counters["next_eval"]:
            self.evaluate(row_extra, at=steps)
        for k in self.snapshot_steps:
            if previous_steps < k <= steps:
                self.learner.save_snapshot(self.out / f"snapshot_step{steps}.pt", fingerprint=self.fingerprint)

    def checkpoint_due(self, steps: int | None = None) -> bool:
        counters = self.learner.counters
        return (counters["online_steps"] if steps is None else steps) >= counters["next_checkpoint"]

    def checkpoint(self) -> None:
        """Commit one checkpoint generation and move the next one's step on past the current count."""
        counters = self.learner.counters
        counters["wall_s"] = self.wall_s
        while counters["next_checkpoint"] <= counters["online_steps"]:
            counters["next_checkpoint"] += self.checkpoint_every
        records = {}
        for name, log in (("evaluations.csv", self.table), ("drops.csv", self.drop_log),
                          ("eval_drops.csv", self.eval_drop_log)):
            log.sync()  # on disk before the generation that counts its rows
            records[RECORDS + name] = log.snapshot()
        if self._best is not None:
            records[BEST_FILE] = self._best["data"]
        self.learner.save(self.store, fingerprint=self.fingerprint, extra=self.extra, meta=self.meta, files=records)

    def evaluate(self, row_extra: Callable[[], Mapping[str, Any]] | None = None, *, at: int | None = None) -> dict:
        """Evaluate the plants' actor now and append the row; returns it."""
        learner, counters = self.learner, self.learner.counters
        step = counters["online_steps"] if at is None else at
        learner.sync_plant_actor()
        metrics = dict(self.evaluate_fn(learner.plant_actor, online_step=step, drop_log=self.eval_drop_log))
        metrics.pop("speeds_deg_s", None)  # a per-episode list: the table keeps scalars
        interval = counters["online_steps"] - counters["row_online_steps"]
        row = dict(online_steps=step, online_minutes=step / 600.0, wall_s=self.wall_s, updates=counters["updates"],
                   drops=counters["drops"], mpc_drops=counters["mpc_drops"],
                   # measured: the MPC's share of the steps since the last row
                   mpc_fraction=(counters["mpc_steps"] - counters["row_mpc_steps"]) / interval if interval > 0 else 0.0,
                   mpc_steps=counters["mpc_steps"], misses_policy=counters["misses_policy"],
                   misses_mpc=counters["misses_mpc"], shield_interventions=counters["shield_interventions"],
                   achieved_utd=counters["updates"] / max(counters["online_steps"], 1),
                   **(row_extra() if row_extra else {}), **metrics, **learner.last_losses)
        counters["row_online_steps"], counters["row_mpc_steps"] = counters["online_steps"], counters["mpc_steps"]
        self.table.append(row)
        counters["eval_rows"] += 1
        if self.keep_best:
            self._consider_best(row, step)
        while counters["next_eval"] <= step:
            counters["next_eval"] += self.eval_every
        if self.logger is not None:
            for key, value in row.items():
                self.logger.log_scalar(key, float(value), step=step)
        self.bar.set_postfix(success=row.get("success_rate"), drops=row["drops"])
        return row

    def _consider_best(self, row: Mapping[str, Any], step: int) -> None:
        """Keep the learner as ``best.pt`` if this evaluation ranks above the best so far."""
        missing = [k for k in self.keep_best if k not in row]
        if missing:
            raise KeyError(f"keep_best ranks by {missing}, which this run's evaluation rows lack (they have "
                           f"{sorted(row)})")
        scores = {k: float(row[k]) for k in self.keep_best}
        rank = _rank(scores)
        if self._best is not None and rank <= self._best["rank"]:
            return
        data = self.learner.snapshot_bytes(fingerprint=self.fingerprint,
                                           best=dict(online_step=step, scores=scores, ranked_by=list(self.keep_best)))
        self._best = dict(online_step=step, scores=scores, rank=rank, data=data)
        self._write_best()

    def _write_best(self) -> None:
        """``best.pt`` and ``best.json`` from the best so far (or neither, before any)."""
        pt, js = self.out / BEST_FILE, self.out / "best.json"
        if self._best is None:
            pt.unlink(missing_ok=True)
            js.unlink(missing_ok=True)
            return
        write_bytes_atomic(pt, self._best["data"])
        write_json(js, dict(self.best, online_minutes=self._best["online_step"] / 600.0, ranked_by=list(self.keep_best),
                            file=BEST_FILE))

    def _restore_best(self) -> None:
        """The best so far of the generation resumed (files written after it belong to a timeline that is gone)."""
        self._best = None
        if self.resuming and BEST_FILE in self.resume_from.files:
            data = bytes(self.resume_from.read_bytes(BEST_FILE))
            best = self.resume_from.load(BEST_FILE)["best"]  # verified when the generation was opened, and cached
            if list(best["ranked_by"]) != list(self.keep_best):
                raise ValueError(f"{self.resume_from.path} ranked its best evaluation by {best['ranked_by']}, this run "
                                 f"by {list(self.keep_best)}: resume with the same keep_best")
            scores = {k: float(v) for k, v in best["scores"].items()}
            self._best = dict(online_step=int(best["online_step"]), scores=scores, data=data, rank=_rank(scores))
        self._write_best()

    def finish(self, **extra: Any) -> dict:
        """Close the progress bar and write ``summary.json`` (the counters, ``online_minutes`` and ``extra``)."""
        self.bar.close()
        counters = self.learner.counters
        counters["wall_s"] = self.wall_s
        summary = dict(self.summary, **extra, **counters, online_minutes=counters["online_steps"] / 600.0)
        write_json(self.out / "summary.json", summary)
        return summary


def _rank(scores: Mapping[str, float]) -> tuple[float, ...]:
    """The scores in ranking order, NaN lowest (a NaN metric must not win, and NaN compares as neither)."""
    return tuple(-math.inf if math.isnan(v) else v for v in scores.values())
