"""The learned drop predictor: fits a drop signal it can see, sets its false-alarm threshold, saves, and
makes the safety shield hand over where it warns."""
import math
import os
import re

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_mpc.collectors import MPC, POLICY
from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.measured_state import MEASURED_STATE_LAYOUT
from torchrl_mpc.modules import DropPredictor, SafetyShield, make_allegro_mpc
from torchrl_mpc.modules.drop_predictor import steps_to_drop
from torchrl_mpc.persistence import CheckpointError

HOLD = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])
_Y = MEASURED_STATE_LAYOUT["object_pos"].start + 1  # the object's y: where the prism slides out on the plant


def _episodes(n_episodes=60, steps=100, seed=0):
    """Noise, except that in every other episode the object's y drifts out over its last 10 steps, then it drops."""
    rng = np.random.default_rng(seed)
    n = n_episodes * steps
    measured = rng.normal(size=(n, 62)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 16)).astype(np.float32)
    episode, step = np.repeat(np.arange(n_episodes), steps), np.tile(np.arange(steps), n_episodes)
    dropped_at = {e: steps - 1 for e in range(0, n_episodes, 2)}
    to_drop = steps_to_drop(episode, dropped_at, step)
    measured[to_drop <= 10, _Y] -= 6.0
    return measured, actions, to_drop, episode


def test_steps_to_drop_counts_down_to_each_episodes_drop():
    to_drop = steps_to_drop(np.array([3, 3, 3, 5]), {3: 2}, np.array([0, 1, 2, 0]))
    assert to_drop[:3].tolist() == [2, 1, 0] and to_drop[3] == np.iinfo(np.int32).max


def test_the_predictor_learns_a_visible_drop_signal_and_keeps_its_false_alarm_rate():
    predictor, report = DropPredictor.fit(*_episodes(), horizon=10, false_alarm_rate=0.01, iterations=300)
    assert report["roc_auc"] > 0.98
    assert report["false_alarm_rate"] <= 0.02 and math.isfinite(report["threshold"])
    assert report["held_out_drops"] == 8 and report["warned_ahead"][5] == 1.0  # 30 dropping episodes, 25 % held out
    fresh = _episodes(seed=1)
    warned = predictor.warns(torch.as_tensor(fresh[0]), torch.as_tensor(fresh[1])).numpy()
    assert warned[fresh[2] <= 10].mean() > 0.9 and warned[fresh[2] > 30].mean() < 0.05


def test_the_predictor_saves_and_loads(tmp_path):
    predictor, _ = DropPredictor.fit(*_episodes(), horizon=10, iterations=20)
    predictor.save(tmp_path / "p.pt")
    loaded = DropPredictor.load(tmp_path / "p.pt")
    x, a = torch.randn(5, 62), torch.rand(5, 16)
    assert torch.equal(loaded(x, a), predictor(x, a)) and float(loaded.threshold) == float(predictor.threshold)
    assert loaded.horizon == 10


def test_bad_fits_and_files_are_refused(tmp_path):
    measured, actions, to_drop, episode = _episodes()
    with pytest.raises(ValueError, match="one row per step"):
        DropPredictor.fit(measured, actions[:-1], to_drop, episode)
    with pytest.raises(ValueError, match="at least 4 episodes that drop"):
        DropPredictor.fit(measured, actions, np.full_like(to_drop, np.iinfo(np.int32).max), episode)
    with pytest.raises(ValueError, match="false_alarm_rate and held_out must lie in"):
        DropPredictor.fit(measured, actions, to_drop, episode, false_alarm_rate=0.0)
    with pytest.raises(ValueError, match="62-entry measured state and a 16-joint action"):
        DropPredictor()(torch.zeros(3, 60), torch.zeros(3, 16))
    with pytest.raises(ValueError, match="horizon must be a positive"):
        DropPredictor(horizon=0)
    with pytest.raises(FileNotFoundError, match="fit_drop_predictor.py"):
        DropPredictor.load(tmp_path / "missing.pt")
    torch.save({"actor": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a DropPredictor file"):
        DropPredictor.load(tmp_path / "other.pt")


class _Payload:
    """Runs a shell command if unpickled with plain pickle (a crafted predictor file)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def test_a_crafted_or_damaged_predictor_file_is_refused_naming_it(tmp_path):
    marker = tmp_path / "pwned"
    torch.save(dict(horizon=10, num_cells=[8], state_dict=_Payload(marker)), tmp_path / "crafted.pt")
    with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / "crafted.pt"))) as refused:
        DropPredictor.load(tmp_path / "crafted.pt")
    assert "would need unpickling" in str(refused.value) and not marker.exists()
    (tmp_path / "garbled.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / "garbled.pt"))):
        DropPredictor.load(tmp_path / "garbled.pt")
    torch.save(dict(horizon=10, num_cells=[8], state_dict={"w": torch.ones(2)}), tmp_path / "other_shape.pt")
    with pytest.raises(ValueError, match=re.escape(str(tmp_path / "other_shape.pt"))):
        DropPredictor.load(tmp_path / "other_shape.pt")


@pytest.fixture(scope="module")
def mpc():
    return make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, seed=0)


def _always(warn: bool) -> DropPredictor:
    predictor = DropPredictor()
    predictor.threshold.fill_(-math.inf if warn else math.inf)
    return predictor


def test_the_shield_hands_over_where_the_predictor_warns(mpc, tmp_path):
    env = make_env("rotation", gap="nominal", seed=0, max_episode_steps=40)
    # HOLD is safe on the twin (the look-ahead alone never intervenes on it); a warning predictor still hands over
    shield = SafetyShield(HOLD, mpc, lookahead=3, chunk_length=4, drop_predictor=_always(True))
    rollout = env.rollout(8, shield)
    assert rollout["shield_intervened"].tolist() == [True, False, False, False] * 2
    assert rollout["controller"].tolist() == [MPC] * 8
    assert shield.stats["interventions"] == shield.stats["predictor_interventions"] == 2
    # a predictor that never warns leaves the safe policy alone; one loaded from a path works the same
    _always(False).save(tmp_path / "quiet.pt")
    quiet = SafetyShield(HOLD, mpc, lookahead=3, drop_predictor=str(tmp_path / "quiet.pt"))
    assert env.rollout(5, quiet)["controller"].tolist() == [POLICY] * 5
    assert quiet.stats["predictor_interventions"] == 0


def test_the_shield_refuses_a_drop_predictor_of_another_kind(mpc):
    with pytest.raises(TypeError, match="drop_predictor must be a DropPredictor or the path of one"):
        SafetyShield(HOLD, mpc, drop_predictor=object())
