"""The asynchronous driver: the plants never wait, the learner runs beside them (a rig's way).

The online stage splits the way HIL-SERL (and LeRobot's port of it) does:

- **actor processes**: one per plant, each a TorchRL ``Collector`` worker (``backend="process"``,
  ``sync=False``) of a :class:`~torchrl_mpc.collectors.ScaffoldedCollector`, running the chunked
  MPC/policy mixture (optionally behind a :class:`~torchrl_mpc.modules.SafetyShield`) on a plant, on the
  wall clock when the plant has one;
- **the learner** (this process): a background thread takes each batch the workers stream and writes it
  into the mixed replay (:meth:`~torchrl_mpc.trainers.OnlineRun.record`), while the main thread runs SAC
  updates as fast as it can, capped at the learner's ``utd`` updates per collected step, and publishes the
  actor's weights every ``publish_every_updates`` updates through TorchRL's
  ``SharedMemWeightSyncScheme(atomic=True)`` (a worker acts with one whole version of the weights; every
  step records which one: ``weights_version``).

Why a consumer thread, not TorchRL's free-running mode (``collector.start()`` writing straight into a
shared replay buffer): every batch is post-processed by the learner (episode ids across batches, the next
action for Soft-SARSA rows, drops and missed ticks per controller and per plant), and the learner must own
the replay to commit it, with itself, as one checkpoint generation.

Plants on a Ray cluster (``backend="ray"``): each plant is a Ray actor (TorchRL's ``RayCollector``, one
:class:`~torchrl_mpc.collectors.PlantCollector` per plant) on whichever node has the resources it asks for,
and the weights travel by TorchRL's ``RayWeightSyncScheme``. An actor takes a publish between two of its
batches, so a publish waits up to one batch: a thread of its own sends the newest weights (an offer that
finds one in flight waits, and a newer one replaces it), and the learner never waits on the plants. The
learner cannot see the plants' MPC stamps there (they may run on other machines): it runs on
``learner_threads`` throughout. Per-plant rows and logs are those of the process backend (``plants.csv``,
``realtime.json``; Ray prefixes each plant's output with ``plant<i>``); ``cpu_share`` covers the plants on
the learner's node. See ``docs/ray.md`` for a multi-node setup.

Faults: a learner that fails stops the plants (each holds its last joint targets, as the on-board PD does
once commands stop), commits a checkpoint when its state is finite (else saves the replay alone to
``replay_at_failure/``) and re-raises; a plant process that dies stops the run the same way, on either
backend (a Ray plant whose actor or node is lost stops the run: the other plants are stopped, the checkpoint
is committed from the batches received, and a rerun resumes; the run does not go on with fewer plants). A resumed run
restores learner, optimisers, replay and counters, and starts fresh episodes (wall-clock runs are not
bit-exact). The collector and its weight-sync scheme are shut down explicitly, so the process exits.
"""
from __future__ import annotations

import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from torchrl_mpc.collectors import ChunkSchedule, ScaffoldedCollector
from torchrl_mpc.envs import PLANT_ID_KEY
from torchrl_mpc.keys import CONTROLLER_KEY, MPC, WEIGHTS_VERSION_KEY
from torchrl_mpc.persistence import CheckpointError, NonFiniteError, save_buffer, write_json
from torchrl_mpc.trainers.online_run import OnlineRun
from torchrl_mpc.trainers.stop_signals import disarm_sigterm, interrupted, stop_on_sigterm

__all__ = ["AsyncRunner", "MPCActivity", "PlantStats"]

BACKENDS = ("process", "ray")


