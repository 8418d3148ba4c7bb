"""The critic ensemble: ``E`` independent Q-networks evaluated as one batched-matmul module.

The paper's critic is an ensemble of 10 Q-networks, each ``(obs + act) -> 256 -> 256 -> 1`` with LayerNorm
and tanh (RLPD-style critics), with 2 members drawn at random for each target (REDQ). Ten separate
``nn.Sequential`` critics cost ten small matmuls per layer; :class:`EnsembleMLP` stores the members'
weights stacked (``[E, in, out]``) and runs every layer for all members in one ``torch.baddbmm``, which
is what makes the learner's update fast on a small CPU (``benchmarks/learner.py`` times it against the
real-time budget of a 10 Hz robot).

Used by :class:`~torchrl_mpc.objectives.EnsembleSACLoss` (online SAC) and
:class:`~torchrl_mpc.objectives.SoftSARSALoss` (critic pretraining), which share one critic and one set
of target parameters.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F

from torchrl_mpc.modules.activation import SigmoidTanh

__all__ = ["EnsembleMLP", "make_critic"]


class EnsembleMLP(nn.Module):
    """``ensemble_size`` independent MLPs with stacked weights, all evaluated in one batched matmul per layer.

    Each member is ``Linear -> LayerNorm -> activation`` per hidden layer, then a linear output layer:
    the LayerNorm critic of RLPD (Ball et al., 2023) with the paper's tanh activation. The members are
    initialised independently, each like a fresh ``nn.Linear`` (uniform in ``+-1/sqrt(fan_in)``), so
    the ensemble is diverse from the start (REDQ relies on that).

    Parameters are named ``weight{i}`` (``[E, in_i, out_i]``), ``bias{i}`` (``[E, 1, out_i]``) and, for
    hidden layers with LayerNorm, ``norm_weight{i}`` / ``norm_bias{i}`` (``[E, 1, out_i]``).

    Args:
        in_features (int): input size of every member (for a critic, ``obs_dim + action_dim``).
        out_features (int): output size of every member. Defaults to ``1``.

    Keyword Args:
        num_cells (sequence of int): hidden sizes. Defaults to ``(256, 256)`` (the paper).
        ensemble_size (int): number of members ``E``. Defaults to ``10`` (the paper).
        activation_class (type): activation module class, applied after each LayerNorm.
            Defaults to tanh (the paper), as :class:`~torchrl_mpc.modules.activation.SigmoidTanh` (faster
            on CPU).
        layer_norm (bool): LayerNorm (with a learned per-member affine) after each hidden linear layer.
            Defaults to ``True``.
        layer_norm_eps (float): LayerNorm epsilon. Defaults to ``1e-5`` (PyTorch's default).

    Shapes:
        :meth:`forward` takes ``[*batch, in]`` inputs (shared by all members; several tensors are
        concatenated along the last dim) and returns ``[*batch, E, out]``, the layout that fits in a
        tensordict of batch size ``batch``. :meth:`forward_members` is the loss-facing path: inputs
        ``[N, in]`` (shared) or ``[E', N, in]`` (one input per member), explicit parameters (for example
        target parameters, or a subset of members), output ``[E', N, out]``.

    Examples:
        >>> import torch
        >>> net = EnsembleMLP(5, 1, num_cells=(8, 8), ensemble_size=3)
        >>> net(torch.randn(4, 5)).shape
        torch.Size([4, 3, 1])
        >>> members = net.to_modules()  # plain nn.Sequential copies, one per member
        >>> x = torch.randn(4, 5)
        >>> torch.allclose(net(x)[:, 1], members[1](x), atol=1e-6)
        True
    """

    def __init__(
        self,
        in_features: int,
        out_features: int = 1,
        *,
        num_cells: Sequence[int] = (256, 256),
        ensemble_size: int = 10,
        activation_class: type[nn.Module] = SigmoidTanh,
        layer_norm: bool = True,
        layer_norm_eps: float = 1e-5,
    ):
        super().__init__()
        if ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {ensemble_size}")
        if in_features < 1 or out_features < 1:
            raise ValueError(
                f"in_features and out_features must be >= 1, got {in_features} and {out_features}"
            )
        num_cells = tuple(int(c) for c in num_cells)
        if any(c < 1 for c in num_cells):
            raise ValueError(f"num_cells must be positive sizes, got {num_cells}")
        self.in_features = in_features
        self.out_features = out_features
        self.num_cells = num_cells
        self.ensemble_size = ensemble_size
        self.layer_norm = layer_norm
        self.layer_norm_eps = layer_norm_eps
        self.activation_class = activation_class
        self.activation = activation_class()
        sizes = (in_features, *num_cells, out_features)
        self.num_layers = len(sizes) - 1
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            self.register_parameter(f"weight{i}", nn.Parameter(torch.empty(ensemble_size, fan_in, fan_out)))
            self.register_parameter(f"bias{i}", nn.Parameter(torch.empty(ensemble_size, 1, fan_out)))
            if layer_norm and i < self.num_layers - 1:
                self.register_parameter(f"norm_weight{i}", nn.Parameter(torch.ones(ensemble_size, 1, fan_out)))
                self.register_parameter(f"norm_bias{i}", nn.Parameter(torch.zeros(ensemble_size, 1, fan_out)))
        self.reset_parameters()

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Independent ``nn.Linear``-style initialisation of every member, LayerNorm affine to identity."""
        for i in range(self.num_layers):
            weight = getattr(self, f"weight{i}")
            bound = 1.0 / math.sqrt(weight.shape[1])
            weight.uniform_(-bound, bound)
            getattr(self, f"bias{i}").uniform_(-bound, bound)
            if self.layer_norm and i < self.num_layers - 1:
                getattr(self, f"norm_weight{i}").fill_(1.0)
                getattr(self, f"norm_bias{i}").zero_()

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, -1)
        batch_shape = x.shape[:-1]
        out = self.forward_members(x.reshape(-1, x.shape[-1]))  # [E, N, out]
        return out.transpose(0, 1).reshape(*batch_shape, self.ensemble_size, self.out_features)

    def forward_members(
        self,
        x: torch.Tensor | Sequence[torch.Tensor],
        params: Mapping[str, torch.Tensor] | None = None,
        *,
        matmul_dtype: torch.dtype | None = None,
    ) -> torch.Tensor:
        """Evaluate members on flat inputs with (optionally) explicit parameters.

        Args:
            x (Tensor or sequence of Tensors): ``[N, in]`` (the same rows for every member) or ``[E', N, in]``
                (one set of rows per member); or its column blocks (e.g. ``(observation, action)``), whose widths
                add up to ``in``: the first layer then multiplies each block by its rows of the weight, so that a
                block that needs no gradient costs no backward.
            params (mapping, optional): parameter name -> tensor with a leading member dim ``E'``
                (for example target parameters, detached parameters, or ``{k: v[idx]}`` for a subset of
                members). Defaults to this module's own parameters.

        Keyword Args:
            matmul_dtype (torch.dtype, optional): run the hidden layers' matmuls in this dtype (e.g.
                ``torch.bfloat16``, which uses the CPU's AMX/AVX512-BF16 units), with fp32 parameters,
                fp32 LayerNorm/activations and an fp32 output layer. Defaults to ``None`` (all fp32).

        Returns:
            Tensor of shape ``[E', N, out]``.
        """
        p = self._parameters if params is None else params
        eps = self.layer_norm_eps
        last = self.num_layers - 1
        blocks = list(x) if isinstance(x, (tuple, list)) else [x]
        widths = [block.shape[-1] for block in blocks]
        if sum(widths) != self.in_features:
            raise ValueError(f"the input's columns {widths} add up to {sum(widths)}, but the ensemble takes "
                             f"in_features={self.in_features}")
        if matmul_dtype is not None and len(blocks) > 1:
            # One low-precision matmul, as for a single tensor: block partial sums would round twice.
            members = max((block.shape[0] for block in blocks if block.dim() == 3), default=None)
            if members is not None:
                blocks = [block.expand(members, *block.shape) if block.dim() == 2 else block for block in blocks]
            blocks, widths = [torch.cat(blocks, -1)], [self.in_features]
        h = None
        for i in range(self.num_layers):
            weight = p[f"weight{i}"]
            bias = p[f"bias{i}"]
            low = matmul_dtype is not None and i < last
            if low:
                weight, bias = weight.to(matmul_dtype), bias.to(matmul_dtype)
            if i == 0:
                # Column blocks, each times its rows of the weight: a block without gradient costs no backward
                # (the actor's loss differentiates through the action's 16 columns only, not the observation's).
                h, start = bias, 0
                for block, width in zip(blocks, widths):
                    h = _linear(block.to(matmul_dtype) if low else block, weight[:, start:start + width], h)
                    start += width
            else:
                h = _linear(h.to(matmul_dtype) if low else h, weight, bias)
            if low:
                h = h.float()
            if i < last:
                if self.layer_norm:
                    h = F.layer_norm(h, h.shape[-1:], eps=eps)
                    h = torch.addcmul(p[f"norm_bias{i}"], h, p[f"norm_weight{i}"])
                h = self.activation(h)
        return h

    @torch.no_grad()
    def to_modules(self) -> list[nn.Sequential]:
        """One independent ``nn.Sequential`` per member with a copy of its weights.

        Gives stock TorchRL losses (``REDQLoss`` takes a list of critics) the same networks, and lets
        tests check the batched path against plain ``nn.Linear`` / ``nn.LayerNorm`` layers.
        """
        members = []
        for e in range(self.ensemble_size):
            layers: list[nn.Module] = []
            for i in range(self.num_layers):
                weight = getattr(self, f"weight{i}")[e]
                linear = nn.Linear(weight.shape[0], weight.shape[1])
                linear.weight.copy_(weight.T)
                linear.bias.copy_(getattr(self, f"bias{i}")[e, 0])
                layers.append(linear)
                if i < self.num_layers - 1:
                    if self.layer_norm:
                        norm = nn.LayerNorm(weight.shape[1], eps=self.layer_norm_eps)
                        norm.weight.copy_(getattr(self, f"norm_weight{i}")[e, 0])
                        norm.bias.copy_(getattr(self, f"norm_bias{i}")[e, 0])
                        layers.append(norm)
                    layers.append(self.activation_class())
            members.append(nn.Sequential(*layers))
        return members

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, num_cells={self.num_cells}, "
            f"ensemble_size={self.ensemble_size}, activation={self.activation_class.__name__}, "
            f"layer_norm={self.layer_norm}"
        )


