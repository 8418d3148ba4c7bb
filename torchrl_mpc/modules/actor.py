"""The SAC actor: a tanh-squashed Gaussian policy with a separate log-std head.

The paper's actor is an MLP ``60 -> 256 -> 256`` (LayerNorm, tanh) with two linear heads, 16 means and
16 log-stds, std clipped to ``[1e-5, 5]``. It is first trained by behaviour cloning on the mean only
(:class:`~torchrl_mpc.objectives.BCPretrainLoss`) with the std head held at a constant std of 0.3
(:func:`set_constant_std`), then trained online by SAC. Keeping the std head a separate layer is what
makes "constant std" a clean state: zero weight, bias = the inverse of the scale mapping.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.modules import ProbabilisticActor, TanhNormal

from torchrl_mpc.modules.activation import SigmoidTanh

__all__ = ["GaussianActorNet", "make_actor", "set_constant_std", "tanh_normal_log_prob", "tanh_normal_rsample"]

_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_LOG_2 = math.log(2.0)


class GaussianActorNet(nn.Module):
    """MLP trunk with separate ``loc`` and ``log_std`` heads; returns ``(loc, scale)``.

    ``loc`` is the pre-tanh mean (the TanhNormal built on it applies the tanh). The scale mapping is
    ``scale = exp(clamp(log_std, log(std_min), log(std_max)))``, so its inverse is ``log(std)``.

    Args:
        observation_dim (int): input size.
        action_dim (int): action size.

    Keyword Args:
        num_cells (sequence of int): trunk hidden sizes. Defaults to ``(256, 256)`` (the paper).
        activation_class (type): trunk activation. Defaults to tanh (the paper), as
            :class:`~torchrl_mpc.modules.activation.SigmoidTanh` (faster on CPU).
        layer_norm (bool): LayerNorm after each trunk linear layer, before the activation.
            Defaults to ``True`` (the paper).
        std_min, std_max (float): std clip. Defaults to ``1e-5`` and ``5.0`` (the paper).
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        activation_class: type[nn.Module] = SigmoidTanh,
        layer_norm: bool = True,
        std_min: float = 1e-5,
        std_max: float = 5.0,
    ):
        super().__init__()
        if not 0.0 < std_min < std_max:
            raise ValueError(f"need 0 < std_min < std_max, got std_min={std_min}, std_max={std_max}")
        layers: list[nn.Module] = []
        fan_in = observation_dim
        for cells in num_cells:
            layers.append(nn.Linear(fan_in, cells))
            if layer_norm:
                layers.append(nn.LayerNorm(cells))
            layers.append(activation_class())
            fan_in = cells
        self.trunk = nn.Sequential(*layers)
        self.loc_head = nn.Linear(fan_in, action_dim)
        self.log_std_head = nn.Linear(fan_in, action_dim)
        self.std_min = std_min
        self.std_max = std_max
        self._log_std_min = math.log(std_min)
        self._log_std_max = math.log(std_max)

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.trunk(observation)
        log_std = self.log_std_head(h).clamp(self._log_std_min, self._log_std_max)
        return self.loc_head(h), log_std.exp()

    @staticmethod
    def inverse_scale(std: float) -> float:
        """The ``log_std`` that maps to ``std`` (the inverse of the scale mapping)."""
        return math.log(std)


