"""EnsembleSACLoss: values equal the REDQ/SAC formulas computed by hand, gradient isolation, targets, keys."""
import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import ValueOperator
from torchrl.objectives import REDQLoss, SoftUpdate

from torchrl_mpc.modules import make_actor, make_critic, set_constant_std
from torchrl_mpc.objectives import EnsembleSACLoss

OBS, ACT, E, B = 3, 2, 4, 6


def _data(batch=B, seed=0, terminated=None):
    g = torch.Generator().manual_seed(seed)
    if terminated is None:
        terminated = torch.zeros(batch, 1, dtype=torch.bool)
    return TensorDict({
        "observation": torch.randn(batch, OBS, generator=g),
        "action": torch.rand(batch, ACT, generator=g) * 2 - 1,
        "next": {"observation": torch.randn(batch, OBS, generator=g),
                 "reward": torch.randn(batch, 1, generator=g),
                 "terminated": terminated},
    }, [batch])


def _setup(**kwargs):
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, num_cells=(8, 8))
    critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=E)
    loss = EnsembleSACLoss(actor, critic, **kwargs)
    # Distinct targets, so a test would notice the online critics being used for the bootstrap.
    with torch.no_grad():
        for p in loss.target_qvalue_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))
    return actor, critic, loss


def _members(loss, target):
    net = copy.deepcopy(loss.qvalue_network.module)
    src = loss.target_qvalue_network_params if target else loss.qvalue_network_params
    with torch.no_grad():
        for name, p in net.named_parameters():
            p.copy_(src["module", name])
    return net.to_modules()


def _expected(actor, loss, data, seed, alpha, gamma=0.995, sub=2, target_entropy=-float(ACT)):
    """The loss terms from the formulas, with plain nn.Sequential critics and torch.distributions."""
    net = actor.module[0].module
    online, target = _members(loss, False), _members(loss, True)
    torch.manual_seed(seed)  # the loss draws: actor noise at s, noise at s', then the target members
    loc, scale = net(data["observation"])
    u = loc + scale * torch.randn_like(loc)
    a = torch.tanh(u)
    logp = (torch.distributions.Normal(loc, scale).log_prob(u) - torch.log1p(-a.pow(2))).sum(-1)
    nloc, nscale = net(data["next", "observation"])
    nu = nloc + nscale * torch.randn_like(nloc)
    na = torch.tanh(nu)
    nlogp = (torch.distributions.Normal(nloc, nscale).log_prob(nu) - torch.log1p(-na.pow(2))).sum(-1)
    members = torch.randperm(E)[:sub]
    q_pi = torch.stack([m(torch.cat([data["observation"], a], -1)).squeeze(-1) for m in online])
    loss_actor = (alpha * logp - q_pi.mean(0)).mean()
    q_next = torch.stack([target[int(e)](torch.cat([data["next", "observation"], na], -1)).squeeze(-1)
                          for e in members])
    done = data["next", "terminated"].float().squeeze(-1)
    y = data["next", "reward"].squeeze(-1) + gamma * (1 - done) * (q_next.min(0).values - alpha * nlogp)
    q = torch.stack([m(torch.cat([data["observation"], data["action"]], -1)).squeeze(-1) for m in online])
    loss_q = (q - y).pow(2).mean()
    loss_alpha = (-alpha * (logp + target_entropy)).mean()
    return {"loss_actor": loss_actor, "loss_qvalue": loss_q, "loss_alpha": loss_alpha, "target": y}


@pytest.mark.parametrize("terminated", [False, True])
def test_loss_values_match_formulas(terminated):
    actor, _, loss = _setup()
    term = torch.tensor([[terminated], [False], [True], [False], [False], [terminated]])
    data = _data(terminated=term)
    torch.manual_seed(11)
    out = loss(data)
    expected = _expected(actor, loss, data, seed=11, alpha=0.05)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(out[key], expected[key].detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["alpha"], torch.tensor(0.05))
    torch.testing.assert_close(out["target_value"], expected["target"].mean().detach(), rtol=1e-5, atol=1e-5)


def test_target_of_terminated_rows_is_reward():
    _, _, loss = _setup()
    data = _data(terminated=torch.ones(B, 1, dtype=torch.bool))
    torch.testing.assert_close(loss.target_value(data), data["next", "reward"].squeeze(-1))


