"""Next-action postproc, return-weighted episode sampler and the exact-ratio mixed replay."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, RandomSampler, ReplayBuffer, TensorDictReplayBuffer

from torchrl_mpc.data import (
    AddNextAction,
    MixedReplayBuffer,
    OFFLINE,
    ONLINE,
    ReturnWeightedEpisodeSampler,
    add_next_action,
)


# -- next action ---------------------------------------------------------------------------------
def _traj(done, terminated=None, truncated=None, traj_ids=None, act_dim=2):
    done = torch.as_tensor(done, dtype=torch.bool)
    shape = done.shape
    action = torch.arange(done.numel() * act_dim, dtype=torch.float32).reshape(*shape, act_dim) + 1
    nxt = {"done": done.unsqueeze(-1)}
    if terminated is not None:
        nxt["terminated"] = torch.as_tensor(terminated, dtype=torch.bool).unsqueeze(-1)
    if truncated is not None:
        nxt["truncated"] = torch.as_tensor(truncated, dtype=torch.bool).unsqueeze(-1)
    td = TensorDict({"action": action, "next": nxt}, list(shape))
    if traj_ids is not None:
        td["collector", "traj_ids"] = torch.as_tensor(traj_ids)
    return td


class TestNextAction:
    def test_shift_and_mask(self):
        td = add_next_action(_traj([0, 0, 1, 0, 0], terminated=[0, 0, 1, 0, 0], truncated=[0] * 5))
        assert td["next_action_valid"].tolist() == [True, True, False, True, False]
        torch.testing.assert_close(td["next", "action"][0], td["action"][1])
        torch.testing.assert_close(td["next", "action"][3], td["action"][4])
        assert torch.count_nonzero(td["next", "action"][2]) == 0  # invalid rows hold zeros
        assert torch.count_nonzero(td["next", "action"][4]) == 0

    def test_truncation_masks(self):
        td = add_next_action(_traj([0, 1, 0], terminated=[0, 0, 0], truncated=[0, 1, 0]))
        assert td["next_action_valid"].tolist() == [True, False, False]

    def test_terminated_or_truncated_without_done_key(self):
        td = _traj([0, 0, 0, 0], terminated=[0, 1, 0, 0], truncated=[0, 0, 1, 0])
        del td["next", "done"]
        assert add_next_action(td)["next_action_valid"].tolist() == [True, False, False, False]
        del td["next", "terminated"], td["next", "truncated"]
        with pytest.raises(KeyError, match="done keys"):
            add_next_action(td)

    def test_traj_id_change(self):
        td = add_next_action(_traj([0, 0, 0, 0], traj_ids=[4, 4, 5, 5]))
        assert td["next_action_valid"].tolist() == [True, False, True, False]

    def test_batched_envs_time_last(self):
        done = torch.tensor([[0, 1, 0, 0], [0, 0, 0, 1]], dtype=torch.bool)
        td = AddNextAction()(_traj(done))
        assert td["next_action_valid"].tolist() == [[True, False, True, False], [True, True, True, False]]
        torch.testing.assert_close(td["next", "action"][1, 0], td["action"][1, 1])

    def test_custom_keys(self):
        td = TensorDict({"act": torch.randn(3, 1), "next": {"done": torch.zeros(3, 1, dtype=torch.bool)}}, [3])
        add_next_action(td, action_key="act", next_action_key=("next", "act"), valid_key="ok")
        assert td["ok"].tolist() == [True, True, False]
        assert ("next", "act") in td.keys(True)

    def test_needs_time_dim(self):
        with pytest.raises(ValueError, match="time dimension"):
            add_next_action(TensorDict({"action": torch.zeros(2)}, []))


# -- return-weighted episode sampler ----------------------------------------------------------------
def _episodes(lengths, returns):
    ids = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    # a RewardSum-style running return, whose last value is the episode return
    running = torch.cat([torch.linspace(0, r, n) for n, r in zip(lengths, returns)])
    return TensorDict({
        "collector": {"traj_ids": ids},
        "next": {"episode_reward": running.unsqueeze(-1), "reward": torch.ones(len(ids), 1)},
        "step": torch.cat([torch.arange(n) for n in lengths]),
    }, [len(ids)])


def _sampler_rb(sampler, data, seed=0):
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), sampler=sampler, generator=torch.Generator().manual_seed(seed))
    rb.extend(data)
    return rb


class TestReturnWeightedSampler:
    LENGTHS, RETURNS = [5, 8, 3, 6], [1.0, 3.0, 0.0, 2.0]

    @pytest.mark.parametrize("temperature", [0.5, 1.0, 4.0])
    def test_empirical_probabilities_match_softmax(self, temperature):
        sampler = ReturnWeightedEpisodeSampler(temperature=temperature)
        rb = _sampler_rb(sampler, _episodes(self.LENGTHS, self.RETURNS))
        expected = torch.softmax(torch.tensor(self.RETURNS) / temperature, 0)
        ids, returns, probs = sampler.episode_probabilities(rb.storage)
        torch.testing.assert_close(returns.float(), torch.tensor(self.RETURNS))
        torch.testing.assert_close(probs, expected)
        n = 20_000
        drawn = rb.sample(n)["collector", "traj_ids"]
        empirical = torch.bincount(drawn, minlength=4).float() / n
        assert (empirical - expected).abs().max() < 0.015  # ~4 sigma at n = 20k

    def test_uniform_within_episode(self):
        sampler = ReturnWeightedEpisodeSampler()
        rb = _sampler_rb(sampler, _episodes(self.LENGTHS, self.RETURNS))
        sample = rb.sample(20_000)
        steps = sample["step"][sample["collector", "traj_ids"] == 1]  # 8 steps
        freq = torch.bincount(steps, minlength=8).float() / len(steps)
        assert (freq - 1 / 8).abs().max() < 0.02

    def test_top_k(self):
        sampler = ReturnWeightedEpisodeSampler(top_k=2, temperature=1.0)
        rb = _sampler_rb(sampler, _episodes(self.LENGTHS, self.RETURNS))
        _, _, probs = sampler.episode_probabilities(rb.storage)
        expected = torch.softmax(torch.tensor([3.0, 2.0]), 0)
        torch.testing.assert_close(probs, torch.tensor([0.0, expected[0], 0.0, expected[1]]))
        assert set(rb.sample(2000)["collector", "traj_ids"].tolist()) == {1, 3}

    def test_sum_reduction_and_custom_keys(self):
        data = _episodes(self.LENGTHS, self.RETURNS)
        data["ep"] = data["collector", "traj_ids"] + 10
        sampler = ReturnWeightedEpisodeSampler(episode_key="ep", return_key=("next", "reward"),
                                               return_reduction="sum")
        rb = _sampler_rb(sampler, data)
        ids, returns, _ = sampler.episode_probabilities(rb.storage)
        assert ids.tolist() == [10, 11, 12, 13]
        assert returns.tolist() == [5.0, 8.0, 3.0, 6.0]

    def test_table_refreshes_after_writes(self):
        sampler = ReturnWeightedEpisodeSampler()
        rb = _sampler_rb(sampler, _episodes([3], [1.0]))
        assert sampler.episode_probabilities(rb.storage)[0].tolist() == [0]
        more = _episodes([3, 3], [1.0, 5.0])
        rb.extend(more[3:])  # episode id 1
        ids, _, probs = sampler.episode_probabilities(rb.storage)
        assert ids.tolist() == [0, 1] and probs[1] > probs[0]

    def test_persistence(self, tmp_path):
        sampler = ReturnWeightedEpisodeSampler(episode_key=("a", "b"), temperature=2.5, top_k=3,
                                               return_reduction="max")
        sampler.dumps(tmp_path / "s")
        other = ReturnWeightedEpisodeSampler()
        other.loads(tmp_path / "s")
        assert other.state_dict() == sampler.state_dict()
        other.load_state_dict(ReturnWeightedEpisodeSampler().state_dict())
        assert other.temperature == 1.0 and other.top_k is None
        # through a stock buffer round trip
        rb = _sampler_rb(ReturnWeightedEpisodeSampler(temperature=0.7), _episodes(self.LENGTHS, self.RETURNS))
        rb.dumps(tmp_path / "rb")
        rb2 = ReplayBuffer(storage=LazyTensorStorage(1000), sampler=ReturnWeightedEpisodeSampler())
        rb2.loads(tmp_path / "rb")
        assert rb2.sampler.temperature == 0.7 and len(rb2) == len(rb)
        torch.testing.assert_close(rb2.sampler.episode_probabilities(rb2.storage)[2],
                                   rb.sampler.episode_probabilities(rb.storage)[2])

    @pytest.mark.parametrize("kwargs", [{"temperature": 0.0}, {"top_k": 0}, {"return_reduction": "median"}])
    def test_validation(self, kwargs):
        with pytest.raises(ValueError):
            ReturnWeightedEpisodeSampler(**kwargs)

    def test_empty_storage(self):
        rb = ReplayBuffer(storage=LazyTensorStorage(10), sampler=ReturnWeightedEpisodeSampler())
        with pytest.raises(RuntimeError):
            rb.sample(3)


# -- mixed replay ------------------------------------------------------------------------------
def _leaf_keys(td):
    return {k if isinstance(k, tuple) else (k,) for k in td.keys(True, True)}


def _rows(n, offset=0.0, extra=None):
    td = TensorDict({"observation": torch.randn(n, 3) + offset, "action": torch.rand(n, 2),
                     "next": {"reward": torch.full((n, 1), offset)}}, [n])
    if extra:
        td[extra] = torch.zeros(n)
    return td


def _offline(n=100, storage=LazyTensorStorage):
    rb = ReplayBuffer(storage=storage(1000), sampler=RandomSampler())
    rb.extend(_rows(n, offset=1.0))  # offline rows have reward 1, online rows reward 0
    return rb


class TestMixedReplay:
    @pytest.mark.parametrize("batch_size,n_off", [(10, 3), (256, 77), (257, 77), (1, 0), (2, 1)])
    def test_exact_split(self, batch_size, n_off):
        rb = MixedReplayBuffer(_offline(), online_capacity=1000, offline_ratio=0.3)
        rb.extend(_rows(500))
        assert rb.split(batch_size) == (n_off, batch_size - n_off)
        for _ in range(3):
            sample = rb.sample(batch_size)
            assert sample.batch_size == (batch_size,)
            source = sample["source"]
            assert int((source == OFFLINE).sum()) == n_off
            # the tag is right: offline rows carry reward 1
            assert torch.equal(sample["next", "reward"].squeeze(-1), (source == OFFLINE).float())

    def test_ratio_zero(self):
        rb = MixedReplayBuffer(None, online_capacity=100, offline_ratio=0.0, batch_size=16)
        assert not rb.can_sample()
        with pytest.raises(RuntimeError, match="no offline fallback"):
            rb.sample()
        rb.extend(_rows(20))
        sample = rb.sample()
        assert (sample["source"] == ONLINE).all() and len(rb) == 20
        # an offline buffer given with ratio 0 is never sampled
        rb = MixedReplayBuffer(_offline(), online_capacity=100, offline_ratio=0.0, batch_size=16)
        rb.extend(_rows(20))
        assert (rb.sample()["next", "reward"] == 0).all()

    def test_warm_up_is_offline_only(self):
        rb = MixedReplayBuffer(_offline(), online_capacity=100, offline_ratio=0.3, batch_size=10)
        assert rb.can_sample() and not rb.is_mixing()
        assert (rb.sample()["source"] == OFFLINE).all()
        rb.extend(_rows(6))  # online share of 10 is 7
        assert (rb.sample()["source"] == OFFLINE).all()
        rb.extend(_rows(1))
        assert rb.is_mixing() and int((rb.sample()["source"] == OFFLINE).sum()) == 3
        rb2 = MixedReplayBuffer(_offline(), online_capacity=100, batch_size=10, min_online=2)
        rb2.extend(_rows(2))
        assert rb2.is_mixing()

    def test_writes_go_online_only(self):
        offline = _offline()
        rb = MixedReplayBuffer(offline, online_capacity=100)
        rb.extend(_rows(5))
        rb.extend(_rows(6).reshape(2, 3))  # collector [envs, T] batches are flattened
        assert len(offline) == 100 and len(rb.online_buffer) == 11 and len(rb) == 111

    def test_selected_transitions_are_stored_as_they_are(self):
        # The runners extend with rows already cut to the offline keys: those go in unchanged.
        rb = MixedReplayBuffer(_offline(), online_capacity=100)
        rows = _rows(7)
        rb.extend(rows)
        stored = rb.online_buffer[:7]
        assert _leaf_keys(stored) == _leaf_keys(rows)
        for key in rows.keys(True, True):
            assert torch.equal(stored[key], rows[key])

    def test_extra_keys_of_the_data_are_not_stored(self):
        rb = MixedReplayBuffer(_offline(), online_capacity=100, batch_size=10)
        assert rb.stored_keys == ["action", "observation", ("next", "reward")]
        batch = _rows(20, extra="extra")
        batch["collector", "traj_ids"] = torch.zeros(20, dtype=torch.long)  # a collector's bookkeeping
        rb.extend(batch)
        assert _leaf_keys(rb.online_buffer[:20]) == {("observation",), ("action",), ("next", "reward")}
        sample = rb.sample()
        assert _leaf_keys(sample) == {("observation",), ("action",), ("next", "reward"), ("source",)}
        assert int((sample["source"] == ONLINE).sum()) == 7  # the online rows are there, without the extras

    def test_missing_stored_keys_are_a_clear_error(self):
        rb = MixedReplayBuffer(_offline(), online_capacity=100)
        with pytest.raises(ValueError, match=r"lacks stored keys \['action'\].*the offline buffer's keys"):
            rb.extend(_rows(5).exclude("action"))
        with pytest.raises(ValueError, match=r"lacks stored keys \['next.reward'\]"):
            rb.extend(_rows(5, extra="extra").exclude(("next", "reward")))
        assert len(rb.online_buffer) == 0  # nothing was written

    @pytest.mark.parametrize("key,value,match", [
        ("action", torch.rand(5, 3), r"action: \(3,\) torch.float32 \(stored: \(2,\) torch.float32\)"),
        ("action", torch.rand(5, 2, dtype=torch.float64), r"action: \(2,\) torch.float64"),
        (("next", "reward"), torch.zeros(5), r"next.reward: \(\) torch.float32 \(stored: \(1,\)"),
    ])
    def test_another_row_shape_or_dtype_is_a_clear_error(self, key, value, match):
        rb = MixedReplayBuffer(_offline(), online_capacity=100)
        bad = _rows(5)
        bad.set(key, value)
        with pytest.raises(ValueError, match=match):
            rb.extend(bad)
        assert len(rb.online_buffer) == 0

    def test_without_an_offline_buffer_the_first_batch_fixes_the_keys(self):
        rb0 = MixedReplayBuffer(None, online_capacity=100, offline_ratio=0.0, batch_size=4)
        assert rb0.stored_keys is None
        rb0.extend(_rows(5))
        rb0.extend(_rows(5, extra="extra"))  # more than the first batch: the extra is not stored
        assert len(rb0.online_buffer) == 10 and "extra" not in rb0.online_buffer[:10].keys()
        with pytest.raises(ValueError, match=r"lacks stored keys \['action'\].*the first batch's"):
            rb0.extend(_rows(5).exclude("action"))

    def test_declared_keys(self):
        offline = _offline()
        rb = MixedReplayBuffer(offline, online_capacity=100, batch_size=10, keys=["observation", "next"])
        assert rb.stored_keys == ["observation", ("next", "reward")]  # a sub-tensordict stands for its leaves
        rb.extend(_rows(10).exclude("action"))  # the offline buffer's action is not needed
        sample = rb.sample()
        assert _leaf_keys(sample) == {("observation",), ("next", "reward"), ("source",)}
        assert torch.equal(sample["next", "reward"].squeeze(-1), (sample["source"] == OFFLINE).float())
        with pytest.raises(ValueError, match=r"offline buffer lacks declared keys \['episode_id'\]"):
            MixedReplayBuffer(offline, keys=["observation", "episode_id"])
        with pytest.raises(TypeError, match="sequence of keys"):
            MixedReplayBuffer(offline, keys="observation")
        with pytest.raises(ValueError, match="at least one key"):
            MixedReplayBuffer(offline, keys=[])
        # declared with no offline buffer: the first batch must hold them
        rb0 = MixedReplayBuffer(None, offline_ratio=0.0, online_capacity=100, keys=[("next", "reward"), "action"])
        assert rb0.stored_keys is None
        with pytest.raises(ValueError, match=r"data lacks declared keys \['action'\]"):
            rb0.extend(_rows(3).exclude("action"))
        rb0.extend(_rows(3, extra="extra"))
        assert rb0.stored_keys == ["action", ("next", "reward")]

    def test_a_tensordict_replay_buffer_offline_side_works_with_declared_keys(self):
        # Its rows carry its own "index" entry; with the keys declared the merged batch holds those only.
        offline = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        offline.extend(_rows(50, offset=1.0))
        with pytest.raises(ValueError, match=r"lacks stored keys \['index'\]"):
            MixedReplayBuffer(offline, online_capacity=100).extend(_rows(20))
        rb = MixedReplayBuffer(offline, online_capacity=100, batch_size=10, keys=["observation", "action", "next"])
        rb.extend(_rows(20))
        sample = rb.sample()
        assert "index" not in sample.keys() and int((sample["source"] == OFFLINE).sum()) == 3

    @pytest.mark.parametrize("ratio", [-0.1, 1.0, 1.5, "0.3"])
    def test_ratio_validation(self, ratio):
        with pytest.raises(ValueError, match="offline_ratio"):
            MixedReplayBuffer(_offline(), offline_ratio=ratio)

    def test_offline_required_for_positive_ratio(self):
        with pytest.raises(ValueError, match="needs an offline_buffer"):
            MixedReplayBuffer(None, offline_ratio=0.3)
        with pytest.raises(ValueError, match="empty"):
            MixedReplayBuffer(ReplayBuffer(storage=LazyTensorStorage(10)), offline_ratio=0.3)

    @pytest.mark.parametrize("storage", [LazyTensorStorage, LazyMemmapStorage])
    def test_dumps_loads_round_trip(self, tmp_path, storage):
        online = ReplayBuffer(storage=storage(100), sampler=RandomSampler())
        rb = MixedReplayBuffer(_offline(storage=storage), online_buffer=online, offline_ratio=0.25, batch_size=8)
        rb.extend(_rows(30))
        rb.dumps(tmp_path / "mixed")
        fresh = MixedReplayBuffer(_offline(n=1, storage=storage),
                                  online_buffer=ReplayBuffer(storage=storage(100), sampler=RandomSampler()))
        fresh.loads(tmp_path / "mixed")
        assert (fresh.offline_ratio, fresh.batch_size) == (0.25, 8)
        assert len(fresh.online_buffer) == 30 and len(fresh.offline_buffer) == 100
        torch.testing.assert_close(fresh.online_buffer[:30]["observation"], rb.online_buffer[:30]["observation"])
        assert int((fresh.sample()["source"] == OFFLINE).sum()) == 2

    def test_state_dict_round_trip(self):
        rb = MixedReplayBuffer(_offline(), online_capacity=100, offline_ratio=0.4, batch_size=5)
        rb.extend(_rows(10))
        fresh = MixedReplayBuffer(_offline(n=1), online_capacity=100)
        fresh.load_state_dict(rb.state_dict())
        assert len(fresh.online_buffer) == 10 and len(fresh.offline_buffer) == 100 and fresh.offline_ratio == 0.4
        torch.testing.assert_close(fresh.online_buffer[:10]["observation"], rb.online_buffer[:10]["observation"])

    def test_declared_keys_are_saved_and_older_states_load(self, tmp_path):
        rb = MixedReplayBuffer(_offline(), online_capacity=100, batch_size=5, keys=["observation", "action"])
        rb.extend(_rows(10))
        rb.dumps(tmp_path / "mixed")
        fresh = MixedReplayBuffer(_offline(n=1), online_capacity=100)
        fresh.loads(tmp_path / "mixed")
        assert fresh.stored_keys == ["action", "observation"]
        with pytest.raises(ValueError, match=r"lacks stored keys \['action'\]"):
            fresh.extend(_rows(3).exclude("action"))
        fresh = MixedReplayBuffer(_offline(n=1), online_capacity=100)
        fresh.load_state_dict(rb.state_dict())
        assert fresh.stored_keys == ["action", "observation"]
        # a state written before keys could be declared has no "keys" entry: the buffer keeps its own
        state = rb.state_dict()
        del state["config"]["keys"]
        fresh = MixedReplayBuffer(_offline(n=1), online_capacity=100)
        fresh.load_state_dict(state)
        assert fresh.stored_keys == ["action", "observation", ("next", "reward")]
