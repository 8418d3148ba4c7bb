"""Actor and critic-ensemble networks: shapes, constant std, log-prob formulas, batched ensemble == plain members."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal

from torchrl_mpc.modules import EnsembleMLP, GaussianActorNet, make_actor, make_critic, set_constant_std
from torchrl_mpc.modules.actor import tanh_normal_log_prob, tanh_normal_rsample


def _obs(n=5, d=6, seed=0):
    return torch.randn(n, d, generator=torch.Generator().manual_seed(seed))


class TestActor:
    def test_paper_defaults(self):
        actor = make_actor()
        net = next(m for m in actor.modules() if isinstance(m, GaussianActorNet))
        linears = [m for m in net.trunk if isinstance(m, torch.nn.Linear)]
        assert [(m.in_features, m.out_features) for m in linears] == [(60, 256), (256, 256)]
        assert sum(isinstance(m, torch.nn.LayerNorm) for m in net.trunk) == 2
        assert sum(isinstance(m, torch.nn.Tanh) for m in net.trunk) == 2
        assert net.loc_head.out_features == 16 and net.log_std_head.out_features == 16
        assert (net.std_min, net.std_max) == (1e-5, 5.0)

    def test_sample_in_bounds_and_log_prob_key(self):
        actor = make_actor(6, 2, num_cells=(8, 8))
        td = actor(TensorDict({"observation": _obs()}, [5]))
        assert td["action"].shape == (5, 2)
        assert td["action"].abs().max() <= 1
        assert td["action_log_prob"].shape == (5,)

    def test_deterministic_action_is_tanh_loc(self):
        actor = make_actor(6, 2, num_cells=(8, 8))
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            td = actor(TensorDict({"observation": _obs()}, [5]))
        torch.testing.assert_close(td["action"], torch.tanh(td["loc"]))

    @pytest.mark.parametrize("std", [0.3, 1e-5, 5.0, 1.0])
    def test_set_constant_std(self, std):
        actor = make_actor(6, 2, num_cells=(8, 8))
        set_constant_std(actor, std)
        net = next(m for m in actor.modules() if isinstance(m, GaussianActorNet))
        assert torch.count_nonzero(net.log_std_head.weight) == 0
        torch.testing.assert_close(net.log_std_head.bias, torch.full((2,), math.log(std)))
        td = actor(TensorDict({"observation": 100 * _obs()}, [5]))
        torch.testing.assert_close(td["scale"], torch.full((5, 2), std))

    def test_set_constant_std_rejects_out_of_range(self):
        actor = make_actor(6, 2, num_cells=(8, 8))
        with pytest.raises(ValueError, match=r"std must lie in"):
            set_constant_std(actor, 6.0)
        with pytest.raises(ValueError, match="GaussianActorNet"):
            set_constant_std(torch.nn.Linear(2, 2), 0.3)

    def test_std_clip(self):
        net = GaussianActorNet(6, 2, num_cells=(8,))
        with torch.no_grad():
            net.log_std_head.weight.zero_()
            net.log_std_head.bias.copy_(torch.tensor([-100.0, 100.0]))
        _, scale = net(_obs())
        torch.testing.assert_close(scale[0], torch.tensor([1e-5, 5.0]))

    def test_tanh_normal_formulas_match_torchrl(self):
        g = torch.Generator().manual_seed(1)
        loc = torch.randn(64, 3, generator=g)
        scale = torch.rand(64, 3, generator=g) + 0.2
        dist = TanhNormal(loc, scale, low=-1.0, high=1.0, tanh_loc=False)
        pre_tanh = loc + scale * torch.randn(64, 3, generator=g)
        action = torch.tanh(pre_tanh)
        ok = action.abs().max(-1).values < 0.99  # TorchRL scores from the action, imprecise near +-1
        torch.testing.assert_close(tanh_normal_log_prob(loc, scale, pre_tanh)[ok], dist.log_prob(action)[ok],
                                   rtol=1e-4, atol=1e-4)
        torch.manual_seed(3)
        a, lp = tanh_normal_rsample(loc, scale)
        torch.manual_seed(3)
        u = loc + scale * torch.randn_like(loc)
        torch.testing.assert_close(a, torch.tanh(u))
        expected = (torch.distributions.Normal(loc, scale).log_prob(u) - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)
        torch.testing.assert_close(lp, expected, rtol=1e-4, atol=1e-4)


class TestEnsembleCritic:
    def test_paper_defaults(self):
        critic = make_critic()
        net = critic.module
        assert isinstance(net, EnsembleMLP)
        assert net.ensemble_size == 10 and net.num_cells == (256, 256) and net.in_features == 76
        assert net.weight0.shape == (10, 76, 256) and net.weight1.shape == (10, 256, 256)
        assert net.weight2.shape == (10, 256, 1) and net.norm_weight0.shape == (10, 1, 256)
        assert isinstance(net.activation, torch.nn.Tanh)

    @pytest.mark.parametrize("batch", [(7,), (2, 3)])
    def test_output_layout(self, batch):
        critic = make_critic(6, 2, num_cells=(8, 8), ensemble_size=4)
        td = TensorDict({"observation": torch.randn(*batch, 6), "action": torch.rand(*batch, 2)}, list(batch))
        assert critic(td)["state_action_value"].shape == (*batch, 4, 1)

    @pytest.mark.parametrize("out_features", [1, 2])  # 1: the output layer is a dot product per row
    @pytest.mark.parametrize("layer_norm", [True, False])
    def test_matches_plain_members(self, layer_norm, out_features):
        torch.manual_seed(0)
        net = EnsembleMLP(5, out_features, num_cells=(8, 7), ensemble_size=3, layer_norm=layer_norm)
        with torch.no_grad():  # non-trivial LayerNorm affine
            for name, p in net.named_parameters():
                if name.startswith("norm"):
                    p.add_(0.3 * torch.randn_like(p))
        x = torch.randn(4, 5)
        out = net(x)
        for e, member in enumerate(net.to_modules()):
            torch.testing.assert_close(out[:, e], member(x), atol=1e-6, rtol=1e-5)
        # per-member inputs
        xs = torch.randn(3, 4, 5)
        out = net.forward_members(xs)
        for e, member in enumerate(net.to_modules()):
            torch.testing.assert_close(out[e], member(xs[e]), atol=1e-6, rtol=1e-5)

    def test_single_output_gradients_match_plain_members(self):
        torch.manual_seed(0)
        net = EnsembleMLP(5, 1, num_cells=(8, 7), ensemble_size=3)
        x = torch.randn(4, 5, requires_grad=True)
        net(x).square().sum().backward()
        members = net.to_modules()
        x_plain = x.detach().clone().requires_grad_()
        sum(member(x_plain).square().sum() for member in members).backward()
        torch.testing.assert_close(x.grad, x_plain.grad, atol=1e-6, rtol=1e-5)
        for e, member in enumerate(members):
            torch.testing.assert_close(net.weight2.grad[e], member[-1].weight.grad.T, atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(net.bias2.grad[e, 0], member[-1].bias.grad, atol=1e-6, rtol=1e-5)
            torch.testing.assert_close(net.weight0.grad[e], member[0].weight.grad.T, atol=1e-6, rtol=1e-5)

    def test_members_independent(self):
        net = EnsembleMLP(5, 1, num_cells=(8,), ensemble_size=4)
        assert not torch.allclose(net.weight0[0], net.weight0[1])
        bound = 1 / math.sqrt(5)
        assert net.weight0.abs().max() <= bound and net.bias0.abs().max() <= bound
        # a loss on one member moves only that member's parameters
        net(torch.randn(3, 5))[:, 2].sum().backward()
        for name, p in net.named_parameters():
            others = torch.cat([p.grad[:2], p.grad[3:]])
            assert torch.count_nonzero(others) == 0, name

    def test_subset_and_explicit_params(self):
        net = EnsembleMLP(5, 1, num_cells=(8,), ensemble_size=4)
        x = torch.randn(3, 5)
        idx = torch.tensor([3, 1])
        sub = net.forward_members(x, {k: v[idx] for k, v in net.named_parameters()})
        torch.testing.assert_close(sub, net.forward_members(x)[idx])

    def test_column_blocks_match_the_concatenated_input(self):
        torch.manual_seed(0)
        net = EnsembleMLP(7, 1, num_cells=(8,), ensemble_size=3)
        obs, act = torch.randn(4, 5), torch.randn(4, 2)
        torch.testing.assert_close(net.forward_members((obs, act)), net.forward_members(torch.cat([obs, act], -1)))
        per_member = torch.randn(3, 4, 2)  # shared rows beside per-member rows
        torch.testing.assert_close(net.forward_members((obs, per_member), matmul_dtype=torch.bfloat16),
                                   net.forward_members(torch.cat([obs.expand(3, 4, 5), per_member], -1),
                                                       matmul_dtype=torch.bfloat16))
        with pytest.raises(ValueError, match="add up to 6, but the ensemble takes in_features=7"):
            net.forward_members((obs, act[:, :1]))

    def test_bf16_matmul_close(self):
        torch.manual_seed(0)
        net = EnsembleMLP(76, 1, num_cells=(256, 256), ensemble_size=3)
        x = torch.randn(64, 76)
        ref = net.forward_members(x)
        low = net.forward_members(x, matmul_dtype=torch.bfloat16)
        assert low.dtype == torch.float32
        assert (low - ref).abs().max() < 0.05 * ref.abs().max() + 1e-2

    def test_validation(self):
        with pytest.raises(ValueError, match="ensemble_size"):
            EnsembleMLP(3, 1, ensemble_size=0)
        with pytest.raises(ValueError, match="num_cells"):
            EnsembleMLP(3, 1, num_cells=(0,))
