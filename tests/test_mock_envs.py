"""The learning parts on TorchRL's own mock env (``torchrl.testing.mocking_classes``), not only on the hand:
data from a stock ``Collector`` goes through the next-action postproc, the mixed replay (checked against
TorchRL's ``OfflineToOnlineReplayBuffer``) and all three losses, which train. The batches go in as the
collector yields them: no key is selected or excluded by hand."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from torchrl_mpc.data import MixedReplayBuffer, OFFLINE, ONLINE, add_next_action
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import BCPretrainLoss, EnsembleSACLoss, SoftSARSALoss

DIM = 7  # the mock env's observation and action size


def _collect(policy, frames: int, seed: int):
    torch.manual_seed(seed)
    env = TransformedEnv(ContinuousActionVecMockEnv(), InitTracker())
    env.set_seed(seed)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames)
    batch = next(iter(collector))
    collector.shutdown()
    return add_next_action(batch)


def _scripted():
    """A scripted scaffold controller: a plain TensorDictModule (no loc, scale or log-prob outputs)."""
    return TensorDictModule(lambda obs: (-0.5 * obs).clamp(-1, 1), in_keys=["observation"], out_keys=["action"])


def _keys(td):
    return {k if isinstance(k, tuple) else (k,) for k in td.keys(True, True)}


@pytest.fixture(scope="module")
def learner():
    torch.manual_seed(0)
    actor = make_actor(DIM, DIM, num_cells=(32, 32))
    critic = make_critic(DIM, DIM, num_cells=(32, 32), ensemble_size=4)
    return actor, critic


def test_mixed_replay_on_mock_env_data_draws_the_exact_split_like_offline_to_online(learner):
    actor, _ = learner
    offline, online = _collect(_scripted(), 64, seed=0), _collect(actor, 64, seed=1)
    extras = _keys(online) - _keys(offline)
    assert extras == {("loc",), ("scale",), ("action_log_prob",)}  # the actor's outputs
    rb_off = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb_off.extend(offline)
    mixed = MixedReplayBuffer(rb_off, online_capacity=1000, offline_ratio=0.3, batch_size=20)
    mixed.extend(online)  # as the collector yielded it
    sample = mixed.sample()
    assert sample["source"].tolist() == [OFFLINE] * 6 + [ONLINE] * 14
    assert _keys(sample) == _keys(offline) | {("source",)}
    # every row is a row of the side its tag names
    assert all((offline["observation"] == row).all(-1).any() for row in sample["observation"][:6])
    assert all((online["observation"] == row).all(-1).any() for row in sample["observation"][6:])

    # TorchRL's OfflineToOnlineReplayBuffer draws the same exact offline count (round(0.3 * 20) = 6);
    # ours adds the per-row source tag and runs without any offline data (the ablations without replay).
    # The stock buffer needs the online data cut to the offline keys by hand.
    rb_off2 = ReplayBuffer(storage=LazyTensorStorage(1000))
    rb_off2.extend(offline)
    stock = OfflineToOnlineReplayBuffer(rb_off2, online_storage=LazyTensorStorage(1000),
                                        offline_fraction=0.3, batch_size=20)
    stock.extend(online.exclude(*extras))
    drawn = stock.sample()
    from_offline = torch.stack([(offline["observation"] == row).all(-1).any() for row in drawn["observation"]])
    assert int(from_offline.sum()) == 6 and drawn.shape == sample.shape


@pytest.mark.parametrize("name", ["bc", "sarsa", "sac"])
def test_the_losses_train_on_mock_env_data(learner, name):
    actor, critic = learner
    data = _collect(actor, 64, seed=2)
    torch.manual_seed(3)
    sac = EnsembleSACLoss(actor, critic, gamma=0.9)
    loss = dict(bc=BCPretrainLoss(actor), sarsa=SoftSARSALoss(sac), sac=sac)[name]
    params = [p for p in loss.parameters() if p.requires_grad]
    optim = torch.optim.Adam(params, lr=1e-2)
    before = [p.detach().clone() for p in params]
    values = []
    for _ in range(30):
        out = loss(data.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        assert torch.isfinite(total)
        optim.zero_grad()
        total.backward()
        optim.step()
        if name != "bc":
            sac.update_target_params()
        values.append(float(out["loss_bc" if name == "bc" else "loss_qvalue"].detach()))
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, params))
    assert values[-1] < values[0], f"{name}: {values[0]:.4f} -> {values[-1]:.4f}"


def test_a_mock_env_batch_with_the_wrong_keys_is_refused_by_the_replay(learner):
    actor, _ = learner
    rb_off = ReplayBuffer(storage=LazyTensorStorage(100))
    rb_off.extend(_collect(_scripted(), 16, seed=0))
    mixed = MixedReplayBuffer(rb_off, online_capacity=100, offline_ratio=0.3, batch_size=4)
    wrong = TensorDict({"observation": torch.zeros(4, DIM)}, [4])
    with pytest.raises(ValueError, match="keys"):
        mixed.extend(wrong)
    # a collector batch without the next-action postproc lacks what the offline side holds
    torch.manual_seed(0)
    env = TransformedEnv(ContinuousActionVecMockEnv(), InitTracker())
    collector = Collector(env, actor, frames_per_batch=8, total_frames=8)
    raw = next(iter(collector))
    collector.shutdown()
    with pytest.raises(ValueError, match=r"lacks stored keys \['next.action', 'next_action_valid'\]"):
        mixed.extend(raw)
    assert len(mixed.online_buffer) == 0