def test_paper_defaults():
    _, _, loss = _setup()
    assert loss.gamma == 0.995 and loss.sub_sample_len == 2 and loss.tau == 0.01
    assert loss.loss_function == "l2" and loss.min_alpha is None and loss.max_alpha is None
    torch.testing.assert_close(loss.alpha, torch.tensor(0.05))
    assert float(loss.target_entropy) == -ACT  # "auto" = -action_dim (-16 for the hand)
    assert float(EnsembleSACLoss(make_actor(), make_critic()).target_entropy) == -16.0


def _maxdiff(a, b):
    return max((x - y).abs().max().item() for x, y in zip(a.values(True, True), b.values(True, True)))


OWNERS = {"loss_actor": "actor_network_params", "loss_qvalue": "qvalue_network_params", "loss_alpha": "log_alpha"}


@pytest.mark.parametrize("term", sorted(OWNERS))
def test_gradients_reach_only_intended_parameters(term):
    _, _, loss = _setup()
    loss(_data())[term].backward()
    with_grad = {n for n, p in loss.named_parameters() if p.grad is not None and torch.count_nonzero(p.grad)}
    owned = {n for n, _ in loss.named_parameters() if n.startswith(OWNERS[term])}
    assert with_grad and with_grad <= owned, with_grad - owned
    if term == "loss_actor":  # the whole policy learns, std head included
        assert any("log_std_head" in n for n in with_grad) and any("loc_head" in n for n in with_grad)
    if term == "loss_qvalue":  # every member of the ensemble learns
        grad = loss.qvalue_network_params["module", "weight1"].grad
        assert all(torch.count_nonzero(grad[e]) for e in range(E))


def test_target_params_untouched_by_a_loss_step():
    _, _, loss = _setup()
    before = loss.target_qvalue_network_params.clone()
    online_before = loss.qvalue_network_params.clone()
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    out = loss(_data())
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    optim.step()
    assert all(not p.requires_grad for p in loss.target_qvalue_network_params.values(True, True))
    assert _maxdiff(loss.target_qvalue_network_params, before) == 0
    assert _maxdiff(loss.qvalue_network_params, online_before) > 0
    assert "target_qvalue_network_params" not in {n.split(".")[0] for n, _ in loss.named_parameters()}


def test_update_target_params_is_polyak_and_matches_soft_update():
    _, _, loss = _setup()
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    online = loss.qvalue_network_params.clone()
    target = loss.target_qvalue_network_params.clone()
    loss.update_target_params()
    expected = target.apply(lambda t, o: 0.99 * t + 0.01 * o, online)
    assert _maxdiff(loss.target_qvalue_network_params, expected) < 1e-6
    # SoftUpdate works on this loss too (its constructor copies online -> target first)
    updater = SoftUpdate(loss, tau=0.01)
    with torch.no_grad():
        for p in loss.qvalue_network_params.values(True, True):
            p.add_(1.0)
    snapshot = loss.target_qvalue_network_params.clone()
    updater.step()
    via_updater = loss.target_qvalue_network_params.clone()
    loss.target_qvalue_network_params.update_(snapshot)
    loss.update_target_params()
    assert _maxdiff(loss.target_qvalue_network_params, via_updater) < 1e-6
    assert _maxdiff(via_updater, snapshot) > 0


def test_shares_parameters_with_the_modules():
    actor, critic, loss = _setup()
    assert loss.qvalue_network_params["module", "weight1"] is critic.module.weight1
    net = actor.module[0].module
    assert loss.actor_network_params.get(("module", "0", "module", "loc_head", "weight")) is net.loc_head.weight


def test_set_keys_renames():
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, num_cells=(8, 8), in_key="obs", action_key="act")
    critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=E, in_keys=("obs", "act"))
    loss = EnsembleSACLoss(actor, critic)
    loss.set_keys(action="act", reward="rew", terminated="term")
    data = _data()
    renamed = TensorDict({
        "obs": data["observation"], "act": data["action"],
        "next": {"obs": data["next", "observation"], "rew": data["next", "reward"],
                 "term": data["next", "terminated"]},
    }, [B])
    ref_actor = make_actor(OBS, ACT, num_cells=(8, 8))
    ref_actor.load_state_dict(actor.state_dict())
    ref_critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=E)
    ref_critic.load_state_dict(critic.state_dict())
    ref = EnsembleSACLoss(ref_actor, ref_critic)
    torch.manual_seed(5)
    out = loss(renamed)
    torch.manual_seed(5)
    out_ref = ref(data)
    for key in ("loss_actor", "loss_qvalue", "loss_alpha"):
        torch.testing.assert_close(out[key], out_ref[key])
    assert set(loss.in_keys) == {"obs", "act", ("next", "obs"), ("next", "rew"), ("next", "term")}
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(observation="x")


