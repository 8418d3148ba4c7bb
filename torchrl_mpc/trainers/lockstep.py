"""The lockstep driver: the plant waits while the learner learns (simulation only; a rig never waits).

Each collected batch goes to the learner, then ``utd`` updates per collected step run before the plant
moves again, so a run is reproducible bit for bit. A checkpoint is a stop point, as on a rig: the
training episode in progress ends there and the next starts fresh from a plant seeded by the step
count, in an uninterrupted run exactly as in one resumed from it, so a resumed run ends with the same
parameters as an uninterrupted one.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from torchrl_mpc.collectors import ChunkSchedule, ScaffoldedCollector
from torchrl_mpc.modules.risk_quantile import RunningQuantile
from torchrl_mpc.trainers.online_run import OnlineRun
from torchrl_mpc.trainers.thread_tuning import ThreadTuner

__all__ = ["LockstepRunner"]


class LockstepRunner:
    """Collect a batch, learn from it, repeat: the online stage on one plant in lockstep.

    Args:
        run: the :class:`~torchrl_mpc.trainers.OnlineRun` (learner, records, checkpoints).
        env: the training plant (a TorchRL env with ``set_seed``; it is reseeded at every checkpoint).

    Keyword Args:
        policy: what acts for the learner on the plant: the learner's ``plant_actor`` (default), or a
            :class:`~torchrl_mpc.modules.SafetyShield` wrapping it.
        mpc: the scaffold controller that takes chunks (``None``: no guidance, the policy alone).
        schedule: the :class:`~torchrl_mpc.collectors.ChunkSchedule` of those chunks (with ``mpc``).
        frames_per_batch (int): steps per collected batch (updates follow each batch).
        total_steps (int): online steps to reach (a resumed run goes on from its checkpoint's count).
        seed (int): the plant is seeded with ``seed + online_steps`` at every (re)start; the chunk draws
            with ``seed``.
        viewer: a live view fed every collected batch (``log_batch(batch)``), e.g. a
            :class:`~torchrl_mpc.evaluation.LiveView`; ``None`` (default): none. A viewer that fails is dropped
            with a message, never the run. The caller closes it.
        num_threads: the process's torch intra-op threads: ``None`` (default) leaves torch's setting, an integer
            sets it, ``"auto"`` re-picks it at every checkpoint interval's start by timing the learner's update
            at 1, at torch's default count and at all cores (with the powers of two between:
            :class:`~torchrl_mpc.trainers.ThreadTuner`; on cores that other processes share, one thread can be
            the faster). This process's picks go into the summary (``learner_threads``; a resumed run's, those
            since it resumed); picks differ with the machine's load, so pin an integer for bit-exact reruns.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_mpc.data import MixedReplayBuffer
        >>> from torchrl_mpc.envs import make_env
        >>> from torchrl_mpc.modules import make_actor, make_allegro_mpc, make_critic
        >>> from torchrl_mpc.objectives import EnsembleSACLoss
        >>> from torchrl_mpc.trainers import OnlineLearner
        >>> actor = make_actor(60, 16, num_cells=(16,))
        >>> loss = EnsembleSACLoss(actor, make_critic(60, 16, num_cells=(16,), ensemble_size=2), target_entropy=-16.0)
        >>> learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0, batch_size=16, min_online=16),
        ...                         actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4, utd=1)
        >>> def no_eval(policy, *, online_step, drop_log=None):  # e.g. functools.partial(evaluate_rotation, eval_env)
        ...     return {"success_rate": 0.0}
        >>> out = tempfile.mkdtemp()
        >>> run = OnlineRun(learner, out, evaluate=no_eval, eval_every=20, checkpoint_every=20, fingerprint={"seed": 0})
        >>> mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
        >>> summary = LockstepRunner(run, make_env("rotation", gap="nominal", seed=0), mpc=mpc,
        ...                          schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5),
        ...                          frames_per_batch=10, total_steps=20).run()  # doctest: +ELLIPSIS
        ...
        >>> summary["online_steps"], summary["updates"], run.store.load().meta["counters"]["online_steps"]
        (20, 10, 20)
    """

    def __init__(
        self,
        run: OnlineRun,
        env: EnvBase,
        *,
        policy: TensorDictModuleBase | None = None,
        mpc: TensorDictModuleBase | None = None,
        schedule: ChunkSchedule | None = None,
        frames_per_batch: int,
        total_steps: int,
        seed: int = 0,
        viewer=None,
        num_threads: int | str | None = None,
    ):
        if (mpc is None) != (schedule is None):
            raise ValueError("mpc and schedule go together: both for MPC guidance, neither for the policy alone")
        for name, value in dict(frames_per_batch=frames_per_batch, total_steps=total_steps).items():
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}={value!r} is not allowed: it must be an integer >= 1")
        if run.checkpoint_every % frames_per_batch:
            raise ValueError(f"checkpoint_every ({run.checkpoint_every}) must be a multiple of frames_per_batch "
                             f"({frames_per_batch}): checkpoints are taken between batches")
        self.run_, self.env, self.frames_per_batch, self.total_steps, self.seed = run, env, frames_per_batch, total_steps, seed
        self.viewer = viewer
        learner = run.learner
        if num_threads == "auto":
            self.tuner = ThreadTuner(learner)
        elif num_threads is None or (isinstance(num_threads, int) and not isinstance(num_threads, bool) and num_threads >= 1):
            self.tuner = None
            if num_threads is not None:
                torch.set_num_threads(num_threads)
        else:
            raise ValueError(f"num_threads={num_threads!r} is not allowed: it must be None, an integer >= 1 or 'auto'")
        # One collector for the run, restarted at every checkpoint; its mixture (schedule step, chunk draws)
        # carries on across the restarts and is checkpointed with the learner as "schedule".
        # Unbounded (total_frames=-1): TorchRL closes the env of a collector that reaches its total, and the
        # plant goes on after every restart; the runner stops iterating at each checkpoint instead.
        self.collector = ScaffoldedCollector(env, policy if policy is not None else learner.plant_actor, mpc, schedule,
                                             frames_per_batch=frames_per_batch, total_frames=-1, seed=seed)
        if self.collector.mixture is not None:
            run.extra.setdefault("schedule", self.collector.mixture)
        # A shield's adaptive risk threshold judges each step against the risks before it: its window goes with
        # the checkpoint, so that a resumed run warns as the uninterrupted one would.
        risk_rule = getattr(policy, "risk_threshold", None)
        if isinstance(risk_rule, RunningQuantile):
            run.extra.setdefault("risk_quantile", risk_rule)

    def row_extra(self) -> dict:
        """The scheduled chance that a new chunk is the MPC's (0 without guidance)."""
        mixture = self.collector.mixture
        return dict(mpc_prob=mixture.mpc_fraction if mixture is not None else 0.0)

    def _view(self, batch) -> None:
        try:
            self.viewer.log_batch(batch)
        except Exception as err:  # a view is for watching: losing it must not stop the run
            print(f"LockstepRunner: the live view failed ({type(err).__name__}: {err}); going on without it")
            self.viewer = None

    def _tune(self, online_step: int) -> None:
        pick = self.tuner.maybe_tune(online_step)
        if pick is not None:
            times = ", ".join(f"{n}: {ms:.1f}" for n, ms in pick["ms"].items())
            print(f"LockstepRunner: learner threads {pick['num_threads']} at online step {online_step} "
                  f"(ms per critic update by thread count: {times})")

    def run(self) -> dict:
        """Run to ``total_steps`` and return the summary (``summary.json``)."""
        run, learner = self.run_, self.run_.learner
        counters = learner.counters
        run.begin(self.row_extra)  # after the collector exists: restoring sets the random states it draws from
        try:
            while counters["online_steps"] < self.total_steps:
                until = min(counters["next_checkpoint"], self.total_steps)
                frames = -(-(until - counters["online_steps"]) // self.frames_per_batch) * self.frames_per_batch
                self.env.set_seed(self.seed + counters["online_steps"])  # the step count seeds the plant: resume-exact
                self.collector.restart()  # a fresh episode for every checkpoint interval
                learner.new_collector()
                if self.tuner is not None:
                    self.tuner.request()  # a stop point: the machine's load may have changed since the last pick
                collected = 0
                for batch in self.collector:
                    previous = counters["online_steps"]
                    run.record(batch)
                    if self.viewer is not None:
                        self._view(batch)
                    if self.tuner is not None:
                        self._tune(counters["online_steps"])
                    learner.learn(batch.numel())
                    run.after_steps(previous, self.row_extra)
                    collected += batch.numel()
                    if collected >= frames:
                        break
                run.checkpoint()
        finally:
            for error in self.collector.shutdown():
                print(f"LockstepRunner: {error}")
        if self.tuner is not None:
            return run.finish(learner_threads=self.tuner.picks)
        return run.finish()
