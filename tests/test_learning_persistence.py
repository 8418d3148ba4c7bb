"""Crash-safe persistence of learner state and replay buffers."""
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, ReplayBuffer

from torchrl_mpc.data import (
    MixedReplayBuffer,
    atomic_torch_save,
    load_learner_state,
    load_replay_buffer,
    save_learner_state,
    save_replay_buffer,
)
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss


def _learner(seed):
    torch.manual_seed(seed)
    loss = EnsembleSACLoss(make_actor(3, 2, num_cells=(8,)), make_critic(3, 2, num_cells=(8,), ensemble_size=3))
    optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
    return loss, optim


def _batch(n=8):
    return TensorDict({"observation": torch.randn(n, 3), "action": torch.rand(n, 2) * 2 - 1,
                       "next": {"observation": torch.randn(n, 3), "reward": torch.randn(n, 1),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def _step(loss, optim, batch):
    optim.zero_grad()
    out = loss(batch)
    (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
    optim.step()
    loss.update_target_params()


def test_learner_state_round_trip(tmp_path):
    loss, optim = _learner(0)
    batch = _batch()
    for _ in range(3):
        _step(loss, optim, batch)
    path = save_learner_state(tmp_path / "ckpt" / "learner.pt", loss=loss, optim=optim, updates=3, phase="online")
    assert path.exists() and not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    loss2, optim2 = _learner(1)
    extra = load_learner_state(path, loss=loss2, optim=optim2)
    assert extra == {"updates": 3, "phase": "online"}
    for (k, a), b in zip(loss.state_dict().items(), loss2.state_dict().values()):
        assert torch.equal(a, b), k  # online, target and alpha
    # the restored learner continues exactly like the original
    torch.manual_seed(7)
    _step(loss, optim, batch)
    torch.manual_seed(7)
    _step(loss2, optim2, batch)
    for a, b in zip(loss.state_dict().values(), loss2.state_dict().values()):
        torch.testing.assert_close(a, b)
    with pytest.raises(KeyError, match="no entries"):
        load_learner_state(path, critic_optim=optim2)


def test_failed_save_keeps_previous_checkpoint(tmp_path):
    path = tmp_path / "x.pt"
    atomic_torch_save({"v": torch.ones(2)}, path)

    class Boom:
        def __reduce__(self):
            raise RuntimeError("crash while writing")

    with pytest.raises(RuntimeError, match="crash"):
        atomic_torch_save({"v": Boom()}, path)
    assert torch.equal(torch.load(path, weights_only=True)["v"], torch.ones(2))
    assert os.listdir(tmp_path) == ["x.pt"]  # no temp file left behind


def _rb(storage_cls, n=0):
    rb = ReplayBuffer(storage=storage_cls(50), sampler=RandomSampler())
    if n:
        rb.extend(TensorDict({"obs": torch.arange(n, dtype=torch.float32).unsqueeze(-1)}, [n]))
    return rb


@pytest.mark.parametrize("storage_cls", [LazyTensorStorage, LazyMemmapStorage])
def test_replay_buffer_save_load_resave(tmp_path, storage_cls):
    rb = _rb(storage_cls, 10)
    path = tmp_path / "buffers" / "online"
    save_replay_buffer(rb, path)
    loaded = load_replay_buffer(_rb(storage_cls), path)
    assert len(loaded) == 10
    torch.testing.assert_close(loaded[:10]["obs"], rb[:10]["obs"])
    # saving again replaces the previous dump; the buffer loaded from it keeps working
    loaded.extend(TensorDict({"obs": torch.full((5, 1), 99.0)}, [5]))
    save_replay_buffer(loaded, path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["online"]
    assert len(loaded.sample(4)) == 4
    again = load_replay_buffer(_rb(storage_cls), path)
    assert len(again) == 15 and again[14]["obs"].item() == 99.0


def test_replay_buffer_recovers_from_interrupted_swap(tmp_path):
    path = tmp_path / "rb"
    save_replay_buffer(_rb(LazyTensorStorage, 4), path)
    os.replace(path, path.with_name("rb.old"))  # a crash between "old aside" and "new in place"
    assert len(load_replay_buffer(_rb(LazyTensorStorage), path)) == 4
    with pytest.raises(FileNotFoundError):
        load_replay_buffer(_rb(LazyTensorStorage), tmp_path / "missing")


def test_failed_buffer_save_keeps_previous_dump(tmp_path):
    path = tmp_path / "rb"
    save_replay_buffer(_rb(LazyTensorStorage, 4), path)

    class Broken:
        def dumps(self, p):
            os.makedirs(p)
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        save_replay_buffer(Broken(), path)
    assert sorted(os.listdir(tmp_path)) == ["rb"]
    assert len(load_replay_buffer(_rb(LazyTensorStorage), path)) == 4


def test_mixed_replay_through_atomic_save(tmp_path):
    offline = _rb(LazyTensorStorage, 20)
    rb = MixedReplayBuffer(offline, online_capacity=50, batch_size=10)
    rb.extend(TensorDict({"obs": torch.full((8, 1), -1.0)}, [8]))
    save_replay_buffer(rb, tmp_path / "mixed")
    fresh = MixedReplayBuffer(_rb(LazyTensorStorage, 1), online_capacity=50)
    load_replay_buffer(fresh, tmp_path / "mixed")
    assert len(fresh.online_buffer) == 8 and len(fresh.offline_buffer) == 20 and fresh.batch_size == 10
