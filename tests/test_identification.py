"""Recording a hand and fitting its joint parameters back: a lab's identification, checked on a plant of known truth."""
import argparse
import dataclasses
import io

import numpy as np
import pytest
import torch

from torchrl_mpc.envs import HandRecorder, HandRecording, RotationEnv, identify
from torchrl_mpc.envs.hardware import MujocoPlant
from torchrl_mpc.envs.identification import MIN_TICKS, excitation_targets, record_excitation
from torchrl_mpc.envs.reality_gap import get_preset
from torchrl_mpc.envs.recording import RecordingError
from torchrl_mpc.envs.scene import HOME_QPOS

# The truth: hardware-v2's hand (elliptic cone, V4 torque caps, armature 0.0015, joint friction 0.02) with its gain
# and damping fixed off nominal, no latency, and hardware-like's encoder noise (0.005 rad) left in.
V2 = get_preset("hardware-v2")
TRUTH = dict(gain_scale=0.8, damping_scale=1.2, armature=V2.model.armature, frictionloss=V2.model.frictionloss)
TRUTH_GAP = dataclasses.replace(V2, gain_scale=(0.8, 0.8), damping_scale=(1.2, 1.2), latency_probs=(1.0,),
                                size_scale=(1.0, 1.0), init_y_offset=(0.0, 0.0))
# Relative tolerance per parameter: armature is the weakest in the sensitivity (the fingers' inertia is mostly it,
# and only the step transients show it), so it gets the widest.
TOLERANCE = dict(gain_scale=0.05, damping_scale=0.05, armature=0.15, frictionloss=0.05)
# What the search knows of the hand without fitting it: the cone, impratio and torque caps, not the two it fits.
KNOWN = dataclasses.replace(V2.model, armature=None, frictionloss=None)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """4 s of stepping targets on the truth plant, saved and loaded back (what a lab's file goes through)."""
    plant = MujocoPlant("hex45", gap=TRUTH_GAP, seed=0)
    recording = record_excitation(plant, excitation_targets(40, seed=0), meta={"test": "identification"})
    path = recording.save(tmp_path_factory.mktemp("rec") / "excitation.pt")
    return recording, HandRecording.load(path)


def test_identify_recovers_known_parameters(recorded):
    _, loaded = recorded
    fit = identify(loaded, hand_model=KNOWN, max_evals=120)
    for name, truth in TRUTH.items():
        assert fit.fitted[name] == pytest.approx(truth, rel=TOLERANCE[name]), (name, fit.fitted)
    # Down to the encoder noise (0.005 rad, the floor even at the truth), from several times it at nominal.
    assert fit.error_fit < 1.1 * TRUTH_GAP.joint_pos_noise
    assert fit.error_fit < 0.4 * fit.error_initial
    assert fit.initial == dict(gain_scale=1.0, damping_scale=1.0, armature=0.0005, frictionloss=0.005)  # the MJCF
    # The fit is a minimum: moving any parameter 20 % either way makes the replay worse.
    for name, s in fit.sensitivity.items():
        assert min(s["error_minus"], s["error_plus"]) > fit.error_fit, (name, s)
    assert sorted(fit.ranking) == sorted(TRUTH)
    # What a lab takes away: the twin's scales and a hand model with the fitted joint properties.
    assert fit.twin_params() == {k: fit.fitted[k] for k in ("gain_scale", "damping_scale")}
    assert fit.hand_model(KNOWN).torque_limits == V2.model.torque_limits
    assert fit.hand_model(KNOWN).armature == fit.fitted["armature"]


def test_recording_round_trip(recorded):
    recording, loaded = recorded
    assert loaded.n_ticks == recording.n_ticks == 40 and loaded.control_dt == recording.control_dt
    for a, b in zip(recording.episodes, loaded.episodes):
        assert set(a) == set(b)
        for key in a:
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), key
    ep = loaded.episodes[0]
    assert ep["joint_pos"].shape == (41, 16) and ep["joint_targets"].shape == (40, 16)
    assert ep["sent"].all() and (ep["missed_ticks"] == 0).all()
    assert np.allclose(np.diff(ep["time"]), 0.1)
    assert np.allclose(ep["joint_targets"], excitation_targets(40, seed=0))
    assert loaded.meta["test"] == "identification" and loaded.meta["hand"] == "MujocoPlant"
    draw = loaded.meta["plant"]["gap_draws"][0]  # the plant's truth travels with it, for checking a fit
    assert draw["gain_scale"] == 0.8 and draw["damping_scale"] == 1.2
    assert loaded.meta["plant"]["hand_model"]["armature"] == TRUTH["armature"]


def test_recorder_is_transparent_and_logs_what_the_task_read():
    # The same plant and seed with and without the recorder: every reading the task sees is the same.
    plain = RotationEnv(gap="hardware-like")
    wrapped = RotationEnv(hand=HandRecorder(MujocoPlant(gap="hardware-like", seed=3)))  # the env seeds plants only
    obs_a, info_a = plain.reset(seed=3)
    obs_b, info_b = wrapped.reset(seed=3)
    assert np.array_equal(obs_a, obs_b)
    assert np.array_equal(info_a["gap_draw"], info_b["gap_draw"])  # the plant's own attributes reach through
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(5, 16))
    for action in actions:
        obs_a, _, _, _, info_a = plain.step(action)
        obs_b, _, _, _, info_b = wrapped.step(action)
        assert np.array_equal(obs_a, obs_b)
        assert np.array_equal(info_a["object_contacts"], info_b["object_contacts"])
    recording = wrapped.hand.recording()
    assert recording.n_ticks == 5
    # A second reset starts a second episode; the first keeps its last reading.
    wrapped.reset(seed=4)
    wrapped.step(actions[0])
    recording = wrapped.hand.recording()
    assert [len(e["joint_targets"]) for e in recording.episodes] == [5, 1]
    assert [len(e["joint_pos"]) for e in recording.episodes] == [6, 2]
    assert len(recording.meta["plant"]["gap_draws"]) == 2


