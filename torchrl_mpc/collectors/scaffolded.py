"""MPC-guided collection in one line: TorchRL's ``Collector`` driving a :class:`ChunkedMixturePolicy`.

:class:`ScaffoldedCollector` builds the chunked mixture of the learned policy and the MPC (its output
spec inferred from one call of the learned policy on the env's fake tensordict, so the MPC never plans
during construction), hands it to TorchRL's ``Collector`` with any backend TorchRL offers (in-process,
``backend="process"`` with one worker per plant, ``backend="ray"``), and reports the measured share of
steps the MPC ran, over every batch it yielded. It is a thin wrapper: iteration, ``shutdown``,
``update_policy_weights_`` and everything else go to the TorchRL collector (``.collector``).

With worker processes, weights travel by TorchRL's ``SharedMemWeightSyncScheme(atomic=True)``: a
worker acts with one complete version of the learned weights and sees a new one only after
:meth:`publish` (or ``update_policy_weights_``), never a half-written optimiser step. Only the
learned policy's parameters travel, with a version number that every step records
(``weights_version``); the schedule's counters stay each worker's own.

With ``backend="ray"`` each plant is a Ray actor (on any node of the cluster) and weights travel by TorchRL's
``RayWeightSyncScheme``: an actor applies a publish between two of its batches (its tasks run one at a time),
so a batch is acted with one whole version of the weights too. A publish waits until every plant took it
(up to one batch); :meth:`snapshot` and :meth:`send` let a driver publish from another thread. Each actor is
named ``plant<i>`` in Ray's logs. The specs the mixture needs are read from plant 0's env by a Ray task with
that plant's resources: a rig's env is only ever built where the rig is, never in the learner's process.

With several plants (a list of env constructors and a process or Ray backend) each worker holds its
own copy of the mixture, so each plant's schedule ramps over its own steps.
"""
from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.weight_update import RayWeightSyncScheme, SharedMemWeightSyncScheme

from torchrl_mpc.collectors.chunked_policy import ChunkedMixturePolicy
from torchrl_mpc.collectors.schedule import ChunkSchedule, mpc_share
from torchrl_mpc.keys import CONTROLLER_KEY, POLICY, WEIGHTS_VERSION_KEY

__all__ = ["PlantCollector", "ScaffoldedCollector", "mixture_spec"]


def _output_leaves(module: TensorDictModuleBase, env: EnvBase) -> dict:
    """``{key: spec}`` of what ``module`` writes: its ``spec`` where that covers its ``out_keys``; for a wrapper
    whose spec covers only its own outputs (a :class:`~torchrl_mpc.modules.SafetyShield`: the MPC's and the
    shield's keys) the wrapped ``.policy``'s outputs are added; anything else is probed with one call."""
    spec = getattr(module, "spec", None)
    leaves = dict(spec.items(include_nested=True, leaves_only=True)) if isinstance(spec, Composite) else {}
    complete = bool(leaves) and all(leaf is not None for leaf in leaves.values())
    if complete and all(key in leaves for key in module.out_keys):
        return leaves
    inner = getattr(module, "policy", None)
    if complete and isinstance(inner, TensorDictModuleBase):
        return {**_output_leaves(inner, env), **leaves}
    with torch.no_grad(), torch.random.fork_rng():  # probing must not move the run's random stream
        out = module(env.fake_tensordict().clone())
    return {key: Unbounded(out.get(key).shape, dtype=out.get(key).dtype)
            for key in module.out_keys if key in out.keys(include_nested=True)}


def mixture_spec(policy: TensorDictModuleBase, mpc: TensorDictModuleBase, env: EnvBase) -> Composite:
    """Output spec of a chunked mixture: the policy's outputs and the MPC's (from their ``spec`` where it is
    complete, else from one call on ``env.fake_tensordict()``, so an MPC with a spec never plans here),
    ``action`` from the env."""
    specs = {**_output_leaves(mpc, env), **_output_leaves(policy, env)}
    specs["action"] = env.action_spec.clone()
    return Composite(specs)


