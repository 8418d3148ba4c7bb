"""SigmoidTanh: tanh as 2 sigmoid(2x) - 1, the default activation of the actor and the critics."""
import torch
from torch import nn

from torchrl_mpc.modules import EnsembleMLP, GaussianActorNet, make_actor, make_critic
from torchrl_mpc.modules.activation import MIN_NUMEL, SigmoidTanh, _SigmoidTanhFunction, sigmoid_tanh


def test_values_match_torch_tanh_over_the_whole_range():
    x = torch.cat([torch.linspace(-50, 50, 200001), torch.tensor([0.0, 1e-30, -1e-30, 1e-8, 88.0, -88.0, 1e4, -1e4])])
    assert x.numel() >= MIN_NUMEL  # the sigmoid path (smaller tensors take torch.tanh)
    y = sigmoid_tanh(x)
    assert y.dtype == torch.float32 and y.shape == x.shape
    assert (y - torch.tanh(x)).abs().max() < 3e-7
    assert y.abs().max() <= 1.0
    assert _SigmoidTanhFunction.apply(torch.tensor([float("inf"), float("-inf")])).tolist() == [1.0, -1.0]
    assert torch.isnan(_SigmoidTanhFunction.apply(torch.tensor(float("nan"))))
    x64 = torch.linspace(-20, 20, 4001, dtype=torch.float64)
    assert (_SigmoidTanhFunction.apply(x64) - torch.tanh(x64)).abs().max() < 1e-15
    small = torch.randn(7, 5)
    assert torch.equal(sigmoid_tanh(small), torch.tanh(small))  # below MIN_NUMEL: torch.tanh itself


def test_gradient_is_the_gradient_of_tanh():
    x = torch.linspace(-6, 6, 101, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_SigmoidTanhFunction.apply, (x,))
    assert torch.autograd.gradgradcheck(_SigmoidTanhFunction.apply, (x,))
    # In float32 the derivative is 1 - y^2 from a rounded y: within 1e-6 of the exact one (torch.tanh's within 1e-7).
    x32 = torch.randn(MIN_NUMEL).mul_(3).requires_grad_()
    sigmoid_tanh(x32).sum().backward()
    exact = 1 - torch.tanh(x32.detach().double()) ** 2
    assert (x32.grad.double() - exact).abs().max() < 1e-6


def test_it_works_under_vmap_as_stock_redq_loss_calls_it():
    x = torch.randn(3, 4, MIN_NUMEL // 4)
    torch.testing.assert_close(torch.func.vmap(_SigmoidTanhFunction.apply)(x), torch.tanh(x), atol=3e-7, rtol=0)
    torch.testing.assert_close(torch.func.vmap(SigmoidTanh())(x), torch.tanh(x), atol=3e-7, rtol=0)


def test_it_is_the_default_activation_and_an_nn_tanh():
    net = next(m for m in make_actor(6, 2, num_cells=(8,)).modules() if isinstance(m, GaussianActorNet))
    assert any(isinstance(m, SigmoidTanh) for m in net.trunk)
    assert isinstance(make_critic(6, 2, num_cells=(8,)).module.activation, SigmoidTanh)
    assert isinstance(SigmoidTanh(), nn.Tanh)  # code that looks for tanh layers still finds them


def test_a_critic_on_it_matches_one_on_torch_tanh():
    torch.manual_seed(0)
    ours = EnsembleMLP(76, 1, num_cells=(256, 256), ensemble_size=3)
    plain = EnsembleMLP(76, 1, num_cells=(256, 256), ensemble_size=3, activation_class=nn.Tanh)
    plain.load_state_dict(ours.state_dict())
    x = torch.randn(256, 76)  # [3, 256, 256] hidden layers: the sigmoid path
    torch.testing.assert_close(ours(x), plain(x), atol=1e-5, rtol=1e-5)
