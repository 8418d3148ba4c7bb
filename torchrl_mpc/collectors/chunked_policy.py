"""A policy module that alternates two controllers by chunks: the paper's MPC guidance.

:class:`ChunkedMixturePolicy` wraps any two TensorDict policies (the learned actor and the MPC). At
the start of a chunk, per env, it draws who acts for the next ``L`` steps with the schedule's
policy probability; an episode reset (``is_init``) starts a new chunk; once ``k >= K`` the MPC is
never called again, even mid-chunk. Every step carries ``controller`` (0 policy, 1 MPC); a policy that
writes ``controller`` itself (a :class:`~torchrl_mpc.modules.SafetyShield` handing a step to its MPC) has
its own tag kept, so such steps count and are stored as the MPC's.

It is a plain policy, so TorchRL's stock ``Collector`` drives it (assigning ``collector.policy``
mid-run has no effect, so the mixing has to live inside the policy), and chunks span batch
boundaries. Only the rows each controller owns are passed to it, with ``env_id`` set so a stateful
controller (the MPC's warm start) keeps one state per env; a new MPC chunk is passed
``is_init=True`` so the MPC starts it from its prior instead of a plan that is a chunk old.
The schedule state (step counter, per-env chunks, random generator) is in ``state_dict`` as extra
state, so publishing the learner's weights to a collector's workers sends the actor's parameters only.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_mpc.collectors.schedule import ChunkSchedule, mpc_share
from torchrl_mpc.keys import CONTROLLER_KEY, MPC, POLICY, WEIGHTS_VERSION_KEY

__all__ = ["ChunkedMixturePolicy"]


class ChunkedMixturePolicy(TensorDictModuleBase):
    """Run ``policy`` or ``mpc`` per env, in chunks, with a ramping policy probability.

    Args:
        policy: the learned policy (any TensorDict module writing ``action``).
        mpc: the scaffold controller (same action space).
        schedule: a :class:`ChunkSchedule`.

    Keyword Args:
        spec: output spec (``action`` at least); ``controller`` is added. Giving it lets a
            collector skip its probing call (which would otherwise plan with the MPC).
        seed: seeds the chunk draws.
        action_key, is_init_key: tensordict keys.
        env_id_key: where each controller is told which env a row belongs to (default: the MPC's own
            ``env_id_key`` when it has one, else ``"env_id"``).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> zeros = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"], ["action"])
        >>> ones = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 2), ["observation"], ["action"])
        >>> mix = ChunkedMixturePolicy(zeros, ones, ChunkSchedule(p0=0.0, ramp_steps=10, chunk_length=4), seed=0)
        >>> td = mix(TensorDict({"observation": torch.zeros(3, 5)}, [3]))
        >>> td["controller"].shape, int(mix.steps)
        (torch.Size([3]), 3)
    """

    _STATE = ("steps", "controller_steps", "chunk_controller", "chunk_remaining")  # the schedule's counters

    def __init__(
        self,
        policy: TensorDictModuleBase,
        mpc: TensorDictModuleBase,
        schedule: ChunkSchedule,
        *,
        spec: Composite | None = None,
        seed: int | None = None,
        action_key="action",
        is_init_key="is_init",
        env_id_key=None,
    ):
        super().__init__()
        self.policy, self.mpc, self.schedule = policy, mpc, schedule
        self.action_key, self.is_init_key = action_key, is_init_key
        self.env_id_key = getattr(mpc, "env_id_key", "env_id") if env_id_key is None else env_id_key
        self.in_keys = list(dict.fromkeys(list(policy.in_keys) + list(mpc.in_keys)))
        self.out_keys = list(dict.fromkeys(list(policy.out_keys) + list(mpc.out_keys)
                                           + [CONTROLLER_KEY, WEIGHTS_VERSION_KEY]))
        if spec is not None:
            spec = spec.clone()
            spec[CONTROLLER_KEY] = Bounded(POLICY, MPC, shape=(), dtype=torch.int64)
            spec[WEIGHTS_VERSION_KEY] = Unbounded((), dtype=torch.int64)
        self._spec = spec
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)
        # The schedule state is extra state, not buffers: a collector publishes a policy's parameters and
        # buffers to its workers, and the learner's copy of these counters must never overwrite the
        # workers' own (each plant ramps over its own steps). ``state_dict`` still carries them.
        self.steps = torch.zeros((), dtype=torch.int64)
        self.controller_steps = torch.zeros(2, dtype=torch.int64)  # steps run by POLICY, MPC
        # Per-env chunk state, resized to the batch on the first call.
        self.chunk_controller = torch.zeros(1, dtype=torch.int64)
        self.chunk_remaining = torch.zeros(1, dtype=torch.int64)
        # A buffer, so it travels with the published weights: a learner sets it to its update count
        # before publishing, and every step records which weights it acted with (weight staleness).
        self.register_buffer("weights_version", torch.zeros((), dtype=torch.int64))

    @property
    def spec(self):
        return self._spec

    # -- schedule state ----------------------------------------------------------------------
    # A torch.Generator pickles its state as a temporary tensor, which torch.multiprocessing shares by file
    # descriptor and which is freed before a collector's worker reads it: send the state as bytes instead.
    # The counters go as lists too: a pickled tensor would be shared memory, and several plants' workers
    # would then count into one tensor (racing), instead of each keeping its own schedule.
    def __getstate__(self):
        state = self.__dict__.copy()
        state["generator"] = self.generator.get_state().numpy().tobytes()
        for key in self._STATE:
            state[key] = state[key].tolist()
        return state

    def __setstate__(self, state):
        generator = torch.Generator()
        generator.set_state(torch.frombuffer(bytearray(state.pop("generator")), dtype=torch.uint8))
        for key in self._STATE:
            state[key] = torch.tensor(state[key], dtype=torch.int64)
        self.__dict__.update(state)
        self.generator = generator

    def get_extra_state(self):
        return {"generator": self.generator.get_state(), **{k: getattr(self, k).clone() for k in self._STATE}}

    def set_extra_state(self, state):
        self.generator.set_state(state["generator"])
        for key in self._STATE:
            if key in state:
                setattr(self, key, state[key].clone())

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Checkpoints written before the counters became extra state hold them as buffers.
        legacy = {k: state_dict.pop(prefix + k) for k in self._STATE if prefix + k in state_dict}
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        for key, value in legacy.items():
            setattr(self, key, value.clone())

    @staticmethod
    def _zeros(n: int, like: torch.Tensor) -> torch.Tensor:
        return torch.zeros((n, *like.shape[1:]), dtype=like.dtype, device=like.device)

    @property
    def mpc_fraction(self) -> float:
        """Current probability that a new chunk goes to the MPC (the schedule's, not the measured share)."""
        return 1.0 - self.schedule.policy_prob(int(self.steps))

    @property
    def measured_mpc_fraction(self) -> float:
        """Share of the steps so far that the MPC actually ran (0 before any step)."""
        return mpc_share(self.controller_steps)

    # -- acting -------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1)
        n = flat.shape[0]
        if self.chunk_remaining.numel() != n:
            self.chunk_remaining = torch.zeros(n, dtype=torch.int64)
            self.chunk_controller = torch.zeros(n, dtype=torch.int64)
        is_init = flat.get(self.is_init_key, None)
        is_init = torch.zeros(n, dtype=torch.bool) if is_init is None else is_init.reshape(n, -1).any(-1).cpu()
        step = int(self.steps)
        new_chunk = is_init | (self.chunk_remaining <= 0)
        draws = torch.rand(n, generator=self.generator)
        drawn = torch.where(draws < self.schedule.policy_prob(step), POLICY, MPC)
        self.chunk_controller = torch.where(new_chunk, drawn, self.chunk_controller)
        self.chunk_remaining = torch.where(new_chunk, self.schedule.chunk_length, self.chunk_remaining)
        if self.schedule.mpc_done(step):
            self.chunk_controller = torch.full_like(self.chunk_controller, POLICY)
        controller = self.chunk_controller.clone()
        self.chunk_remaining -= 1
        self.steps += n

        inputs = set(flat.keys(include_nested=True, leaves_only=True))
        out = flat.clone(False)
        fresh = set()  # outputs get new tensors: writing into an input's tensor would alter old steps
        for who, module in ((POLICY, self.policy), (MPC, self.mpc)):
            rows = (controller == who).nonzero().squeeze(-1)
            if rows.numel() == 0:
                continue
            sub = flat[rows].clone(False)
            sub.set(self.env_id_key, rows)
            if who == MPC:
                sub.set(self.is_init_key, (new_chunk | is_init)[rows].reshape(-1, 1))
            sub = module(sub)
            written = set(module.out_keys)
            if who == POLICY and CONTROLLER_KEY in written:
                # A policy that hands steps to the MPC itself (a SafetyShield) says who acted on its rows.
                controller[rows] = sub.get(CONTROLLER_KEY).reshape(-1).to(controller.dtype).cpu()
            for key in sub.keys(include_nested=True, leaves_only=True):
                if key == self.env_id_key or (key in inputs and key not in written):
                    # Inputs pass through untouched. An output the collector already carries in the input
                    # (its buffers hold every spec key) is still this step's output.
                    continue
                value = sub.get(key)
                if key not in fresh:
                    out.set(key, self._zeros(n, value))
                    fresh.add(key)
                out.get(key)[rows] = value
        # Keys only one controller writes (e.g. MPC diagnostics) exist on every step, zero elsewhere,
        # so that consecutive steps stack.
        if self._spec is not None:
            for key, leaf in self._spec.items(include_nested=True, leaves_only=True):
                if key not in (CONTROLLER_KEY, WEIGHTS_VERSION_KEY) and key not in fresh:
                    out.set(key, torch.zeros((n, *leaf.shape), dtype=leaf.dtype, device=flat.device))
        self.controller_steps += torch.bincount(controller, minlength=2)
        out.set(CONTROLLER_KEY, controller.to(flat.device))
        out.set(WEIGHTS_VERSION_KEY, self.weights_version.expand(n).clone().to(flat.device))
        tensordict.update(out.reshape(batch_shape))
        return tensordict
