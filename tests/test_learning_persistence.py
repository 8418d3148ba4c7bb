"""Crash-safe persistence of learner state and replay buffers (tensors + JSON, no pickle)."""
import os

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, ReplayBuffer

from torchrl_mpc.data import MixedReplayBuffer
from torchrl_mpc.persistence import (
    CheckpointStore,
    atomic_torch_save,
    load_buffer,
    load_learner_state,
    save_buffer,
    save_learner_state,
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


def _rb(storage_cls, n=0, capacity=50):
    rb = ReplayBuffer(storage=storage_cls(capacity), sampler=RandomSampler())
    if n:
        rb.extend(TensorDict({"obs": torch.arange(n, dtype=torch.float32).unsqueeze(-1),
                              "next": {"r": torch.ones(n, 1)}}, [n]))
    return rb


@pytest.mark.parametrize("storage_cls", [LazyTensorStorage, LazyMemmapStorage])
def test_replay_buffer_save_load_resave(tmp_path, storage_cls):
    rb = _rb(storage_cls, 10)
    path = tmp_path / "buffers" / "online"
    save_buffer(rb, path, meta={"episodes": 2})
    loaded = _rb(storage_cls)
    assert load_buffer(loaded, path)["episodes"] == 2
    assert len(loaded) == 10
    torch.testing.assert_close(loaded[:10]["obs"], rb[:10]["obs"])
    # saving again adds a generation; the buffer loaded from it keeps working
    loaded.extend(TensorDict({"obs": torch.full((5, 1), 99.0), "next": {"r": torch.ones(5, 1)}}, [5]))
    save_buffer(loaded, path)
    assert len(loaded.sample(4)) == 4
    again = _rb(storage_cls)
    load_buffer(again, path)
    assert len(again) == 15 and again[14]["obs"].item() == 99.0


def test_only_filled_rows_are_saved_and_the_ring_state_is_restored(tmp_path):
    rb = _rb(LazyTensorStorage, 13, capacity=10)  # wrapped: cursor 3, 13 writes
    save_buffer(rb, tmp_path / "rb", chunk_rows=4)
    gen = CheckpointStore(tmp_path / "rb").load()
    assert sorted(f for f in gen.files if "chunk" in f) == [f"buffer/chunk-{i:05d}.pt" for i in range(3)]
    fresh = _rb(LazyTensorStorage, capacity=10)
    load_buffer(fresh, tmp_path / "rb")
    assert torch.equal(fresh[:10]["obs"], rb[:10]["obs"]) and fresh._writer.state_dict() == rb._writer.state_dict()
    fresh.extend(TensorDict({"obs": torch.full((1, 1), -1.0), "next": {"r": torch.ones(1, 1)}}, [1]))
    assert fresh[3]["obs"].item() == -1.0  # the next write lands where the original's would


def test_mixed_replay_dumps_and_loads_without_pickle(tmp_path):
    offline = _rb(LazyTensorStorage, 20)
    rb = MixedReplayBuffer(offline, online_capacity=50, batch_size=10)
    rb.extend(TensorDict({"obs": torch.full((8, 1), -1.0), "next": {"r": torch.ones(8, 1)}}, [8]))
    rb.dumps(tmp_path / "mixed")
    assert not list((tmp_path / "mixed").rglob("*.pkl"))
    fresh = MixedReplayBuffer(_rb(LazyTensorStorage), offline_ratio=0.0, online_capacity=50)  # settings come from the dump
    fresh.loads(tmp_path / "mixed")
    assert len(fresh.online_buffer) == 8 and len(fresh.offline_buffer) == 20
    assert (fresh.batch_size, fresh.offline_ratio) == (10, 0.3)