class MPCActivity(TensorDictModuleBase):
    """The MPC, stamping the (system-wide monotonic) time of its last call into shared memory.

    The learner reads the stamps to share a small machine's cores: while some plant's MPC is planning (its
    rollouts use every core for part of each tick) the learner runs on fewer threads, and on all of them as
    soon as no MPC has planned for two ticks.
    """

    def __init__(self, mpc: TensorDictModuleBase, plants: int):
        super().__init__()
        self.mpc = mpc
        self.in_keys, self.out_keys = list(mpc.in_keys), list(mpc.out_keys)
        self.last_call = torch.full((plants,), -1e9, dtype=torch.float64).share_memory_()

    @property
    def spec(self):
        return self.mpc.spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        plant = tensordict.get(PLANT_ID_KEY, None)
        self.last_call[0 if plant is None else int(plant.reshape(-1)[0])] = time.monotonic()
        return self.mpc(tensordict)

    def planning(self, within_s: float) -> bool:
        return bool((time.monotonic() - self.last_call).min() < within_s)


class PlantStats:
    """Per-plant counts from the batches the learner receives (drops, controller steps, misses, plan times).

    Examples:
        >>> from tensordict import TensorDict
        >>> stats = PlantStats(plants=2)
        >>> batch = TensorDict({"plant_id": torch.ones(4, 1, dtype=torch.int64), "controller": torch.tensor([0, 0, 1, 1]),
        ...                     "is_init": torch.zeros(4, 1, dtype=torch.bool), "mpc_plan_ms": torch.full((4,), 40.0),
        ...                     "next": {"dropped": torch.tensor([[False], [False], [False], [True]])}}, [4])
        >>> stats.add(batch, updates_now=0)
        >>> row = stats.table(online_steps=4)[1]
        >>> row["steps"], row["mpc_steps"], row["drops"], row["mpc_drops"], row["mpc_fraction"]
        (4, 2, 1, 1, 0.5)
    """

    #: ``slipped_ticks``: ticks a simulated plant on the wall clock never ran (the machine was too busy for its
    #: time scale); 0 on a rig.
    FIELDS = ("steps", "policy_steps", "mpc_steps", "drops", "mpc_drops", "misses_policy", "misses_mpc",
              "slipped_ticks")
    #: Per-step samples kept for the percentiles: the most recent ones. A rig runs for days; a list of every
    #: step's plan time and weight staleness would grow by tens of bytes a step for as long.
    SAMPLES = 100_000

    def __init__(self, plants: int):
        self.rows = [dict.fromkeys(self.FIELDS, 0) for _ in range(plants)]
        self.plan_ms: deque[float] = deque(maxlen=self.SAMPLES)  # MPC plan times while the learner runs (p50/p95)
        self.staleness: deque[int] = deque(maxlen=self.SAMPLES)  # updates between a weights version and its use
        self.misses: list[dict] = []     # the first missed ticks: where in the run and in the episode, by whom

    def add(self, batch: TensorDictBase, updates_now: int) -> None:
        plant = int(batch[PLANT_ID_KEY].reshape(-1)[0]) if PLANT_ID_KEY in batch.keys() else 0
        row = self.rows[plant]
        by_mpc = (batch[CONTROLLER_KEY] == MPC).reshape(-1)
        dropped = batch["next", "dropped"].reshape(-1)
        missed = batch.get(("next", "deadline_missed"), torch.zeros_like(dropped)).reshape(-1)
        row["steps"] += by_mpc.numel()
        row["mpc_steps"] += int(by_mpc.sum())
        row["policy_steps"] += int((~by_mpc).sum())
        row["drops"] += int(dropped.sum())
        row["mpc_drops"] += int((dropped & by_mpc).sum())
        row["misses_policy"] += int((missed & ~by_mpc).sum())
        row["misses_mpc"] += int((missed & by_mpc).sum())
        if ("next", "slipped_ticks") in batch.keys(include_nested=True):
            row["slipped_ticks"] += int(batch["next", "slipped_ticks"].sum())
        first_step = batch["is_init"].reshape(-1)
        for i in missed.nonzero().reshape(-1).tolist()[: max(0, 200 - len(self.misses))]:
            self.misses.append(dict(plant=plant, plant_step=row["steps"] - by_mpc.numel() + i,
                                    controller="mpc" if bool(by_mpc[i]) else "policy",
                                    first_step_of_episode=bool(first_step[i]),
                                    missed_ticks=int(batch["next", "missed_ticks"].reshape(-1)[i]),
                                    mpc_plan_ms=round(float(batch["mpc_plan_ms"].reshape(-1)[i]), 2)))
        if by_mpc.any() and "mpc_plan_ms" in batch.keys():
            self.plan_ms.extend(batch["mpc_plan_ms"].reshape(-1)[by_mpc].tolist())
        if WEIGHTS_VERSION_KEY in batch.keys():
            versions = batch[WEIGHTS_VERSION_KEY].reshape(-1)[~by_mpc]
            self.staleness.extend((updates_now - versions).tolist())

    def table(self, online_steps: int) -> list[dict]:
        return [dict(online_steps=online_steps, plant=i, **row,
                     mpc_fraction=row["mpc_steps"] / max(row["steps"], 1)) for i, row in enumerate(self.rows)]