def test_critic_without_action_key_is_rejected():
    actor = make_actor(OBS, ACT, num_cells=(8, 8))
    critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=E, in_keys=("observation", "act"))
    loss = EnsembleSACLoss(actor, critic)
    with pytest.raises(ValueError, match="do not contain the loss's action key"):
        loss(_data())


@pytest.mark.parametrize("kwargs,match", [
    ({"gamma": 1.5}, "gamma"), ({"tau": 0.0}, "tau"), ({"sub_sample_len": 5}, "sub_sample_len"),
    ({"loss_function": "huber"}, "loss_function"), ({"alpha_init": 0.0}, "alpha_init"),
    ({"matmul_dtype": torch.float16}, "matmul_dtype"),
])
def test_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EnsembleSACLoss(make_actor(OBS, ACT, num_cells=(8,)), make_critic(OBS, ACT, num_cells=(8,), ensemble_size=E),
                        **kwargs)


def test_fixed_alpha_and_clamp():
    _, _, loss = _setup(fixed_alpha=True, alpha_init=0.2, min_alpha=0.3)
    assert "log_alpha" not in dict(loss.named_parameters())
    torch.testing.assert_close(loss.alpha, torch.tensor(0.3))


def test_multi_dim_batch():
    _, _, loss = _setup()
    data = _data(batch=B).reshape(2, 3)
    out = loss(data)
    assert all(out[k].shape == () for k in ("loss_actor", "loss_qvalue", "loss_alpha"))


def test_bf16_matmul_close_to_fp32():
    _, _, loss = _setup()
    _, _, loss_bf16 = _setup(matmul_dtype=torch.bfloat16)
    data = _data(batch=64)
    torch.manual_seed(2)
    out = loss(data)
    torch.manual_seed(2)
    out_bf16 = loss_bf16(data)
    torch.testing.assert_close(out_bf16["loss_qvalue"], out["loss_qvalue"], rtol=0.05, atol=0.02)


@pytest.mark.filterwarnings("ignore:No target network updater")
def test_matches_stock_redq_loss():
    """Same networks, near-deterministic policy, all target members equal: REDQLoss gives the same terms."""
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, num_cells=(8, 8))
    set_constant_std(actor, 1e-5)
    critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=3)
    ours = EnsembleSACLoss(copy.deepcopy(actor), copy.deepcopy(critic), alpha_init=1e-6, fixed_alpha=True)

    class Concat(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, observation, action):
            return self.net(torch.cat([observation, action], -1))

    members = [ValueOperator(Concat(m), in_keys=["observation", "action"]) for m in critic.module.to_modules()]
    stock = REDQLoss(copy.deepcopy(actor), members, num_qvalue_nets=3, sub_sample_len=2, loss_function="l2",
                     alpha_init=1e-6, min_alpha=1e-8, fixed_alpha=True, target_entropy=-float(ACT))
    stock.make_value_estimator(gamma=0.995)
    # One target network for every member, so which two are drawn does not matter.
    with torch.no_grad():
        w = {k: v[0].clone() for k, v in stock.target_qvalue_network_params.items(True, True)}
        for k, v in stock.target_qvalue_network_params.items(True, True):
            v.copy_(w[k].expand_as(v))
        t = ours.target_qvalue_network_params["module"]
        single = critic.module.to_modules()[0]
        linears = [m for m in single if isinstance(m, torch.nn.Linear)]
        norms = [m for m in single if isinstance(m, torch.nn.LayerNorm)]
        for i, lin in enumerate(linears):
            t[f"weight{i}"].copy_(lin.weight.T.expand_as(t[f"weight{i}"]))
            t[f"bias{i}"].copy_(lin.bias.expand_as(t[f"bias{i}"]))
        for i, norm in enumerate(norms):
            t[f"norm_weight{i}"].copy_(norm.weight.expand_as(t[f"norm_weight{i}"]))
            t[f"norm_bias{i}"].copy_(norm.bias.expand_as(t[f"norm_bias{i}"]))
    data = _data(batch=16)
    out_ours, out_stock = ours(data), stock(data)
    torch.testing.assert_close(out_ours["loss_qvalue"], out_stock["loss_qvalue"], rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(out_ours["loss_actor"], out_stock["loss_actor"], rtol=1e-3, atol=1e-4)
