"""The MPC safety shield: intervenes when the twin predicts a drop, not otherwise; tags, counts, resets."""
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule

from torchrl_mpc.collectors import MPC, POLICY
from torchrl_mpc.envs import DigitalTwin, make_env
from torchrl_mpc.envs.measured_state import MEASURED_STATE_LAYOUT
from torchrl_mpc.envs.scene import HOME_QPOS, targets_to_action
from torchrl_mpc.envs.task import obs_slices
from torchrl_mpc.modules import SafetyShield, make_allegro_mpc

_PREV = obs_slices()["prev_action"]
# A shaking gait: these joints flip between the extremes every step, the others hold an extreme. It throws
# the prism out of the hand within half a second on the plant (found by a search over random patterns).
_SHAKE = torch.tensor([1, 0, 0, 1, 0, 1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0], dtype=torch.bool)
_BASE = torch.tensor([1, -1, 1, -1, -1, 1, 1, 1, -1, -1, -1, 1, -1, -1, 1, 1], dtype=torch.float32)


def _shake(obs):
    flipped = torch.where(obs[..., _PREV] * _BASE > 0, -_BASE, _BASE)
    return torch.where(_SHAKE, flipped, _BASE).expand(*obs.shape[:-1], 16).clone()


def _policy(fn):
    return TensorDictModule(fn, ["observation"], ["action"])


SHAKE = _policy(_shake)
HOLD = _policy(lambda obs: torch.zeros(*obs.shape[:-1], 16))


@pytest.fixture(scope="module")
def mpc():
    return make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, seed=0)


def _action(targets):
    """The env action that commands joint ``targets`` (clipped to the action box)."""
    return torch.as_tensor(np.clip(targets_to_action(targets), -1.0, 1.0), dtype=torch.float32)


def _env():
    return make_env("rotation", gap="nominal", seed=0, max_episode_steps=40)


def test_the_scripted_shake_drops_the_prism_without_a_shield():
    rollout = _env().rollout(20, SHAKE, break_when_any_done=True)
    assert bool(rollout["next", "terminated"][-1]) and rollout.shape[0] < 10


def test_shield_intervenes_on_a_predicted_drop_and_keeps_the_prism(mpc):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5)
    rollout = _env().rollout(20, shield, break_when_any_done=True)
    assert rollout.shape[0] == 20 and not bool(rollout["next", "terminated"].any())
    # the first step is predicted to drop: the MPC acts, tagged, and the chunk runs its 5 steps
    assert bool(rollout["shield_intervened"][0])
    assert rollout["controller"][:5].tolist() == [MPC] * 5
    assert shield.stats["interventions"] == int(rollout["shield_intervened"].sum()) >= 1
    assert shield.stats["mpc_steps"] == int((rollout["controller"] == MPC).sum())
    assert shield.stats["policy_steps"] + shield.stats["mpc_steps"] == 20
    # the MPC's own outputs are there on its steps, zero on the policy's
    mpc_rows = rollout["controller"] == MPC
    assert (rollout["mpc_plan_ms"][mpc_rows] > 0).all() and (rollout["mpc_plan_ms"][~mpc_rows] == 0).all()
    assert (rollout["shield_ms"] > 0).all()
    assert 0 < shield.intervention_rate <= 1 and shield.decision_ms(95) >= shield.decision_ms(50) > 0


def test_shield_leaves_a_safe_policy_alone(mpc):
    shield = SafetyShield(HOLD, mpc, lookahead=10)
    rollout = _env().rollout(10, shield)
    assert rollout["controller"].tolist() == [POLICY] * 10
    assert not bool(rollout["shield_intervened"].any())
    assert shield.stats == dict(checks=10, interventions=0, policy_steps=10, mpc_steps=0, hold_steps=0,
                                predictor_interventions=0)
    # the policy's own action is what the plant got
    assert torch.equal(rollout["action"], torch.zeros(10, 16))


def test_shield_state_resets_on_is_init(mpc):
    env = _env()
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5)
    td = shield(env.reset())
    assert int(td["controller"]) == MPC  # an intervention: 4 more MPC steps are owed
    shield.policy = HOLD  # a safe policy from here on
    td2 = env.reset()
    td2["is_init"] = torch.ones(1, dtype=torch.bool)
    assert int(shield(td2)["controller"]) == POLICY  # is_init ends the intervention: checked again, safe
    td3 = env.reset()
    td3["is_init"] = torch.zeros(1, dtype=torch.bool)
    assert int(shield(td3)["controller"]) == POLICY