class PlantCollector(Collector):
    """TorchRL's ``Collector`` as one plant's Ray actor, named ``plant<i>`` in Ray's logs.

    Ray prefixes an actor's output with its ``repr``; the stock collector's spans dozens of lines.
    """

    def __repr__(self) -> str:
        return f"plant{getattr(self, 'worker_idx', '?')}"


class _WeightsOnly(TensorDictModuleBase):
    """The acting policy as TorchRL's Ray weight sync sees it: its parameters and buffers, no extra state.

    The Ray scheme sends a module's ``get_extra_state()`` with its weights and applies it on the worker; for a
    :class:`ChunkedMixturePolicy` that is the schedule (step counter, chunks, random generator), so every
    publish would reset each plant's schedule to the learner's unused copy. The scheme looks at the top module
    only: behind this wrapper the mixture's schedule stays each plant's own.
    """

    def __init__(self, module: TensorDictModuleBase):
        super().__init__()
        self.module = module
        self.in_keys, self.out_keys = list(module.in_keys), list(module.out_keys)

    @property
    def spec(self):
        return getattr(self.module, "spec", None)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.module(tensordict)


class _EnvSpecs:
    """What :func:`mixture_spec` reads of an env (its fake tensordict and action spec), brought back from a Ray task."""

    def __init__(self, fake: TensorDictBase, action_spec):
        self._fake, self.action_spec = fake, action_spec

    def fake_tensordict(self) -> TensorDictBase:
        return self._fake.clone()


def _env_specs(make_env: Callable[[], EnvBase]) -> tuple[TensorDictBase, Any]:
    env = make_env()
    try:
        return env.fake_tensordict(), env.action_spec.clone()
    finally:
        env.close()


def _specs_on_ray(make_env: Callable[[], EnvBase], remote_configs, ray_init_config: dict) -> _EnvSpecs:
    """Plant 0's specs, read by a Ray task with plant 0's resources (so on a node that can build it)."""
    import ray

    if not ray.is_initialized():
        ray.init(**ray_init_config)
    for config in remote_configs if isinstance(remote_configs, Sequence) else [remote_configs]:
        _refuse_unplaceable(config, ray.cluster_resources())
    config = dict(remote_configs[0] if isinstance(remote_configs, Sequence) else remote_configs)
    task = ray.remote(_env_specs).options(**{k: v for k, v in config.items() if k != "concurrency_groups"})
    return _EnvSpecs(*ray.get(task.remote(make_env)))


def _refuse_unplaceable(config: dict, cluster: dict) -> None:
    """Fail now, naming them, when a plant asks for resources the whole cluster lacks (Ray would wait forever)."""
    wanted = dict(config.get("resources") or {})
    for option, name in (("num_cpus", "CPU"), ("num_gpus", "GPU")):
        if config.get(option):
            wanted[name] = config[option]
    missing = {name: amount for name, amount in wanted.items() if cluster.get(name, 0) < amount}
    if missing:
        raise ValueError(f"a plant asks for Ray resources {missing} that no node of the cluster has (the cluster has "
                         f"{ {k: v for k, v in cluster.items() if not k.startswith('node:')} }): start a node with them "
                         "(ray start --resources=...) or change the plants' resources")