class _Publisher:
    """Publishes the newest offered weights from a thread of its own (a Ray publish waits for every plant to
    finish its batch). An offer replaces an older one still waiting; only the newest weights are worth sending."""

    def __init__(self, collector: ScaffoldedCollector, on_sent: Callable[[int], None]):
        self.collector, self.on_sent = collector, on_sent
        self.failure: list[BaseException] = []
        self._pending: tuple[int, TensorDictBase] | None = None
        self._closed = False
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._loop, name="weights-publish", daemon=True)
        self._thread.start()

    def offer(self, version: int, snapshot: TensorDictBase) -> None:
        with self._cond:
            self._pending = (version, snapshot)
            self._cond.notify()

    def _loop(self) -> None:
        while True:
            with self._cond:
                while self._pending is None and not self._closed:
                    self._cond.wait()
                if self._pending is None:  # closed, nothing left to send
                    return
                (version, snapshot), self._pending = self._pending, None
            try:
                self.collector.send(version, snapshot)
            except BaseException as err:  # a plant lost mid-publish: the run stops
                self.failure.append(err)
                return
            self.on_sent(version)

    def close(self, timeout: float) -> None:
        """Send what is pending, then stop (waits up to ``timeout`` seconds for the last publish)."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout=timeout)


def _host_and_pid(actor) -> tuple[str, int]:  # run inside a Ray actor (through __ray_call__)
    return socket.gethostname(), os.getpid()


def _worker_pids(collector: ScaffoldedCollector, backend: str) -> list[int | None]:
    """Each plant's process id, where this process can read its CPU time (``None`` for one on another node)."""
    if backend == "process":
        return [p.pid for p in getattr(collector.collector, "procs", [])]
    import ray

    actors = collector.collector.remote_collectors
    where = ray.get([actor.__ray_call__.remote(_host_and_pid) for actor in actors], timeout=60)
    return [pid if host == socket.gethostname() else None for host, pid in where]