def test_shield_runs_on_a_batch_of_envs(mpc):
    env = make_env("rotation", gap="nominal", seed=0, num_envs=2, max_episode_steps=40)
    shield = SafetyShield(HOLD, mpc, lookahead=3)
    rollout = env.rollout(3, shield)
    assert rollout["controller"].shape == (2, 3) and shield.stats["checks"] == 6


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(lookahead=0), ValueError, "lookahead must be a positive"),
    (dict(lookahead=-2), ValueError, "lookahead must be a positive"),
    (dict(chunk_length=0), ValueError, "chunk_length must be a positive"),
    (dict(drop_radius=0.5), ValueError, "drop_radius must be in"),
    (dict(fallback="freeze"), ValueError, r"fallback must be one of \('mpc', 'hold', 'safer'\)"),
    (dict(twins="hex45"), TypeError, "needs a DigitalTwin"),
    (dict(twins=[]), ValueError, "needs at least one twin"),
    (dict(twins=DigitalTwin("cylinder55")), ValueError, "holds 'cylinder55' but the MPC plans for 'hex45'"),
    (dict(action_ema=0.0), ValueError, r"action_ema must be None \(no smoothing\) or the new action's weight in \(0, 1\]"),
    (dict(action_ema=1.5), ValueError, "action_ema must be None"),
    (dict(action_ema=-0.2), ValueError, "action_ema must be None"),
    (dict(action_ema=True), ValueError, "action_ema must be None"),
    (dict(action_ema="0.5"), ValueError, "action_ema must be None"),
])
def test_shield_rejects_bad_settings(mpc, kwargs, error, match):
    with pytest.raises(error, match=match):
        SafetyShield(HOLD, mpc, **kwargs)


def test_shield_needs_an_mpc_with_a_twin():
    with pytest.raises(TypeError, match="needs an MPCPolicy"):
        SafetyShield(HOLD, HOLD)


def test_guidance_keeps_the_shields_tags_and_counts_its_steps_as_the_mpcs(mpc):
    from torchrl_mpc.collectors import ChunkSchedule, ChunkedMixturePolicy

    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5)
    mix = ChunkedMixturePolicy(shield, mpc, ChunkSchedule(p0=1.0, ramp_steps=1, chunk_length=40), spec=shield.spec,
                               seed=0)  # guidance over: every chunk is the policy's, the shield still hands off
    rollout = _env().rollout(8, mix, break_when_any_done=True)
    assert rollout.shape[0] == 8 and rollout["controller"][:5].tolist() == [MPC] * 5
    assert bool(rollout["shield_intervened"][0])
    assert mix.controller_steps.tolist() == [int((rollout["controller"] == POLICY).sum()), shield.stats["mpc_steps"]]


def test_a_drop_predicted_on_any_twin_counts(mpc, monkeypatch):
    edge = DigitalTwin("hex45", params=dict(object_friction=0.3, object_mass=0.2, gain_scale=0.6))
    shield = SafetyShield(HOLD, mpc, twins=[mpc.twin, edge], lookahead=2)
    asked = []

    def only_the_edge_twin_drops(k, *args, **kwargs):
        asked.append(shield.twins[k])
        return (0, -0.01) if shield.twins[k] is edge else (shield.lookahead, 0.05)

    monkeypatch.setattr(shield, "_lookahead", only_the_edge_twin_drops)
    td = shield(_env().reset())
    assert asked == [mpc.twin, edge] and int(td["controller"]) == MPC and bool(td["shield_intervened"])


def test_a_twin_at_the_edges_of_the_gap_has_those_dynamics():
    nominal, edge = DigitalTwin("hex45"), DigitalTwin("hex45", params=dict(object_mass=0.2, gain_scale=0.6))
    body = nominal.index.object_body
    assert edge.model.body_mass[body] == pytest.approx(0.2)
    assert edge.model.actuator_gainprm[0, 0] == pytest.approx(0.6 * nominal.model.actuator_gainprm[0, 0])
    with pytest.raises(ValueError, match="unknown"):
        DigitalTwin("hex45", params=dict(size_scale=1.05))


def test_the_shield_builds_its_edge_twin_from_the_mpcs(mpc):
    shield = SafetyShield(HOLD, mpc, edge_twin=dict(object_mass=0.2, gain_scale=0.6), lookahead=2)
    assert len(shield.twins) == 2 and shield.twins[0] is mpc.twin
    edge = shield.twins[1]
    assert edge.object.name == "hex45" and edge.timestep == mpc.twin.timestep
    assert edge.params["object_mass"] == 0.2 and edge.params["gain_scale"] == 0.6