def _linear(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``bias + h @ weight`` per member: ``h`` ``[N, in]`` (shared rows) or ``[E, N, in]``, ``weight`` ``[E, in, out]``."""
    if h.dim() == 2:
        # Shared rows: a stride-0 expand costs no copy, and keeps the [E, N, out] result
        # contiguous (a [N, in] x [in, E*out] matmul would leave the later layers strided, slower).
        h = h.expand(weight.shape[0], *h.shape)
    if weight.shape[-1] == 1:
        # A single output (a Q-value): a dot product per row. As a batched matmul with one column it
        # runs at a fraction of the matmul rate, and its backward (an outer product, K = 1) worse.
        return torch.linalg.vecdot(h, weight.mT).unsqueeze(-1) + bias
    return torch.baddbmm(bias, h, weight)


def make_critic(
    observation_dim: int = 60,
    action_dim: int = 16,
    *,
    num_cells: Sequence[int] = (256, 256),
    ensemble_size: int = 10,
    activation_class: type[nn.Module] = SigmoidTanh,
    layer_norm: bool = True,
    in_keys: Sequence[NestedKey] = ("observation", "action"),
    out_key: NestedKey = "state_action_value",
) -> TensorDictModule:
    """The paper's critic ensemble as a ``TensorDictModule``.

    Reads ``in_keys`` (concatenated, observation first) and writes ``out_key`` with shape
    ``[*batch, ensemble_size, 1]`` (member dim second to last, so the value fits in a tensordict of
    batch size ``batch``). The wrapped module is an :class:`EnsembleMLP`.

    Keyword Args:
        num_cells, ensemble_size, activation_class, layer_norm: see :class:`EnsembleMLP`; defaults
            are the paper's (2 x 256, 10 members, tanh, LayerNorm).
        in_keys: observation and action keys. Defaults to ``("observation", "action")``.
        out_key: where the Q-values are written. Defaults to ``"state_action_value"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> critic = make_critic(6, 2, num_cells=(16, 16), ensemble_size=4)
        >>> td = TensorDict({"observation": torch.randn(3, 6), "action": torch.rand(3, 2)}, [3])
        >>> critic(td)["state_action_value"].shape
        torch.Size([3, 4, 1])
    """
    net = EnsembleMLP(
        observation_dim + action_dim,
        1,
        num_cells=num_cells,
        ensemble_size=ensemble_size,
        activation_class=activation_class,
        layer_norm=layer_norm,
    )
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=[out_key])