def _cpu_seconds(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


class AsyncRunner:
    """Plants in worker processes stream batches; the learner learns beside them, capped at its UTD.

    Args:
        run: the :class:`~torchrl_mpc.trainers.OnlineRun` (learner, records, checkpoints).
        plants: one env constructor per plant (picklable, e.g. ``functools.partial``); each is built in
            its own worker process. Tag each plant's steps with :class:`~torchrl_mpc.envs.PlantTag` to get
            per-plant counts and logs.

    Keyword Args:
        mpc: the scaffold controller that takes chunks.
        schedule: the :class:`~torchrl_mpc.collectors.ChunkSchedule`; each plant ramps over its own steps.
        policy: what acts for the learner on the plants: the learner's ``plant_actor`` (default) or a
            :class:`~torchrl_mpc.modules.SafetyShield` wrapping it.
        frames_per_batch (int): steps per transfer from a plant to the learner.
        total_steps (int): online steps to reach, all plants together.
        seed (int): seeds the chunk draws (plus the step count, so a resumed run draws afresh).
        publish_every_updates (int): push the actor's weights to the plants after this many updates.
        learner_threads (int): torch threads of the learner while no MPC plans.
        learner_threads_with_mpc (int): ... while some plant's MPC plans.
        learner_nice (int): lower the learner's scheduling priority by this once the plants run (0: not).
        tick_s (float): the plants' control period in wall seconds (0.1 at 10 Hz and real time).
        plants_table: a :class:`~torchrl_mpc.persistence.MetricsTable` for per-plant rows at every evaluation.
        utd_warning (float): at every evaluation, warn when the updates per collected step since the last one
            fell below this share of the learner's ``utd`` (a learner starved by a busy machine; 0: never).
        backend (str): where the plants run: ``"process"`` (one worker process each, on this machine) or
            ``"ray"`` (one Ray actor each, on a Ray cluster; needs ``pip install torchrl_mpc[ray]``).
        ray_plant_resources (dict, optional): with ``backend="ray"``, the Ray resources each plant's actor asks
            for (``ray.remote`` options; ``{"num_cpus": 1}`` when ``None``), e.g.
            ``{"num_cpus": 1, "resources": {"rig": 1}}`` to place each plant on a node started with a ``rig``.
        ray_init_config (dict, optional): with ``backend="ray"``, ``ray.init``'s arguments when no Ray runtime is
            up in this process (``None``: ``ray.init()``, which joins ``RAY_ADDRESS`` or the cluster this node
            joined with ``ray start``, else starts a local one).
        viewer: a live view fed every batch the learner receives (``log_batch(batch)``), e.g. a
            :class:`~torchrl_mpc.evaluation.LiveView`; ``None`` (default): none. A viewer that fails is dropped
            with a message, never the run. The caller closes it.

    Examples:
        Wiring the driver to your own plants (a real rig's env factory works the same way)::

            import functools
            from torchrl_mpc.collectors import ChunkSchedule
            from torchrl_mpc.data import MixedReplayBuffer
            from torchrl_mpc.envs import PlantTag, make_env
            from torchrl_mpc.evaluation import evaluate_rotation
            from torchrl_mpc.modules import make_actor, make_allegro_mpc, make_critic
            from torchrl_mpc.objectives import EnsembleSACLoss
            from torchrl_mpc.trainers import AsyncRunner, OnlineLearner, OnlineRun

            def my_plant(i):  # one per rig; on hardware this returns your driver's TorchRL env
                return make_env("rotation", seed=i, clock="wall").append_transform(PlantTag(i))

            actor = make_actor(60, 16)
            loss = EnsembleSACLoss(actor, make_critic(60, 16), target_entropy=-16.0)
            learner = OnlineLearner(actor, loss, MixedReplayBuffer(None, offline_ratio=0.0),
                                    actor_lr=3e-4, critic_lr=3e-5, alpha_lr=1e-4, utd=8)
            eval_env = make_env("rotation", seed=10_000)
            run = OnlineRun(learner, "runs/my_rig", fingerprint={"seed": 0}, eval_every=600, checkpoint_every=600,
                            evaluate=functools.partial(evaluate_rotation, eval_env), total_steps=6000)
            AsyncRunner(run, [functools.partial(my_plant, i) for i in range(2)], mpc=make_allegro_mpc("hex45"),
                        schedule=ChunkSchedule(), frames_per_batch=10, total_steps=6000).run()
    """

    def __init__(
        self,
        run: OnlineRun,
        plants: Sequence[Callable[[], EnvBase]],
        *,
        mpc: TensorDictModuleBase,
        schedule: ChunkSchedule,
        policy: TensorDictModuleBase | None = None,
        frames_per_batch: int = 10,
        total_steps: int,
        seed: int = 0,
        publish_every_updates: int = 40,
        learner_threads: int = 2,
        learner_threads_with_mpc: int = 1,
        learner_nice: int = 0,
        tick_s: float = 0.1,
        plants_table=None,
        utd_warning: float = 0.5,
        backend: str = "process",
        ray_plant_resources: dict | None = None,
        ray_init_config: dict | None = None,
        viewer=None,
    ):
        if not plants:
            raise ValueError("AsyncRunner needs at least one plant (an env constructor per plant)")
        for name, value, low in (("frames_per_batch", frames_per_batch, 1), ("total_steps", total_steps, 1),
                                 ("publish_every_updates", publish_every_updates, 1),
                                 ("learner_threads", learner_threads, 1),
                                 ("learner_threads_with_mpc", learner_threads_with_mpc, 1),
                                 ("learner_nice", learner_nice, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}={value!r} is not allowed: it must be an integer >= {low}")
        if backend not in BACKENDS:
            raise ValueError(f"backend={backend!r} is not allowed: use one of {BACKENDS}")
        if backend != "ray" and (ray_plant_resources is not None or ray_init_config is not None):
            raise ValueError(f"ray_plant_resources and ray_init_config are for backend='ray', not {backend!r}")
        if backend == "ray":
            try:
                import ray  # noqa: F401
            except ImportError as err:
                raise ImportError("backend='ray' needs Ray: pip install 'torchrl_mpc[ray]' (or pip install ray)") from err
        self.backend = backend
        self.ray_options = dict(remote_configs=dict(ray_plant_resources or {"num_cpus": 1}),
                                ray_init_config=dict(ray_init_config or {}))
        if learner_nice > 19:
            raise ValueError(f"learner_nice={learner_nice} is not allowed: it must be in [0, 19]")
        self.run_, self.plants, self.schedule = run, list(plants), schedule
        self.policy = policy if policy is not None else run.learner.plant_actor
        self.mpc = MPCActivity(mpc, len(self.plants))
        self.frames_per_batch, self.total_steps, self.seed = frames_per_batch, total_steps, seed
        self.publish_every, self.tick_s = publish_every_updates, tick_s
        self.threads, self.threads_with_mpc, self.nice = learner_threads, learner_threads_with_mpc, learner_nice
        self.plants_table = plants_table
        if not 0.0 <= utd_warning <= 1.0:
            raise ValueError(f"utd_warning={utd_warning!r} is not allowed: it must be a share in [0, 1]")
        self.utd_warning = utd_warning
        self.viewer = viewer
        self._last_eval = (0, 0)  # (online steps, updates) at the previous evaluation
        self.stats = PlantStats(len(self.plants))  # this process's lifetime (they restart with a resume)
        self._lock = threading.Lock()  # the replay and the counters: written by the feed thread, read by the learner
        self._failure: list[BaseException] = []
        self._arrived = threading.Event()
        self._stopping = threading.Event()  # set before the runner stops the plants itself: their errors are expected

    def _row_extra(self) -> dict:
        steps = self.run_.learner.counters["online_steps"]
        if self.plants_table is not None:
            for row in self.stats.table(steps):
                self.plants_table.append(row)
        return dict(mpc_prob=1.0 - self.schedule.policy_prob(steps // len(self.plants)))  # scheduled

    def _feed(self, collector: ScaffoldedCollector) -> None:
        """Every batch a plant streams: label it, count it, store it."""
        learner = self.run_.learner
        try:
            for batch in collector:
                with self._lock:
                    self.run_.record(batch)
                    self.stats.add(batch, learner.counters["updates"])
                self._arrived.set()
                if self.viewer is not None:
                    self._view(batch)
        except BaseException as err:  # a plant process died, or a batch could not be stored
            if not self._stopping.is_set():
                self._failure.append(err)
        finally:
            self._arrived.set()

    def _view(self, batch: TensorDictBase) -> None:
        try:
            self.viewer.log_batch(batch)
        except Exception as err:  # a view is for watching: losing it must not stop the plants
            print(f"AsyncRunner: the live view failed ({type(err).__name__}: {err}); going on without it")
            self.viewer = None

    def _checkpoint(self) -> None:
        with self._lock:  # a consistent cut: no batch lands while the replay and the counters are written
            self.run_.checkpoint()

    def _evaluate(self) -> None:
        counters = self.run_.learner.counters
        t0 = time.perf_counter()
        with self._lock:
            steps = counters["online_steps"]
        self._check_utd(steps, counters["updates"])
        self.run_.evaluate(self._row_extra, at=steps)
        counters["eval_s"] += time.perf_counter() - t0

    def _check_utd(self, steps: int, updates: int) -> None:
        """Say so when the learner fell behind its UTD since the last evaluation (it never blocks the plants,
        so on a busy machine it learns less, silently otherwise)."""
        (steps0, updates0), self._last_eval = self._last_eval, (steps, updates)
        target = self.run_.learner.utd
        if steps <= steps0 or not target or not self.utd_warning or not self.run_.learner.replay.can_sample():
            return
        achieved = (updates - updates0) / (steps - steps0)
        if achieved < self.utd_warning * target:
            self.run_.learner.counters["utd_warnings"] = self.run_.learner.counters.get("utd_warnings", 0) + 1
            print(f"AsyncRunner: warning: the learner made {achieved:.2f} updates per collected step over online steps "
                  f"{steps0}-{steps} (target {target}, warning below {self.utd_warning:.0%} of it): the machine is too "
                  "busy for this UTD; expect slower learning, or lower online.utd, or free the cores")

    def run(self) -> dict:
        """Run to ``total_steps`` and return the summary (with a ``realtime`` section; also ``realtime.json``).

        Ctrl-C or SIGTERM stops the plants, commits a checkpoint and re-raises (``KeyboardInterrupt``)."""
        with stop_on_sigterm("AsyncRunner"):
            return self._run()

    def _run(self) -> dict:
        run, learner = self.run_, self.run_.learner
        counters = learner.counters
        for key in ("publishes", "learner_wait_s", "eval_s", "thread_switches"):
            counters.setdefault(key, 0)
        run.begin(self._row_extra)
        self._last_eval = (counters["online_steps"], counters["updates"])
        remaining = max(self.total_steps - counters["online_steps"], self.frames_per_batch)
        on_ray = self.backend == "ray"
        try:
            collector = self._start_plants(remaining, on_ray)
        except BaseException as err:
            if not interrupted(err):
                raise
            print("AsyncRunner: stopped while the plants were starting: nothing was collected since the last "
                  "checkpoint; rerun the same command to resume")
            raise KeyboardInterrupt("while the plants were starting") from None  # TorchRL's clean-up error is noise
        # From here on the plants run: whatever stops the learner (an error, Ctrl-C, SIGTERM) stops them too.
        publisher = None
        feeder = threading.Thread(target=self._feed, args=(collector,), name="plant-feed", daemon=True)
        try:
            learner.new_collector()
            publisher = _Publisher(collector, self._published) if on_ray else None
            processes = [("learner", os.getpid())] + [(f"plant{i}", pid) for i, pid in
                                                      enumerate(_worker_pids(collector, self.backend))]
            threads = self.threads if on_ray else self.threads_with_mpc
            torch.set_num_threads(threads)
            if self.nice:
                os.nice(self.nice)  # after the workers started (they inherit the priority at spawn)
            cpu0 = {name: None if pid is None else _cpu_seconds(pid) for name, pid in processes}
            wall0 = time.perf_counter()
            feeder.start()
            seen = counters["online_steps"]
            while True:
                failure = self._failure or (publisher.failure if publisher is not None else [])
                if failure:
                    raise RuntimeError(f"a plant stopped: {failure[0]}") from failure[0]
                with self._lock:
                    steps = counters["online_steps"]
                if steps >= self.total_steps or not feeder.is_alive():
                    break
                planning = not on_ray and self.mpc.planning(within_s=2 * self.tick_s)
                wanted = self.threads_with_mpc if planning else self.threads
                if wanted != threads:  # fewer threads while an MPC plans, all once none has for two ticks
                    threads = wanted
                    torch.set_num_threads(threads)
                    counters["thread_switches"] += 1
                if steps >= counters["next_eval"]:
                    self._evaluate()
                run.after_steps(seen, at=steps)  # snapshots (an evaluation is not due any more)
                seen = steps
                if run.checkpoint_due(steps):
                    self._checkpoint()
                if not learner.replay.can_sample() or counters["updates"] >= learner.utd * steps:
                    t0 = time.perf_counter()  # nothing to learn from yet, or at the UTD cap: wait for data
                    self._arrived.wait(timeout=0.05)
                    self._arrived.clear()
                    counters["learner_wait_s"] += time.perf_counter() - t0
                    continue
                # While the learner records a CUDA graph no other thread may use the GPU: the feeder's replay
                # writes (under the lock) wait for those few updates.
                recording = learner.recording
                with self._lock:
                    batch = learner.replay.sample()
                    if recording:
                        learner.update(batch)
                if not recording:
                    learner.update(batch)
                if counters["updates"] % self.publish_every == 0:
                    learner.sync_plant_actor()
                    if publisher is not None:  # sent by its thread: the learner goes on meanwhile
                        publisher.offer(counters["updates"], collector.snapshot(counters["updates"]))
                    else:
                        collector.publish(counters["updates"])
                        counters["publishes"] += 1
            wall = time.perf_counter() - wall0
            cpu1 = {name: None if pid is None else _cpu_seconds(pid) for name, pid in processes}
            if publisher is not None:
                publisher.close(timeout=60)  # the last weights reach the plants, then they stop
                self._stopping.set()
                _stop_after_batches_in_flight(collector)
            feeder.join(timeout=30)
            if self._failure:
                raise RuntimeError(f"a plant stopped: {self._failure[0]}") from self._failure[0]
        except BaseException as err:
            self._stop_safely(collector, feeder, err, publisher)
            raise
        cpu_share = {name: (None if cpu0[name] is None or cpu1[name] is None
                            else round((cpu1[name] - cpu0[name]) / wall, 3)) for name in cpu0}
        _shutdown(collector)
        feeder.join(timeout=10)
        if counters["online_steps"] >= counters["next_eval"]:
            self._evaluate()  # the end point of the curve
        run.checkpoint()
        realtime = self.realtime_summary(cpu_share, wall)
        write_json(run.out / "realtime.json", realtime)
        return run.finish(runner="async", realtime=realtime)

    def _start_plants(self, remaining: int, on_ray: bool) -> ScaffoldedCollector:
        """The plants' collector: one worker process (or Ray actor) per plant, started here."""
        counters = self.run_.learner.counters
        return ScaffoldedCollector(
            self.plants, self.policy, self.mpc, self.schedule, frames_per_batch=self.frames_per_batch,
            # Ray's plants run until this runner stops them (after the last publish reached them): a Ray
            # collector that has its frames stops its actors at once, a publish in flight or not.
            total_frames=2**62 if on_ray else -(-remaining // self.frames_per_batch) * self.frames_per_batch,
            seed=self.seed + counters["online_steps"], backend=self.backend, sync=False,
            # A resumed run goes on where the schedule was: each plant has run its share of the steps.
            schedule_step=counters["online_steps"] // len(self.plants), weights_version=counters["updates"],
            **(dict(backend_options=dict(self.ray_options)) if on_ray else {}),
        )

    def realtime_summary(self, cpu_share: dict, wall_s: float) -> dict:
        counters, stats = self.run_.learner.counters, self.stats
        steps = max(counters["online_steps"], 1)
        misses = counters["misses_policy"] + counters["misses_mpc"]
        plan = np.asarray(stats.plan_ms) if stats.plan_ms else np.asarray([np.nan])
        stale = np.asarray(stats.staleness) if stats.staleness else np.asarray([np.nan])
        return dict(
            time_scale=0.1 / self.tick_s, plants=len(self.plants), backend=self.backend,
            online_steps=counters["online_steps"], online_minutes=counters["online_steps"] / 600.0, wall_s=wall_s,
            deadline_miss_pct=100.0 * misses / steps,
            policy_miss_pct=100.0 * counters["misses_policy"] / max(steps - counters["mpc_steps"], 1),
            mpc_miss_pct=100.0 * counters["misses_mpc"] / max(counters["mpc_steps"], 1),
            misses_policy=counters["misses_policy"], misses_mpc=counters["misses_mpc"],
            slipped_ticks=counters["slipped_ticks"],  # > 0: the machine was too busy for the time scale
            achieved_utd=counters["updates"] / steps, target_utd=self.run_.learner.utd,
            updates=counters["updates"], publishes=counters["publishes"],
            mpc_plan_ms_p50=float(np.nanpercentile(plan, 50)), mpc_plan_ms_p95=float(np.nanpercentile(plan, 95)),
            mpc_deadline_s=getattr(self.mpc.mpc, "deadline_s", None),  # the plants' plan budget (None: fixed work)
            staleness_updates_p50=float(np.nanpercentile(stale, 50)),
            staleness_updates_p95=float(np.nanpercentile(stale, 95)),
            learner_wait_s=counters["learner_wait_s"], eval_s=counters["eval_s"], cpu_share=cpu_share,
            utd_warnings=counters.get("utd_warnings", 0), utd_warning_share=self.utd_warning,
            plants_table=stats.table(counters["online_steps"]), first_misses=stats.misses,
        )

    def _published(self, version: int) -> None:
        with self._lock:
            self.run_.learner.counters["publishes"] += 1

    def _stop_safely(self, collector: ScaffoldedCollector, feeder: threading.Thread, err: BaseException,
                     publisher: _Publisher | None = None) -> None:
        """The learner failed or a plant was lost: stop the plants (they hold their last targets), keep what was
        learned and collected."""
        disarm_sigterm()  # stopping already: a service manager's SIGTERM now ends the process, as it expects
        print(f"AsyncRunner: stopping the plants after {type(err).__name__}: {err}")
        if publisher is not None:
            publisher.close(timeout=10)  # a lost plant never takes its publish: do not wait long for it
        self._stopping.set()
        _shutdown(collector)
        if feeder.ident is not None:  # started
            feeder.join(timeout=10)
        try:
            self._checkpoint()
            print("AsyncRunner: checkpoint committed; rerun the same command to resume")
        except (NonFiniteError, CheckpointError, OSError) as save_err:
            path = Path(self.run_.out) / "replay_at_failure"
            save_buffer(self.run_.learner.replay.online_buffer, path)
            print(f"AsyncRunner: the learner could not be checkpointed ({save_err}); the online replay is in {path}")


def _stop_after_batches_in_flight(collector: ScaffoldedCollector) -> None:
    """Ask TorchRL's Ray collector to stop once the batches in flight are in: its iterator (the feed thread) then
    shuts its actors down itself, instead of racing a shutdown from here."""
    stop = getattr(collector.collector, "_stop_event", None)
    if stop is None:
        _shutdown(collector)
    else:
        stop.set()


def _shutdown(collector: ScaffoldedCollector) -> None:
    """Stop the workers and the weight-sync schemes, saying what failed: the stop goes on regardless."""
    for error in collector.shutdown():
        print(f"AsyncRunner: {error}")