def test_the_hold_fallback_holds_the_last_command_for_its_chunk(mpc):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5, fallback="hold")
    rollout = _env().rollout(8, shield, break_when_any_done=True)
    assert bool(rollout["shield_intervened"][0]) and rollout["controller"][:5].tolist() == [MPC] * 5
    held = rollout["shield_hold"]
    assert held[:5].all() and int(held.sum()) == shield.stats["hold_steps"] <= shield.stats["mpc_steps"]
    # the plant got the previous step's command again (the observation's prev_action), and the MPC never planned
    assert torch.allclose(rollout["action"][held], rollout["observation"][held][:, _PREV], atol=1e-5)
    assert (rollout["mpc_plan_ms"][held] == 0).all()


@pytest.mark.parametrize("mpc_keeps, hold_keeps, holds", [
    (True, False, False),   # the MPC's plan keeps the object: its action goes out
    (True, True, False),
    (False, True, True),    # its plan drops it and the hold does not: hold
    (False, False, False),  # both drop: whichever keeps it longer (here the MPC's, by 3 steps against 1)
])
def test_the_safer_fallback_picks_what_the_twin_says_keeps_the_object(mpc, monkeypatch, mpc_keeps, hold_keeps, holds):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=1, fallback="safer")
    td = _env().reset()
    hold_action = None

    def outlook(measured, actions):
        nonlocal hold_action
        if np.allclose(actions, _action(measured[MEASURED_STATE_LAYOUT["last_command"]]).numpy()):
            hold_action = torch.as_tensor(actions, dtype=torch.float32)
            return (10, 0.05) if hold_keeps else (1, -0.01)
        assert actions.shape == (mpc.primitives.horizon, 16)  # the MPC's whole plan
        return (10, 0.05) if mpc_keeps else (3, -0.01)

    monkeypatch.setattr(shield, "_open_loop_outlook", outlook)
    out = shield(td)
    assert int(out["controller"]) == MPC and bool(out["shield_hold"]) == holds
    if holds:
        assert torch.allclose(out["action"], hold_action, atol=1e-6)
    else:
        assert out["mpc_plan_ms"] > 0
        assert torch.allclose(out["action"], _action(mpc.planned_targets(0)[0]), atol=1e-5)


def test_the_mpc_keeps_the_plan_it_sent(mpc):
    td = mpc(_env().reset())
    plan = mpc.planned_targets(0)
    assert plan.shape == (mpc.primitives.horizon, 16)
    assert torch.allclose(td["action"], _action(plan[0]), atol=1e-6)
    assert mpc.planned_targets(99) is None


# -- the action EMA (issue 29: smoothing the policy's steps, as deployed in-hand policies do) -------------------
_LAST = MEASURED_STATE_LAYOUT["last_command"]
GENTLE = _policy(lambda obs: 0.2 * torch.tanh(obs[..., :16]))  # varies with the state, never near a drop


def _last_action(td):
    """The action that commands the plant's last joint command (what the EMA averages with)."""
    return _action(td["measured_state"][..., _LAST].double().numpy())


def test_the_ema_sends_the_average_of_the_policys_action_and_the_last_command(mpc):
    shield = SafetyShield(GENTLE, mpc, lookahead=3, action_ema=0.3)
    rollout = _env().rollout(6, shield)
    assert rollout["controller"].tolist() == [POLICY] * 6
    proposed = GENTLE(rollout.select("observation").clone())["action"]
    expected = 0.3 * proposed + 0.7 * _last_action(rollout)
    assert torch.allclose(rollout["action"], expected, atol=1e-5)
    assert not torch.allclose(rollout["action"], proposed, atol=1e-3)  # it did smooth
    # the last command is the previous step's sent action: the recursion a_t = b * p_t + (1 - b) * a_{t-1}
    assert torch.allclose(rollout["action"][1:], 0.3 * proposed[1:] + 0.7 * rollout["action"][:-1], atol=1e-5)


def test_the_ema_restarts_from_the_home_pose_at_a_reset(mpc):
    env = _env()
    shield = SafetyShield(GENTLE, mpc, lookahead=3, action_ema=0.5)
    env.rollout(5, shield)
    td = shield(env.reset())  # is_init: the hand holds the home pose again
    home = _action(HOME_QPOS)
    proposed = GENTLE(td.select("observation").clone())["action"]
    assert torch.allclose(td["action"], 0.5 * proposed + 0.5 * home, atol=1e-5)