class ScaffoldedCollector:
    """A TorchRL collector whose policy is the learned ``policy`` and the ``mpc`` alternating by chunks.

    Args:
        create_env_fn: an env, an env constructor, or (with ``backend``) a list of constructors, one per plant.
        policy: the learned policy (a TensorDict module writing ``action``).
        mpc: the scaffold controller (e.g. :class:`~torchrl_mpc.modules.MPCPolicy`), or ``None`` for the
            learned policy alone (the ablations without guidance: every step is the policy's).
        schedule: a :class:`ChunkSchedule` (policy probability ramp and chunk length); ``None`` with ``mpc=None``.

    Keyword Args:
        frames_per_batch (int): steps per yielded batch (per worker with several plants).
        total_frames (int): steps to collect in all; ``-1`` runs until shutdown. Defaults to ``-1``.
        seed (int, optional): seeds the chunk draws.
        schedule_step (int): steps each plant's schedule has already run (a resumed run). Defaults to ``0``.
        weights_version (int): version number of the policy's current weights. Defaults to ``0``.
        backend, num_collectors, sync: TorchRL's ``Collector`` backend selection (``None``: in-process).
        **collector_kwargs: passed on to ``torchrl.collectors.Collector``; with ``backend="ray"``,
            ``backend_options`` go to TorchRL's ``RayCollector`` (``remote_configs``: each plant's Ray resources,
            ``{"num_cpus": 1}`` unless given; ``ray_init_config``: ``ray.init``'s arguments when no Ray runtime
            is up yet, ``{}`` unless given: ``RAY_ADDRESS`` or the cluster this node joined, else a local one).

    Examples:
        >>> from torchrl_mpc.envs import make_env
        >>> from torchrl_mpc.modules import make_actor, make_allegro_mpc
        >>> env = make_env("rotation", gap="nominal", seed=0)
        >>> mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
        >>> collector = ScaffoldedCollector(env, make_actor(60, 16, num_cells=(32,)), mpc,
        ...                                 ChunkSchedule(p0=0.5, ramp_steps=100, chunk_length=5),
        ...                                 frames_per_batch=20, total_frames=40, seed=0)
        >>> batches = [batch for batch in collector]
        >>> [b["controller"].shape for b in batches], 0.0 <= collector.mpc_fraction <= 1.0
        ([torch.Size([20]), torch.Size([20])], True)
        >>> collector.shutdown()  # what failed to stop: nothing
        []
    """

    def __init__(
        self,
        create_env_fn: EnvBase | Callable[[], EnvBase] | Sequence[Callable[[], EnvBase]],
        policy: TensorDictModuleBase,
        mpc: TensorDictModuleBase | None,
        schedule: ChunkSchedule | None,
        *,
        frames_per_batch: int,
        total_frames: int = -1,
        seed: int | None = None,
        backend: str | None = None,
        num_collectors: int | None = None,
        sync: bool | None = None,
        schedule_step: int = 0,
        weights_version: int = 0,
        **collector_kwargs: Any,
    ):
        if mpc is not None and not isinstance(schedule, ChunkSchedule):
            raise TypeError(f"schedule must be a ChunkSchedule, got {type(schedule).__name__}")
        if mpc is None and schedule is not None:
            raise ValueError("a schedule without an MPC: pass mpc (the scaffold) or schedule=None for the policy alone")
        several = isinstance(create_env_fn, Sequence)
        if several and backend is None:
            raise ValueError("several env constructors (plants) need a backend: backend='process' or 'ray'")
        if backend == "ray":
            collector_kwargs.setdefault("weight_sync_schemes", {"policy": RayWeightSyncScheme()})
            options = dict(collector_kwargs.pop("backend_options", None) or {})
            options.setdefault("collector_class", PlantCollector)
            # TorchRL's default asks each actor for 2 GiB and a fifth of a GPU: a plant needs a core.
            options.setdefault("remote_configs", {"num_cpus": 1})
            options.setdefault("ray_init_config", {})
            collector_kwargs["backend_options"] = options
        if mpc is None:
            self.policy = policy
        else:
            probe = create_env_fn[0] if several else create_env_fn
            if backend == "ray" and not isinstance(probe, EnvBase):
                # Where the plant's resources are (a rig's node): its env may not be buildable here.
                env = _specs_on_ray(probe, options["remote_configs"], options["ray_init_config"])
            else:
                env = probe if isinstance(probe, EnvBase) else probe()
            spec = mixture_spec(policy, mpc, env)
            if env is not probe and isinstance(env, EnvBase):
                env.close()
            self.policy = ChunkedMixturePolicy(policy, mpc, schedule, spec=spec, seed=seed)
            self.policy.steps.fill_(int(schedule_step))  # before the workers get their copies
            self.policy.weights_version.fill_(int(weights_version))
        self.mixture = self.policy if mpc is not None else None
        self._weights_version = int(weights_version)
        selector = {k: v for k, v in dict(backend=backend, num_collectors=num_collectors, sync=sync).items()
                    if v is not None}
        if backend == "process":
            collector_kwargs.setdefault("weight_sync_schemes", {"policy": SharedMemWeightSyncScheme(atomic=True)})
        self._create_env_fn, self._frames_per_batch = create_env_fn, frames_per_batch
        self._collector_kwargs = dict(selector, **collector_kwargs)
        self._acting = _WeightsOnly(self.policy) if backend == "ray" else self.policy  # what TorchRL runs
        self.controller_steps = torch.zeros(2, dtype=torch.int64)  # POLICY, MPC steps in the yielded batches
        try:
            self.collector = Collector(create_env_fn, self._acting, frames_per_batch=frames_per_batch,
                                       total_frames=total_frames, **self._collector_kwargs)
            if backend == "ray":
                # TorchRL connects a Ray scheme on the first publish; doing it now sends the initial weights before
                # any plant acts (and the plants start from the learner's weights, not their pickled copy's).
                self.collector.update_policy_weights_()
        except BaseException:
            # A start that failed (a plant that cannot be built, a Ctrl-C while the workers spawn) would leave the
            # workers and the schemes made above to the interpreter's exit.
            errors = self.shutdown()
            if errors:
                print(f"ScaffoldedCollector: while giving up the failed start: {'; '.join(errors)}", file=sys.stderr)
            raise

    def restart(self, total_frames: int = -1) -> None:
        """Start over from a fresh episode for ``total_frames`` more steps (``-1``: until the caller stops
        iterating), with the same mixture (its schedule and chunk draws go on where they were): a lockstep
        runner's checkpoint is such a stop point. In-process collectors only; keep ``total_frames=-1`` to go on
        with the same env afterwards (TorchRL's collector closes its env once it has collected its total)."""
        if isinstance(self._create_env_fn, Sequence) or self._collector_kwargs.get("backend"):
            raise RuntimeError("restart() is for an in-process collector; shut a worker-backed one down instead")
        self.collector.shutdown(close_env=False)  # the env goes on with the next collector
        self.collector = Collector(self._create_env_fn, self.policy, frames_per_batch=self._frames_per_batch,
                                   total_frames=total_frames, **self._collector_kwargs)

    def __iter__(self):
        for batch in self.collector:
            self.count(batch)
            yield batch

    def publish(self, version: int, weights: TensorDictBase | None = None) -> None:
        """Send the learned policy's weights (``weights``, or the policy's own current ones) to the plants.

        ``version`` (e.g. the learner's update count) must grow with every publish; it is recorded by
        every step acted with these weights. Weights whose entries or shapes differ from the policy's
        are refused before anything is sent, as is a version that is not newer than the last one.
        """
        version = int(version)
        last = self.weights_version
        if version <= last:
            raise ValueError(f"weights version {version} is not newer than the published version {last}: "
                             "refusing stale weights")
        if weights is not None:
            own = TensorDict.from_module(self.learned_policy)
            mine = {k: v.shape for k, v in own.items(True, True)}
            theirs = {k: v.shape for k, v in weights.items(True, True)}
            if mine != theirs:
                diff = sorted(str(k) for k in set(mine) ^ set(theirs)) or sorted(
                    str(k) for k in mine if mine[k] != theirs[k])
                raise ValueError(f"refusing incompatible weights: they differ from the policy's at {diff[:5]}")
            with torch.no_grad():
                own.update_(weights)
        self._weights_version = version
        if self.mixture is not None:  # every step records the version it acted with
            self.mixture.weights_version.fill_(version)
        self.collector.update_policy_weights_()

    def snapshot(self, version: int) -> TensorDictBase:
        """A copy of what :meth:`publish` would send now (the acting policy's parameters and buffers), stamped
        with ``version``: take it between two learner updates, :meth:`send` it from another thread."""
        weights = TensorDict.from_module(self._acting).data.clone()
        if self.mixture is not None:
            key = ("module", WEIGHTS_VERSION_KEY) if self._acting is not self.policy else WEIGHTS_VERSION_KEY
            weights.set(key, torch.tensor(int(version), dtype=torch.int64))
        return weights

    def send(self, version: int, snapshot: TensorDictBase) -> None:
        """Publish a :meth:`snapshot` (it blocks until every plant took it, up to one batch with Ray): the
        policy itself may be changing meanwhile. A version that is not newer than the last one is refused."""
        version = int(version)
        if version <= self.weights_version:
            raise ValueError(f"weights version {version} is not newer than the published version "
                             f"{self.weights_version}: refusing stale weights")
        self._weights_version = version
        self.collector.update_policy_weights_(snapshot)

    @property
    def weights_version(self) -> int:
        """The version of the last published weights (the constructor's ``weights_version`` before any)."""
        return self._weights_version

    @property
    def learned_policy(self) -> TensorDictModuleBase:
        """The learned policy (the mixture's policy side; the policy itself without an MPC)."""
        return self.mixture.policy if self.mixture is not None else self.policy

    def count(self, batch: TensorDictBase) -> None:
        """Add a batch's steps per controller to :attr:`controller_steps` (done by ``__iter__``); a batch without
        ``controller`` (the policy alone) counts as the policy's."""
        controller = batch.get(CONTROLLER_KEY, None)
        if controller is None:
            self.controller_steps[POLICY] += batch.numel()
            return
        self.controller_steps += torch.bincount(controller.reshape(-1).cpu(), minlength=2)[:2]

    @property
    def mpc_fraction(self) -> float:
        """Measured share of the collected steps that the MPC ran (0 before any batch)."""
        return mpc_share(self.controller_steps)

    @property
    def policy_steps(self) -> int:
        return int(self.controller_steps[POLICY])

    def shutdown(self, *args, **kwargs) -> list[str]:
        """Stop the workers (TorchRL's ``shutdown(*args, **kwargs)``), then the weight-sync schemes: left to the
        interpreter's exit, a scheme's ``__del__`` waits on a queue whose feeder thread is gone, and the process
        never exits. Each step runs even if the one before failed (a dead worker can make the first fail); returns
        what failed, one line each (empty: all stopped; the class's example shows one).
        """
        errors = []
        started = self.__dict__.get("collector")
        if started is not None:
            try:
                started.shutdown(*args, **kwargs)
            except Exception as err:  # noqa: BLE001 - the schemes must still be stopped
                errors.append(f"collector shutdown: {err!r}")
        # The schemes made here, and any TorchRL made itself (once each: a scheme is shut down once).
        schemes = [*((self.__dict__.get("_collector_kwargs") or {}).get("weight_sync_schemes") or {}).items(),
                   *(getattr(started, "_weight_sync_schemes", None) or {}).items()]
        schemes = [(name, scheme) for i, (name, scheme) in enumerate(schemes)
                   if all(scheme is not other for _, other in schemes[:i])]
        for name, scheme in schemes:
            try:
                scheme.shutdown()
            except Exception as err:  # noqa: BLE001
                errors.append(f"weight-sync scheme {name!r} shutdown: {err!r}")
        return errors

    def __getattr__(self, name: str):
        if name in ("collector", "policy", "mixture", "controller_steps", "_create_env_fn", "_collector_kwargs",
                    "_weights_version", "_acting"):
            # not yet set: construction failed
            raise AttributeError(name)
        return getattr(self.collector, name)
