"""``tanh`` computed as ``2 * sigmoid(2x) - 1``: the same function, faster on CPUs where torch's tanh is slow.

The paper's actor and critics use tanh after every LayerNorm; on a small CPU the learner's update spends
more time in those tanh calls than in any other op but the matmuls. PyTorch's vectorised CPU tanh is an
accurate (1-ulp) SLEEF routine that costs several times a sigmoid on AVX2 machines (``benchmarks/learner.py``
times the update with each: ``torch_tanh_update_ms``), while ``tanh(x) = 2 * sigmoid(2x) - 1`` is exact in real
arithmetic and, in float32, within a few 1e-8 of it in absolute terms (the error of rounding ``sigmoid`` near
1/2). The backward is tanh's own, ``grad * (1 - y^2)`` from the saved output, so gradients are those of
``torch.tanh`` at that output.

:func:`sigmoid_tanh` takes that path on large CPU tensors only (the critics' hidden layers): on small ones (the
actor's, a single observation) its three kernels cost more than they save, and on CUDA tanh is one fused kernel
either way, so there it is ``torch.tanh``.

Examples:
    >>> import torch
    >>> x = torch.linspace(-20, 20, 1 << 18)
    >>> bool((sigmoid_tanh(x) - torch.tanh(x)).abs().max() < 1e-6)
    True
    >>> isinstance(SigmoidTanh(), torch.nn.Tanh)  # a drop-in nn.Tanh
    True
"""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["SigmoidTanh", "sigmoid_tanh"]


class _SigmoidTanhFunction(torch.autograd.Function):
    generate_vmap_rule = True  # elementwise: works under functorch's vmap (stock REDQLoss vmaps its critics)

    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        # In place after the sigmoid: one allocation, as torch.tanh has.
        return torch.sigmoid(x * 2.0).mul_(2.0).sub_(1.0)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


# Below this many elements the three kernels and the autograd.Function's Python cost more than torch.tanh saves
# (forward and backward on 2 cores: torch.tanh is faster on the actor's [256, 256], about as fast on a 2-member
# [2, 256, 256], the REDQ target's, which is this size, and takes about twice as long on the critics' [10, 256, 256]).
MIN_NUMEL = 1 << 17


def sigmoid_tanh(x: torch.Tensor) -> torch.Tensor:
    """``tanh(x)``: as ``2 * sigmoid(2x) - 1`` on CPU tensors of at least :data:`MIN_NUMEL` elements (faster there),
    ``torch.tanh`` otherwise."""
    if x.device.type != "cpu" or not x.dtype.is_floating_point or x.numel() < MIN_NUMEL:
        return torch.tanh(x)
    return _SigmoidTanhFunction.apply(x)


class SigmoidTanh(nn.Tanh):
    """``nn.Tanh`` whose CPU forward is :func:`sigmoid_tanh`: the default activation of the actor and critics."""

    def forward(self, input: torch.Tensor) -> torch.Tensor:
        return sigmoid_tanh(input)
