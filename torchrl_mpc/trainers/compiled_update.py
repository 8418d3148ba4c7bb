"""The learner's update as step functions a GPU can run fast: compiled, captured as CUDA graphs, no host syncs.

LeanRL's recipe for SAC on a GPU (https://github.com/pytorch-labs/LeanRL): the update as functions of fixed-shape
tensors that never wait for the device (no ``.item()``, no host-side random draw, no host-to-device copy),
optionally ``torch.compile``'d, then recorded once as a CUDA graph (``tensordict.nn.CudaGraphModule``) and replayed,
so that the few hundred small kernels of one update cost one launch; Adam ``capturable`` (its step counter on the
device). LeanRL evaluates its critics with ``tensordict.from_modules`` + ``vmap``; here the ensemble already is one
batched matmul per layer (:class:`~torchrl_mpc.modules.EnsembleMLP`), which a graph records as it is, and the
losses draw their target members on the device (:meth:`EnsembleCriticLoss._draw_members
<torchrl_mpc.objectives.EnsembleCriticLoss._draw_members>`).

:class:`CompiledUpdate` holds the two steps of the learner's update (REDQ's schedule, as
:meth:`OnlineLearner.update <torchrl_mpc.trainers.OnlineLearner.update>` runs it eagerly):

- :meth:`~CompiledUpdate.critic`: the critics' loss, backward, their Adam step and the Polyak update of the targets;
- :meth:`~CompiledUpdate.actor`: the actor's and the temperature's losses, one backward, the temperature's Adam
  step. The actor's own Adam step is the caller's, after it, outside any graph: its learning rate follows the
  warm-up schedule, a Python float that a captured graph would freeze (a tensor learning rate would make the
  optimiser's saved state device-bound; checkpoints stay plain, loadable on any machine).

Each returns a TensorDict of detached 0-dim losses, on the device: reading one (``float``) waits for the device,
so read them once in a while, not per update.

Without CUDA graphs and without compilation the steps run as written (what a CPU test can check: they do what
the eager update does). CUDA graphs need a CUDA device and are refused elsewhere. The GPU path is checked by
``scripts/gpu_check.sh`` on a machine with CUDA (its tests and ``benchmarks/learner.py --device cuda``).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mpc.modules import make_actor, make_critic
    >>> from torchrl_mpc.objectives import EnsembleSACLoss
    >>> actor = make_actor(4, 2, num_cells=(16,))
    >>> loss = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(16,), ensemble_size=4), target_entropy=-2.0)
    >>> optimizers = dict(actor=torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4),
    ...                   critic=torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-5),
    ...                   alpha=torch.optim.Adam([loss.log_alpha], lr=1e-4))
    >>> steps = CompiledUpdate(loss, optimizers)  # neither compiled nor captured: the steps as written
    >>> batch = TensorDict({"observation": torch.randn(8, 4), "action": torch.rand(8, 2) * 2 - 1,
    ...                     "next": {"observation": torch.randn(8, 4), "reward": torch.randn(8, 1),
    ...                              "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
    >>> sorted(steps.critic(batch).keys()), sorted(steps.actor(batch).keys())
    (['loss_qvalue'], ['alpha', 'loss_actor', 'loss_alpha'])
    >>> optimizers["actor"].step()  # the caller's, after actor(): its learning rate may follow a schedule
    >>> try:
    ...     CompiledUpdate(loss, optimizers, cudagraphs=True, device="cpu")
    ... except ValueError as error:
    ...     print(str(error).split(":")[0])
    cudagraphs=True records the update as CUDA graphs
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["CompiledUpdate", "check_cudagraphs_device"]


def check_cudagraphs_device(cudagraphs: bool, device: torch.device | str) -> None:
    """Refuse CUDA graphs on a device that is not CUDA (or a machine without CUDA), naming what is allowed."""
    device = torch.device(device)
    if not cudagraphs:
        return
    if device.type != "cuda":
        raise ValueError(f"cudagraphs=True records the update as CUDA graphs: it needs a CUDA learner device, got "
                         f"device={str(device)!r}; use cudagraphs=False on {device.type} (compile_update=True "
                         "compiles the update without graphs)")
    if not torch.cuda.is_available():
        raise ValueError(f"cudagraphs=True with device={str(device)!r}, but this machine has no usable CUDA device "
                         f"(torch {torch.__version__}, torch.cuda.is_available() is False)")


class CompiledUpdate:
    """The critic step and the actor step of the online update, optionally compiled and recorded as CUDA graphs.

    Args:
        loss: the :class:`~torchrl_mpc.objectives.EnsembleSACLoss` (on the learner's device).
        optimizers (mapping): ``"critic"`` and ``"alpha"`` (stepped inside the steps) and ``"actor"`` (whose
            gradients :meth:`actor` computes; the caller steps it). On CUDA graphs, those stepped inside must be
            ``capturable`` (``torch.optim.Adam(..., capturable=True)``), unless compiled (the compiler handles it,
            as in LeanRL).

    Keyword Args:
        compile (bool): ``torch.compile`` both steps (TorchInductor, default mode; the first calls compile).
            Defaults to ``False``.
        cudagraphs (bool): record each step as a CUDA graph on its first calls (``tensordict.nn.CudaGraphModule``:
            a few eager calls on a side stream, one capture, then replays) and replay it after. Needs a CUDA
            ``device``. Every batch must then have the same batch size and keys. Defaults to ``False``.
        device: the learner's device. Defaults to ``"cpu"``.
    """

    def __init__(self, loss, optimizers: Mapping[str, torch.optim.Optimizer], *, compile: bool = False,
                 cudagraphs: bool = False, device: torch.device | str = "cpu"):
        for name, value in dict(compile=compile, cudagraphs=cudagraphs).items():
            if not isinstance(value, bool):
                raise ValueError(f"{name}={value!r} is not allowed: it must be True or False")
        missing = [name for name in ("actor", "critic", "alpha") if name not in optimizers]
        if missing:
            raise ValueError(f"CompiledUpdate needs the optimizers {missing}; got {sorted(optimizers)}")
        self.device = torch.device(device)
        check_cudagraphs_device(cudagraphs, self.device)
        self.loss, self.optimizers = loss, dict(optimizers)
        self.compile, self.cudagraphs = compile, cudagraphs
        # The entries the losses read: a graph copies exactly these into its input buffers at every replay.
        self.keys = list(loss.in_keys)
        self.reset()

    def reset(self) -> None:
        """Forget the compiled and recorded steps; the next calls compile and record them again.

        Call it after the optimisers' state was replaced (``load_state_dict``, e.g. a checkpoint restore): a graph
        replays on the addresses of the tensors it was recorded with.
        """
        critic_core, actor_core = self._critic_core, self._actor_core
        if self.compile:
            critic_core, actor_core = torch.compile(critic_core), torch.compile(actor_core)

        def critic(batch: TensorDictBase) -> TensorDictBase:
            out = critic_core(batch)
            # Outside the compiled region (as LeanRL does): a foreach lerp on ``.data``, one kernel per list.
            self.loss.update_target_params()
            return out

        actor = actor_core
        if self.cudagraphs:
            from tensordict.nn import CudaGraphModule

            # A compiled step needs its compiling calls done before the capture.
            self._warmup = 3 if self.compile else 2
            critic = CudaGraphModule(critic, warmup=self._warmup, in_keys=[], out_keys=[], device=self.device)
            actor = CudaGraphModule(actor, warmup=self._warmup, in_keys=[], out_keys=[], device=self.device)
        self._critic, self._actor = critic, actor

    @property
    def recording(self) -> bool:
        """Whether a step is still to be recorded (its next calls warm up or capture a CUDA graph). While a graph
        is captured no other thread may use the GPU (CUDA forbids it): callers with other GPU work in flight,
        such as :class:`~torchrl_mpc.trainers.AsyncRunner`'s replay writes, hold it back meanwhile."""
        return self.cudagraphs and any(step.counter < self._warmup for step in (self._critic, self._actor))

    def _critic_core(self, batch: TensorDictBase) -> TensorDictBase:
        optimizer = self.optimizers["critic"]
        optimizer.zero_grad(set_to_none=True)
        loss_q, _ = self.loss.qvalue_loss(batch)
        loss_q.backward()
        optimizer.step()
        return TensorDict(loss_qvalue=loss_q.detach())

    def _actor_core(self, batch: TensorDictBase) -> TensorDictBase:
        actor_optimizer, alpha_optimizer = self.optimizers["actor"], self.optimizers["alpha"]
        actor_optimizer.zero_grad(set_to_none=True)
        alpha_optimizer.zero_grad(set_to_none=True)
        loss_pi, meta = self.loss.actor_loss(batch)
        loss_alpha, _ = self.loss.alpha_loss(meta["log_prob"])
        (loss_pi + loss_alpha).backward()  # disjoint parameters: the actor's and log_alpha
        alpha_optimizer.step()
        return TensorDict(loss_actor=loss_pi.detach(), loss_alpha=loss_alpha.detach(), alpha=self.loss.alpha)

    def critic(self, batch: TensorDictBase) -> TensorDictBase:
        """One critic update from ``batch`` (on the device): returns ``loss_qvalue``."""
        return self._critic(batch.select(*self.keys))

    def actor(self, batch: TensorDictBase) -> TensorDictBase:
        """The actor's gradients and one temperature update from ``batch``: returns ``loss_actor``, ``loss_alpha``
        and ``alpha`` (after its step). Step ``optimizers["actor"]`` after it."""
        return self._actor(batch.select(*self.keys))
