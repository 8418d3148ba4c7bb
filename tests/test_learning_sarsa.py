"""SoftSARSALoss: the Soft-SARSA target by hand, masking, frozen BC actor, parameters shared with online SAC."""
import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from torchrl_mpc.data import add_next_action
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss, SoftSARSALoss

OBS, ACT, E = 3, 2, 4


def _setup(**kwargs):
    torch.manual_seed(0)
    actor = make_actor(OBS, ACT, num_cells=(8, 8), init_std=0.3)
    critic = make_critic(OBS, ACT, num_cells=(8, 8), ensemble_size=E)
    sac = EnsembleSACLoss(actor, critic)
    with torch.no_grad():  # distinct targets
        for p in sac.target_qvalue_network_params.values(True, True):
            p.add_(0.1 * torch.randn_like(p))
    return actor, sac, SoftSARSALoss(sac, **kwargs)


def _data(n=6, valid=None, terminated=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    next_action = torch.rand(n, ACT, generator=g) * 2 - 1
    next_action[0] = torch.tensor([1.0, -1.0])  # on the bounds: log-prob needs the clip
    return TensorDict({
        "observation": torch.randn(n, OBS, generator=g),
        "action": torch.rand(n, ACT, generator=g) * 2 - 1,
        "next_action_valid": torch.ones(n, dtype=torch.bool) if valid is None else valid,
        "next": {"observation": torch.randn(n, OBS, generator=g), "action": next_action,
                 "reward": torch.randn(n, 1, generator=g),
                 "terminated": torch.zeros(n, 1, dtype=torch.bool) if terminated is None else terminated},
    }, [n])


def _members(sac, target):
    net = copy.deepcopy(sac.qvalue_network.module)
    src = sac.target_qvalue_network_params if target else sac.qvalue_network_params
    with torch.no_grad():
        for name, p in net.named_parameters():
            p.copy_(src["module", name])
    return net.to_modules()


def _expected(actor, sac, data, seed, alpha_eff=0.02, gamma=0.995, eps=0.02):
    net = actor.module[0].module
    online, target = _members(sac, False), _members(sac, True)
    torch.manual_seed(seed)
    members = torch.randperm(E)[:2]
    a_next = data["next", "action"]
    loc, scale = net(data["next", "observation"])
    clipped = a_next.clamp(-1 + eps, 1 - eps)
    u = torch.atanh(clipped)
    logp = (torch.distributions.Normal(loc, scale).log_prob(u) - torch.log1p(-clipped.pow(2))).sum(-1)
    q_next = torch.stack([target[int(e)](torch.cat([data["next", "observation"], a_next], -1)).squeeze(-1)
                          for e in members])
    d = data["next", "terminated"].float().squeeze(-1)
    y = data["next", "reward"].squeeze(-1) + gamma * (1 - d) * (q_next.min(0).values - alpha_eff * logp)
    q = torch.stack([m(torch.cat([data["observation"], data["action"]], -1)).squeeze(-1) for m in online])
    valid = data["next_action_valid"] | data["next", "terminated"].squeeze(-1)
    err = (q - y).pow(2)[:, valid]
    return err.mean(), y


def test_loss_matches_formula():
    actor, sac, sarsa = _setup()
    data = _data()
    torch.manual_seed(3)
    out = sarsa(data)
    expected, y = _expected(actor, sac, data, seed=3)
    torch.testing.assert_close(out["loss_qvalue"], expected.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["valid_fraction"], torch.tensor(1.0))


def test_masking_rules():
    """Masked rows are ignored; terminated rows count (target = r) even without a next action."""
    actor, sac, sarsa = _setup()
    valid = torch.tensor([True, False, True, False, True, True])
    terminated = torch.tensor([[False], [False], [False], [True], [False], [False]])
    data = _data(valid=valid, terminated=terminated)
    data["next", "action"][1] = float("nan")  # a missing next action may be garbage
    data["next", "action"][3] = float("nan")
    torch.manual_seed(4)
    out = sarsa(data)
    assert torch.isfinite(out["loss_qvalue"])
    clean = data.clone()
    clean["next", "action"][1] = 0.0
    clean["next", "action"][3] = 0.0
    expected, _ = _expected(actor, sac, clean, seed=4)
    torch.testing.assert_close(out["loss_qvalue"], expected.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["valid_fraction"], torch.tensor(5 / 6))
    torch.manual_seed(4)
    y, mask, _ = sarsa.target_value(data)
    assert mask.tolist() == [True, False, True, True, True, True]
    torch.testing.assert_close(y[3], data["next", "reward"][3, 0])
    # changing a masked row changes nothing
    data2 = data.clone()
    data2["observation"][1] += 10.0
    data2["next", "reward"][1] += 10.0
    torch.manual_seed(4)
    torch.testing.assert_close(sarsa(data2)["loss_qvalue"], out["loss_qvalue"])


def test_all_rows_masked_gives_zero_differentiable_loss():
    _, _, sarsa = _setup()
    out = sarsa(_data(valid=torch.zeros(6, dtype=torch.bool)))
    assert out["loss_qvalue"].item() == 0.0
    out["loss_qvalue"].backward()


def test_with_add_next_action_trajectory():
    _, _, sarsa = _setup()
    traj = _data(n=6)
    traj["next", "done"] = torch.tensor([[False], [False], [True], [False], [False], [False]])
    traj["next", "truncated"] = traj["next", "done"].clone()
    del traj["next", "action"]
    del traj["next_action_valid"]
    add_next_action(traj)
    out = sarsa(traj)
    # rows 2 (truncated) and 5 (end of batch) have no next action
    torch.testing.assert_close(out["valid_fraction"], torch.tensor(4 / 6))


def test_gradients_only_to_critics_and_targets_untouched():
    actor, sac, sarsa = _setup()
    names = [n for n, _ in sarsa.named_parameters()]
    assert names and all(n.startswith("qvalue_network_params") for n in names)
    actor_before = copy.deepcopy(actor.state_dict())
    target_before = sac.target_qvalue_network_params.clone()
    optim = torch.optim.Adam(sarsa.parameters(), lr=1e-2)
    sarsa(_data())["loss_qvalue"].backward()
    assert all(p.grad is None for p in actor.parameters())
    assert sac.log_alpha.grad is None
    optim.step()
    for k, v in actor.state_dict().items():
        assert torch.equal(v, actor_before[k]), k
    for a, b in zip(sac.target_qvalue_network_params.values(True, True), target_before.values(True, True)):
        assert torch.equal(a, b)


def test_shares_params_and_targets_with_online_sac():
    _, sac, sarsa = _setup()
    assert sarsa.qvalue_network_params is sac.qvalue_network_params
    assert sarsa.target_qvalue_network_params is sac.target_qvalue_network_params
    optim = torch.optim.Adam(sarsa.parameters(), lr=1e-2)
    w_before = sac.qvalue_network_params["module", "weight1"].clone()
    sarsa(_data())["loss_qvalue"].backward()
    optim.step()
    assert not torch.equal(sac.qvalue_network_params["module", "weight1"], w_before)  # SAC sees the step
    t_before = sac.target_qvalue_network_params["module", "weight1"].clone()
    sarsa.update_target_params()
    online = sac.qvalue_network_params["module", "weight1"]
    torch.testing.assert_close(sac.target_qvalue_network_params["module", "weight1"],
                               0.99 * t_before + 0.01 * online)
    SoftUpdate(sarsa, tau=0.01).step()  # the stock updater works on the shared targets too
    # the state dict of the SAC loss carries the pretrained critic: nothing to copy by hand
    assert torch.equal(sac.state_dict()["qvalue_network_params.module.weight1"], online)


def test_defaults_follow_sac_loss():
    _, sac, sarsa = _setup()
    assert (sarsa.gamma, sarsa.sub_sample_len, sarsa.tau, sarsa.loss_function) == (0.995, 2, 0.01, "l2")
    assert sarsa.alpha_eff == 0.02 and sarsa.action_eps == 0.02
    _, _, other = _setup(gamma=0.9, sub_sample_len=3, alpha_eff=0.1)
    assert (other.gamma, other.sub_sample_len, other.alpha_eff) == (0.9, 3, 0.1)


def test_separate_frozen_actor():
    actor, sac, _ = _setup()
    bc_actor = copy.deepcopy(actor)
    with torch.no_grad():
        for p in actor.parameters():  # the online actor drifts; the BC actor must be the one used
            p.add_(1.0)
    sarsa = SoftSARSALoss(sac, actor_network=bc_actor)
    data = _data()
    torch.manual_seed(3)
    out = sarsa(data)
    expected, _ = _expected(bc_actor, sac, data, seed=3)
    torch.testing.assert_close(out["loss_qvalue"], expected.detach(), rtol=1e-5, atol=1e-5)


def test_set_keys_and_missing_mask():
    _, _, sarsa = _setup()
    data = _data()
    torch.manual_seed(0)
    ref = sarsa(data)["loss_qvalue"]
    sarsa.set_keys(next_action=("next", "demo_action"), next_action_valid="has_next", reward="r")
    renamed = data.clone()
    renamed["next", "demo_action"] = renamed["next"].pop("action")
    renamed["has_next"] = renamed.pop("next_action_valid")
    renamed["next", "r"] = renamed["next"].pop("reward")
    torch.manual_seed(0)
    torch.testing.assert_close(sarsa(renamed)["loss_qvalue"], ref)
    del renamed["has_next"]
    with pytest.raises(KeyError, match="AddNextAction"):
        sarsa(renamed)


@pytest.mark.parametrize("kwargs", [{"alpha_eff": -1.0}, {"action_eps": 0.0}, {"sub_sample_len": 9}])
def test_validation(kwargs):
    with pytest.raises(ValueError):
        _setup(**kwargs)
    with pytest.raises(ValueError, match="EnsembleSACLoss"):
        SoftSARSALoss(object())