def make_actor(
    observation_dim: int = 60,
    action_dim: int = 16,
    *,
    num_cells: Sequence[int] = (256, 256),
    activation_class: type[nn.Module] = SigmoidTanh,
    layer_norm: bool = True,
    std_min: float = 1e-5,
    std_max: float = 5.0,
    init_std: float | None = None,
    in_key: NestedKey = "observation",
    action_key: NestedKey = "action",
) -> ProbabilisticActor:
    """The paper's actor as a TorchRL ``ProbabilisticActor`` with a ``TanhNormal`` on ``[-1, 1]``.

    The parameter module (a ``TensorDictModule`` around :class:`GaussianActorNet`) writes ``"loc"``
    (the pre-tanh mean) and ``"scale"``; the actor samples ``action_key`` and writes its log-prob at
    ``"action_log_prob"`` (``return_log_prob=True``). The default interaction type is ``RANDOM``; wrap
    calls in ``set_exploration_type(ExplorationType.DETERMINISTIC)`` for the mean action ``tanh(loc)``.

    Keyword Args:
        num_cells, activation_class, layer_norm, std_min, std_max: see :class:`GaussianActorNet`.
        init_std (float, optional): if given, the std head starts constant at this std
            (:func:`set_constant_std`). Defaults to ``None`` (a regular random init).
        in_key: observation key. Defaults to ``"observation"``.
        action_key: action key. Defaults to ``"action"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = make_actor(6, 2, num_cells=(16, 16), init_std=0.3)
        >>> td = actor(TensorDict({"observation": torch.randn(4, 6)}, [4]))
        >>> td["action"].shape, bool(td["action"].abs().max() <= 1)
        (torch.Size([4, 2]), True)
        >>> torch.allclose(td["scale"], torch.full((4, 2), 0.3))
        True
    """
    net = GaussianActorNet(
        observation_dim,
        action_dim,
        num_cells=num_cells,
        activation_class=activation_class,
        layer_norm=layer_norm,
        std_min=std_min,
        std_max=std_max,
    )
    module = TensorDictModule(net, in_keys=[in_key], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        out_keys=[action_key],
        spec=Bounded(-1.0, 1.0, shape=(action_dim,)),
        distribution_class=TanhNormal,
        # tanh_loc=False keeps "loc" the raw pre-tanh mean, which is what BC regresses on.
        distribution_kwargs={"low": -1.0, "high": 1.0, "tanh_loc": False},
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    if init_std is not None:
        set_constant_std(actor, init_std)
    return actor


def _find_actor_net(actor: nn.Module) -> GaussianActorNet:
    if isinstance(actor, GaussianActorNet):
        return actor
    for module in actor.modules():
        if isinstance(module, GaussianActorNet):
            return module
    raise ValueError(
        f"no GaussianActorNet found in {type(actor).__name__}; set_constant_std needs an actor built by make_actor"
    )


@torch.no_grad()
def set_constant_std(actor: nn.Module, std: float = 0.3) -> None:
    """Make the actor's std a constant ``std`` for every observation.

    The std head's weight is set to 0 and its bias to the inverse of the scale mapping
    (``log(std)``), so ``scale == std`` exactly whatever the trunk computes. The paper does this after
    mean-only behaviour cloning (std 0.3). Later SAC updates train the head from this state.

    Args:
        actor: an actor built by :func:`make_actor` (or anything containing a :class:`GaussianActorNet`).
        std (float): the target std, within the net's ``[std_min, std_max]``. Defaults to ``0.3``.
    """
    net = _find_actor_net(actor)
    if not net.std_min <= std <= net.std_max:
        raise ValueError(f"std must lie in [std_min, std_max] = [{net.std_min}, {net.std_max}], got {std}")
    net.log_std_head.weight.zero_()
    net.log_std_head.bias.fill_(net.inverse_scale(std))


def tanh_normal_log_prob(loc: torch.Tensor, scale: torch.Tensor, pre_tanh: torch.Tensor) -> torch.Tensor:
    """Log-density of ``tanh(u)`` for ``u ~ Normal(loc, scale)`` at ``a = tanh(pre_tanh)``, summed over the last dim.

    ``log N(u; loc, scale) - log(1 - tanh(u)^2)``, with the Jacobian term in the overflow-free form
    ``2 * (log 2 - u - softplus(-2u))``. This is TorchRL's ``TanhNormal(loc, scale, low=-1, high=1)``
    log-prob (``tests/test_learning_modules.py`` checks it), computed from the pre-tanh value, which is
    exact where ``tanh(u)`` rounds to 1.
    """
    z = (pre_tanh - loc) / scale
    log_normal = -0.5 * z.pow(2) - scale.log() - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (log_normal - log_det).sum(-1)


def tanh_normal_rsample(loc: torch.Tensor, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A reparameterised sample of ``TanhNormal(loc, scale)`` on ``[-1, 1]`` and its log-prob.

    Returns ``(action, log_prob)``; gradients flow to ``loc`` and ``scale`` through both.
    """
    eps = torch.randn_like(loc)
    pre_tanh = loc + scale * eps
    log_normal = -0.5 * eps.pow(2) - scale.log() - _HALF_LOG_2PI
    log_det = 2.0 * (_LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return torch.tanh(pre_tanh), (log_normal - log_det).sum(-1)