def test_the_look_ahead_and_the_risk_critic_judge_the_smoothed_action(mpc, monkeypatch):
    import torchrl_mpc.modules.safety_shield as shield_module

    sent = []
    real = shield_module.action_to_targets
    monkeypatch.setattr(shield_module, "action_to_targets", lambda a: (sent.append(np.array(a)), real(a))[1])
    seen = []

    def risk(obs, action):
        seen.append(action.clone())
        return torch.full((*obs.shape[:-1], 1), -10.0)  # never warns

    critic = TensorDictModule(risk, ["observation", "action"], ["risk_logit"])
    shield = SafetyShield(HOLD, mpc, lookahead=4, action_ema=0.5, risk_critic=critic)
    out = shield(_env().reset())
    home = _action(HOME_QPOS).double().numpy()
    # HOLD proposes zeros at every step; smoothed from home, the twin gets home/2, home/4, ... (closed loop)
    assert int(out["controller"]) == POLICY and len(sent) == 4
    np.testing.assert_allclose(np.stack(sent), [home / 2, home / 4, home / 8, home / 16], atol=1e-6)
    assert torch.allclose(seen[0], torch.as_tensor(home / 2, dtype=torch.float32)[None], atol=1e-6)
    assert torch.allclose(out["action"], seen[0], atol=1e-6)  # and the plant gets what was judged


def test_the_fallback_is_not_smoothed_and_the_policy_restarts_from_its_last_command(mpc, monkeypatch):
    from torchrl.envs.utils import step_mdp

    shield = SafetyShield(GENTLE, mpc, lookahead=3, chunk_length=3, action_ema=0.5)
    calls = []
    monkeypatch.setattr(shield, "_predicts_drop", lambda *args: calls.append(1) or len(calls) == 1)  # first check only
    env = _env()
    td = env.reset()
    controllers, previous = [], None
    for _ in range(5):
        td = shield(td)
        controllers.append(int(td["controller"]))
        if controllers[-1] == MPC:  # the MPC's own first planned action, as it planned it
            assert torch.allclose(td["action"], _action(mpc.planned_targets(0)[0]), atol=1e-5)
        else:  # averaged with the last command, the MPC's last action on the first step back
            proposed = GENTLE(td.select("observation").clone())["action"]
            assert torch.allclose(td["action"], 0.5 * proposed + 0.5 * previous, atol=1e-5)
            assert torch.allclose(previous, td["observation"][..., _PREV], atol=1e-5)
        previous = td["action"].clone()
        td = step_mdp(env.step(td))
    assert controllers == [MPC, MPC, MPC, POLICY, POLICY]


def test_the_ema_is_off_by_default_and_a_weight_of_one_changes_nothing(mpc):
    def rollout(**kwargs):
        shield = SafetyShield(GENTLE, mpc, lookahead=3, fallback="hold", **kwargs)
        return shield, _env().rollout(6, shield)

    default, plain = rollout()
    assert default.action_ema is None and default.out_keys == rollout(action_ema=None)[0].out_keys
    proposed = GENTLE(plain.select("observation").clone())["action"]
    assert torch.equal(plain["action"], proposed)  # the policy's action goes out as it is
    one, smoothed_by_one = rollout(action_ema=1.0)
    assert one.out_keys == default.out_keys and set(smoothed_by_one.keys(True)) == set(plain.keys(True))
    assert torch.equal(smoothed_by_one["action"], plain["action"])
    assert torch.equal(smoothed_by_one["next", "observation"], plain["next", "observation"])


def test_a_look_ahead_whose_twin_diverges_predicts_a_drop(mpc):
    # MuJoCo resets a diverged twin to its defaults, the object back in the hand and every value finite: without its
    # warning counter the look-ahead would judge a blow-up safe.
    shield = SafetyShield(HOLD, mpc, lookahead=5, chunk_length=5)
    measured = _env().reset()["measured_state"].double().numpy().copy()
    hold = targets_to_action(HOME_QPOS)
    steps, margin = shield._lookahead(0, measured, hold)
    assert steps == 5 and margin > 0  # holding at home keeps the prism
    measured[MEASURED_STATE_LAYOUT["object_linvel"]] = 1e12  # past mjMAXVAL: the twin blows up on its first step
    assert shield._lookahead(0, measured, hold) == (0, -np.inf)