def test_recorder_reads_for_a_caller_that_does_not_and_logs_held_ticks():
    hand = HandRecorder(MujocoPlant(gap="nominal", seed=0))
    hand.reset(HOME_QPOS)
    hand.send_joint_targets(HOME_QPOS + 0.2)  # no read before: the recorder reads the start itself
    hand.wait_for_next_tick()
    hand.wait_for_next_tick()  # no command this tick: the rig held the last targets
    hand.send_joint_targets(HOME_QPOS)
    hand.send_joint_targets(HOME_QPOS - 0.1)  # a second command within one tick: the rig acts on the newest
    hand.wait_for_next_tick()
    hand.send_joint_targets(HOME_QPOS)  # sent, its tick not run: no outcome, left out
    ep = hand.recording().episodes[0]
    assert ep["sent"].tolist() == [True, False, True]
    assert np.allclose(ep["joint_targets"], [HOME_QPOS + 0.2, HOME_QPOS + 0.2, HOME_QPOS - 0.1])
    assert ep["joint_pos"].shape == (4, 16) and np.all(np.isfinite(ep["joint_pos"]))
    assert np.allclose(ep["time"], [0.0, 0.1, 0.2, 0.3])


def _short(recording, n):
    ep = recording.episodes[0]
    keep = {k: (v if k == "home" else v[: n + 1] if len(v) == len(ep["joint_pos"]) else v[:n]) for k, v in ep.items()}
    return HandRecording([keep], control_dt=recording.control_dt)


def test_identify_rejects_bad_input_before_any_work(recorded):
    recording, _ = recorded
    with pytest.raises(ValueError, match=f"holds {MIN_TICKS - 1} commands; at least {MIN_TICKS}"):
        identify(_short(recording, MIN_TICKS - 1))
    with pytest.raises(ValueError, match=r"\['stiffness'\] unknown"):
        identify(recording, params=("gain_scale", "stiffness"))
    with pytest.raises(ValueError, match="distinct names"):
        identify(recording, params=("armature", "armature"))
    twelve = {k: (v[..., :12] if k in ("home", "joint_targets", "joint_pos") else v)
              for k, v in recording.episodes[0].items()}
    with pytest.raises(ValueError, match="has 12 joints; the hand model has 16"):
        identify(HandRecording([twelve], control_dt=0.1))
    with pytest.raises(ValueError, match=r"bounds\['gain_scale'\]=\(2.0, 1.0\) is invalid"):
        identify(recording, bounds={"gain_scale": (2.0, 1.0)})
    with pytest.raises(ValueError, match="not among params"):
        identify(recording, params=("gain_scale",), bounds={"armature": (0.0, 0.01)})
    with pytest.raises(ValueError, match="initial armature=0.02 lies outside its bounds"):
        identify(recording, initial={"armature": 0.02})
    with pytest.raises(ValueError, match="must be > 0 and divide"):
        identify(recording, timestep=0.003)
    with pytest.raises(ValueError, match="latency_steps"):
        identify(recording, latency_steps=5)
    with pytest.raises(TypeError, match="needs a HandRecording"):
        identify({"joint_pos": np.zeros((3, 16))})


def test_load_rejects_bad_files(tmp_path, recorded):
    recording, _ = recorded
    missing = tmp_path / "none.pt"
    with pytest.raises(FileNotFoundError, match="none.pt"):
        HandRecording.load(missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a recording")
    with pytest.raises(RecordingError, match="garbage.pt.*damaged"):
        HandRecording.load(garbage)
    other = tmp_path / "weights.pt"
    torch.save({"w": torch.ones(2)}, other)
    with pytest.raises(RecordingError, match="weights.pt is not a hand recording"):
        HandRecording.load(other)
    crafted = tmp_path / "crafted.pt"
    buffer = io.BytesIO()
    torch.save({"format": "torchrl_mpc.hand_recording", "x": argparse.Namespace(a=1)}, buffer)
    crafted.write_bytes(buffer.getvalue())
    with pytest.raises(RecordingError, match="crafted.pt.*unpickling"):
        HandRecording.load(crafted)
    # A truncated save is the old file or the new one, never half: a save over an existing file replaces it whole.
    path = recording.save(tmp_path / "rec.pt")
    _short(recording, 25).save(path)
    assert HandRecording.load(path).n_ticks == 25
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[:200])
    with pytest.raises(RecordingError, match="broken.pt"):
        HandRecording.load(broken)
    ep = dict(recording.episodes[0], joint_pos=recording.episodes[0]["joint_pos"][:-2])
    with pytest.raises(RecordingError, match="joint_pos has shape"):
        HandRecording([ep], control_dt=0.1)
