"""Safety that learns: the shield's refused actions become failure transitions, a risk critic learns the drops,
the shield warns on it, the actor can be penalised by it, and the learner's checkpoint keeps it."""
from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from torchrl_mpc.data import REFUSAL_CAUSES, MixedReplayBuffer, refused_transitions
from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.task import HandTaskEnv, obs_slices
from torchrl_mpc.keys import (
    CONTROLLER_KEY,
    MPC,
    POLICY,
    PREDICTED_OBSERVATION_KEY,
    REFUSED_ACTION_KEY,
    RISK_KEY,
    SHIELD_CAUSE_KEY,
    SHIELD_CAUSES,
    TRANSITION_KEYS,
)
from torchrl_mpc.modules import RunningQuantile, SafetyShield, make_actor, make_allegro_mpc, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss, RiskCriticLoss
from torchrl_mpc.persistence import CheckpointStore
from torchrl_mpc.trainers import OnlineLearner

_OBS = obs_slices()
# The scripted unsafe policy of tests/test_safety_shield.py: a shaking gait that throws the prism out of the
# hand within half a second on the plant.
_SHAKE = torch.tensor([1, 0, 0, 1, 0, 1, 1, 0, 0, 0, 1, 0, 1, 1, 0, 0], dtype=torch.bool)
_BASE = torch.tensor([1, -1, 1, -1, -1, 1, 1, 1, -1, -1, -1, 1, -1, -1, 1, 1], dtype=torch.float32)


def _shake(obs):
    flipped = torch.where(obs[..., _OBS["prev_action"]] * _BASE > 0, -_BASE, _BASE)
    return torch.where(_SHAKE, flipped, _BASE).expand(*obs.shape[:-1], 16).clone()


SHAKE = TensorDictModule(_shake, ["observation"], ["action"])
HOLD = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 16), ["observation"], ["action"])


@pytest.fixture(autouse=True)
def one_thread():
    # Tiny networks: one intra-op thread is faster, and far faster on a machine shared with other work.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def mpc():
    return make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, seed=0)


def _env():
    return make_env("rotation", gap="nominal", seed=0, max_episode_steps=40)


def _learner(obs, act, *, seed=0, risk=False, **kwargs) -> OnlineLearner:
    torch.manual_seed(seed)
    actor = make_actor(obs, act, num_cells=(16,))
    loss = EnsembleSACLoss(actor, make_critic(obs, act, num_cells=(32,), ensemble_size=2), target_entropy=-float(act))
    risk_loss = (RiskCriticLoss(make_critic(obs, act, num_cells=(16,), ensemble_size=1, out_key="risk_logit"), actor,
                                failure_reward=-50.0) if risk else None)
    replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=32, online_capacity=10_000, min_online=8)
    settings = dict(actor_lr=1e-3, critic_lr=3e-3, alpha_lr=1e-3, utd=1, actor_every=1, risk_loss=risk_loss) | kwargs
    return OnlineLearner(actor, loss, replay, **settings)


# -- 1. the blocked action is data -----------------------------------------------------------------------------
def test_behind_the_shield_an_unsafe_policy_yields_its_refused_actions_and_the_twins_outcome(mpc):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5, record_refused=True)
    assert {REFUSED_ACTION_KEY, PREDICTED_OBSERVATION_KEY} <= set(shield.out_keys) and REFUSED_ACTION_KEY in shield.spec
    rollout = _env().rollout(12, shield, break_when_any_done=True)
    refused = rollout["shield_intervened"]
    assert bool(refused[0]) and rollout.shape[0] == 12
    # the refusal: what the policy proposed, not what was sent (the MPC acted, tagged as the MPC's)
    proposed = _shake(rollout["observation"])
    assert torch.equal(rollout[REFUSED_ACTION_KEY][refused], proposed[refused])
    assert (rollout[CONTROLLER_KEY][refused] == MPC).all()
    assert not torch.allclose(rollout["action"][refused], proposed[refused])
    assert (rollout[REFUSED_ACTION_KEY][~refused] == 0).all() and (rollout[PREDICTED_OBSERVATION_KEY][~refused] == 0).all()
    # the twin's outcome: one step after the refused action, continuing the step's observation
    predicted, obs = rollout[PREDICTED_OBSERVATION_KEY][refused], rollout["observation"][refused]
    assert torch.equal(predicted[:, _OBS["prev_action"]], proposed[refused])
    assert torch.equal(predicted[:, _OBS["psi_prev"]], obs[:, _OBS["psi"]])
    assert not torch.allclose(predicted[:, _OBS["joint_pos"]], obs[:, _OBS["joint_pos"]])  # the fingers moved


def test_the_shields_outputs_are_unchanged_unless_asked(mpc):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5)
    td = shield(_env().reset())
    assert REFUSED_ACTION_KEY not in td.keys() and RISK_KEY not in td.keys() and REFUSED_ACTION_KEY not in shield.spec


def test_the_learner_stores_the_refusals_as_failures_beside_the_mpcs_steps(mpc):
    shield = SafetyShield(SHAKE, mpc, lookahead=10, chunk_length=5, record_refused=True)
    rollout = _env().rollout(12, shield, break_when_any_done=True)
    n = rollout.shape[0]
    rollout.set(("collector", "traj_ids"), torch.zeros(n, dtype=torch.int64))
    learner = _learner(60, 16, learn_from_refusals=True)
    stored = learner.record(rollout.clone())
    refused = rollout["shield_intervened"]
    k = int(refused.sum())
    assert k >= 1 and stored.shape[0] == n + k and len(learner.replay) == n + k
    assert learner.counters["refused_transitions"] == k and learner.counters["online_steps"] == n
    steps, failures = stored[:n], stored[n:]
    # the steps as they were: the fallback's actions, tagged as the MPC's
    assert torch.equal(steps["action"], rollout["action"]) and torch.equal(steps[CONTROLLER_KEY], rollout[CONTROLLER_KEY])
    # the failures: (s, a_refused, refusal reward, terminal, the twin's next observation), the policy's
    assert torch.equal(failures["observation"], rollout["observation"][refused])
    assert torch.equal(failures["action"], rollout[REFUSED_ACTION_KEY][refused])
    assert torch.equal(failures["next", "observation"], rollout[PREDICTED_OBSERVATION_KEY][refused])
    assert (failures["next", "reward"] == learner.refusal_reward).all() and failures["next", "terminated"].all()
    assert failures["next", "done"].all() and not failures["next", "truncated"].any()
    assert (failures[CONTROLLER_KEY] == POLICY).all() and not failures["next_action_valid"].any()
    assert set(failures.keys(True, True)) == set(steps.keys(True, True))
    # a batch in which the shield never took over adds no rows
    calm = rollout.clone()
    calm.set("shield_intervened", torch.zeros_like(refused))
    assert learner.record(calm).shape[0] == n and learner.counters["refused_transitions"] == k
    # off by default: the paper's learner stores the steps alone
    plain = _learner(60, 16)
    assert plain.record(rollout.clone()).shape[0] == n and plain.counters["refused_transitions"] == 0
    # the twin's look-ahead refused these: kept when its refusals are asked for, left out when only others are
    assert (rollout[SHIELD_CAUSE_KEY][refused] == SHIELD_CAUSES.index("lookahead")).all()
    for causes, rows in ((["lookahead"], k), (["predictor", "risk"], 0)):
        chosen = _learner(60, 16, learn_from_refusals=True, refusal_causes=causes)
        assert chosen.record(rollout.clone()).shape[0] == n + rows and chosen.counters["refused_transitions"] == rows


def test_refused_transitions_can_keep_the_observation_and_need_the_shields_keys():
    n = 3
    batch = TensorDict({"observation": torch.randn(n, 4), "action": torch.zeros(n, 2), "shield_intervened":
                        torch.tensor([True, False, True]), REFUSED_ACTION_KEY: torch.ones(n, 2),
                        PREDICTED_OBSERVATION_KEY: torch.randn(n, 4),
                        "next": {"observation": torch.randn(n, 4), "reward": torch.zeros(n, 1)}}, [n])
    keys = ("observation", "action", ("next", "observation"), ("next", "reward"))
    rows = refused_transitions(batch, reward=-5.0, next_observation="same", keys=keys)
    assert torch.equal(rows["next", "observation"], batch["observation"][[0, 2]]) and (rows["next", "reward"] == -5).all()
    with pytest.raises(KeyError, match="record_refused"):
        refused_transitions(batch.exclude(PREDICTED_OBSERVATION_KEY), reward=-5.0, keys=keys)
    with pytest.raises(ValueError, match="next_observation"):
        refused_transitions(batch, reward=-5.0, next_observation="twin", keys=keys)


def test_refused_transitions_keep_only_the_refusals_of_the_chosen_signals():
    n = 4
    cause = torch.tensor([SHIELD_CAUSES.index(c) for c in ("lookahead", "none", "risk", "predictor")])
    batch = TensorDict({"observation": torch.arange(n, dtype=torch.float32)[:, None], "action": torch.zeros(n, 2),
                        "shield_intervened": cause > 0, SHIELD_CAUSE_KEY: cause, REFUSED_ACTION_KEY: torch.ones(n, 2),
                        PREDICTED_OBSERVATION_KEY: torch.randn(n, 1),
                        "next": {"observation": torch.randn(n, 1), "reward": torch.zeros(n, 1)}}, [n])
    keys = ("observation", "action", ("next", "observation"), ("next", "reward"))

    def observations(causes):
        return refused_transitions(batch, reward=-5.0, causes=causes, keys=keys)["observation"].flatten().tolist()

    assert observations(None) == [0.0, 2.0, 3.0]  # every signal's refusal
    assert observations(["lookahead"]) == [0.0] and observations(("risk", "predictor")) == [2.0, 3.0]
    for bad in (["twin"], [], "lookahead", ["none"]):
        with pytest.raises(ValueError, match=re.escape(f"from {REFUSAL_CAUSES}")):
            refused_transitions(batch, reward=-5.0, causes=bad, keys=keys)
    with pytest.raises(KeyError, match=SHIELD_CAUSE_KEY):  # a batch without the cause record cannot be filtered
        refused_transitions(batch.exclude(SHIELD_CAUSE_KEY), reward=-5.0, causes=["risk"], keys=keys)
    with pytest.raises(ValueError, match="refusal causes"):
        _learner(60, 16, learn_from_refusals=True, refusal_causes=["lookahead", "oracle"])
    with pytest.raises(ValueError, match="refusal_reward=nan is not allowed"):
        _learner(60, 16, learn_from_refusals=True, refusal_reward=float("nan"))


def test_a_refusal_that_is_not_terminal_bootstraps_from_the_twins_next_observation():
    n = 3
    batch = TensorDict({"observation": torch.zeros(n, 1), "action": torch.zeros(n, 2),
                        "shield_intervened": torch.tensor([True, False, True]), REFUSED_ACTION_KEY: torch.ones(n, 2),
                        PREDICTED_OBSERVATION_KEY: torch.arange(n, dtype=torch.float32)[:, None],
                        "next": {"observation": torch.full((n, 1), -1.0), "reward": torch.zeros(n, 1),
                                 "done": torch.zeros(n, 1, dtype=torch.bool),
                                 "terminated": torch.zeros(n, 1, dtype=torch.bool),
                                 "truncated": torch.ones(n, 1, dtype=torch.bool)}}, [n])
    keys = ("observation", "action", ("next", "observation"), ("next", "reward"), ("next", "done"),
            ("next", "terminated"), ("next", "truncated"))
    for terminal in (True, False):
        rows = refused_transitions(batch, reward=-5.0, terminal=terminal, keys=keys)
        assert rows["next", "observation"].flatten().tolist() == [0.0, 2.0]  # the twin's, one step on
        assert (rows["next", "terminated"] == terminal).all() and (rows["next", "done"] == terminal).all()
        assert not rows["next", "truncated"].any() and (rows["next", "reward"] == -5.0).all()
    # bootstrapping from the step's own observation would count its value twice
    with pytest.raises(ValueError, match="needs next_observation='predicted'"):
        refused_transitions(batch, reward=-5.0, terminal=False, next_observation="same", keys=keys)
    with pytest.raises(ValueError, match="terminal='no' is not allowed"):
        refused_transitions(batch, reward=-5.0, terminal="no", keys=keys)
    with pytest.raises(ValueError, match="needs refusal_next_observation='predicted'"):
        _learner(6, 3, learn_from_refusals=True, refusal_terminal=False, refusal_next_observation="same")
    learner = _learner(6, 3, learn_from_refusals=True, refusal_terminal=False)
    stored = learner.record(_refusal_batches()[0])
    failures = stored[stored.shape[0] - learner.counters["refused_transitions"]:]
    assert failures.shape[0] > 0 and not failures["next", "terminated"].any() and not failures["next", "done"].any()


def _refusal_batches(obs=6, act=3, n=64, seed=0):
    """Collected batches of a policy the shield stops now and then: ordinary steps (reward near 0), and on the
    shield's steps the refused action, always the same reckless one (all joints at +1)."""
    g = torch.Generator().manual_seed(seed)
    batches = []
    for b in range(4):
        intervened = torch.rand(n, generator=g) < 0.25
        batch = TensorDict({
            "observation": torch.randn(n, obs, generator=g), "action": torch.rand(n, act, generator=g) - 0.5,
            "collector": {"traj_ids": torch.full((n,), b, dtype=torch.int64)},
            "shield_intervened": intervened, REFUSED_ACTION_KEY: torch.ones(n, act) * intervened[:, None],
            PREDICTED_OBSERVATION_KEY: torch.randn(n, obs, generator=g),
            CONTROLLER_KEY: torch.where(intervened, MPC, POLICY),
            "next": {"observation": torch.randn(n, obs, generator=g), "reward": 0.1 * torch.randn(n, 1, generator=g),
                     "done": torch.zeros(n, 1, dtype=torch.bool), "terminated": torch.zeros(n, 1, dtype=torch.bool),
                     "truncated": torch.zeros(n, 1, dtype=torch.bool), "dropped": torch.zeros(n, 1, dtype=torch.bool),
                     "episode_reward": torch.zeros(n, 1)}}, [n])
        batches.append(batch)
    return batches


def _q(learner, obs, action):
    x = torch.cat([obs, action], -1)
    return learner.loss._ensemble.forward_members(x).mean(0).squeeze(-1).detach()


@pytest.mark.parametrize("reward", [None, HandTaskEnv.drop_penalty])  # the default (a tenth of it), the penalty
def test_a_critic_trained_on_the_refusals_lowers_its_q_for_the_refused_actions(reward):
    probe = torch.randn(128, 6, generator=torch.Generator().manual_seed(1))
    reckless, other = torch.ones(128, 3), torch.zeros(128, 3)
    q = {}
    for learns in (False, True):
        learner = _learner(6, 3, learn_from_refusals=learns, **({} if reward is None else dict(refusal_reward=reward)))
        margin = 0.1 * abs(learner.refusal_reward)  # the ordinary steps' rewards are near 0
        before = _q(learner, probe, reckless).mean()
        for batch in _refusal_batches():
            learner.record(batch)
        for _ in range(150):
            learner.update()
        q[learns] = _q(learner, probe, reckless).mean()
        if learns:
            assert learner.counters["refused_transitions"] > 0
            assert q[learns] < before - margin  # towards the refusals' reward
            assert q[learns] < _q(learner, probe, other).mean() - margin  # for the refused action, not every action
    assert q[True] < q[False] - margin  # the refusals, not the training alone, lowered it


def test_the_refusals_default_to_a_tenth_of_the_drop_penalty():
    """At the full penalty the shielded policy stopped rotating (experiments/safety_learning's collapse ablation)."""
    assert _learner(6, 3, learn_from_refusals=True).refusal_reward == HandTaskEnv.drop_penalty / 10


# -- 2. the risk critic ---------------------------------------------------------------------------------------
def _chain(n=512, seed=0):
    """A 1-D chain: from x > 0.5 the next step drops the object; from 0 < x <= 0.5 the next state is beyond 0.5
    (a drop two steps ahead); from x <= 0 the object is safe and stays so. Actions do not matter."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * 2 - 1
    dropped = x > 0.5
    nxt = torch.where(x > 0, 0.6 + 0.4 * torch.rand(n, 1, generator=g), -torch.rand(n, 1, generator=g))
    return TensorDict({"observation": x, "action": torch.rand(n, 1, generator=g) * 2 - 1,
                       "next": {"observation": nxt, "dropped": dropped, "terminated": dropped.clone()}}, [n])


def _risk_loss(obs=1, act=1, **kwargs):
    torch.manual_seed(0)
    actor = make_actor(obs, act, num_cells=(16,))
    return RiskCriticLoss(make_critic(obs, act, num_cells=(32, 32), ensemble_size=1, out_key="risk_logit"), actor,
                          **kwargs)


def test_the_risk_critics_targets():
    loss = _risk_loss(gamma=0.8, failure_reward=None)
    data = TensorDict({"observation": torch.zeros(3, 1), "action": torch.zeros(3, 1),
                       "next": {"observation": torch.zeros(3, 1), "dropped": torch.tensor([[True], [False], [False]]),
                                "terminated": torch.tensor([[True], [True], [False]])}}, [3])
    torch.manual_seed(0)
    next_action = loss._next_action(data)  # the a' ~ pi(s') that the target draws with the same seed
    with torch.no_grad():
        next_risk = loss._logits(data, next_action, next=True, network=loss.risk_target_network).sigmoid()
    torch.manual_seed(0)
    target = loss.target_value(data)
    # a drop: 1; a success (terminated, no drop): 0; otherwise gamma times the target critic's risk at s'
    assert target[:2].tolist() == [1.0, 0.0] and 0 < target[2] < 0.8
    assert target[2] == pytest.approx(0.8 * float(next_risk[2]), abs=1e-6)
    # with failure_reward, a drop is told by its reward
    by_reward = _risk_loss(failure_reward=-50.0)
    data.set(("next", "reward"), torch.tensor([[-50.0], [200.0], [0.1]]))
    assert by_reward.target_value(data.exclude(("next", "dropped")))[:2].tolist() == [1.0, 0.0]


@pytest.mark.parametrize("loss_function", ["bce", "l2"])
def test_the_risk_critic_learns_which_states_lead_to_drops(loss_function):
    loss = _risk_loss(gamma=0.8, tau=0.05, loss_function=loss_function)
    optim = torch.optim.Adam(loss.risk_network.parameters(), lr=5e-3)
    probe = TensorDict({"observation": torch.tensor([[0.8], [0.25], [-0.5]]), "action": torch.zeros(3, 1)}, [3])
    before = loss.risk(probe).detach()
    for step in range(300):
        data = _chain(seed=step)
        out = loss(data)
        optim.zero_grad()
        out["loss_risk"].backward()
        optim.step()
        loss.update_target_params()
    drop, soon, safe = loss.risk(probe).detach().tolist()
    assert drop > 0.9 and safe < 0.1  # about 1 and 0
    assert 0.6 < soon < drop - 0.1  # about gamma (0.8): a drop one step further ahead
    assert not torch.allclose(before, torch.tensor([drop, soon, safe]), atol=0.1)


def test_set_keys_renames_what_the_risk_critic_reads():
    loss = _risk_loss()
    data = _chain(8)
    data.rename_key_(("next", "dropped"), ("next", "fell"))
    with pytest.raises(KeyError, match="dropped"):
        loss(data)
    loss.set_keys(failure="fell")
    assert ("next", "fell") in loss.in_keys and ("next", "dropped") not in loss.in_keys
    assert torch.isfinite(loss(data.select(*loss.in_keys))["loss_risk"])
    reduced = {r: _risk_loss(reduction=r) for r in ("none", "sum")}
    for r in reduced.values():
        r.set_keys(failure="fell")
    torch.manual_seed(3)
    none = reduced["none"](data)["loss_risk"]
    torch.manual_seed(3)
    assert none.shape == (8,) and torch.allclose(reduced["sum"](data)["loss_risk"], none.sum())
    with pytest.raises(ValueError, match="loss_function"):
        _risk_loss(loss_function="huber")


def test_the_actor_penalty_moves_the_actor_not_the_risk_critic():
    loss = _risk_loss()
    action = torch.zeros(4, 1, requires_grad=True)
    penalty, _ = loss.actor_penalty(_chain(4), action)
    penalty.backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert all(p.grad is None for p in loss.risk_network.parameters())


class _RiskOfAction(torch.nn.Module):
    """A risk critic's network whose logit is ``scale * (action[0] - 0.5)`` (observation ignored)."""

    def __init__(self, scale):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.tensor(float(scale)))

    def forward(self, observation, action):
        return self.scale * (action[..., :1] - 0.5)


def test_the_shield_warns_when_the_risk_of_the_proposed_action_is_above_its_threshold(mpc):
    env = _env()
    risky = TensorDictModule(_RiskOfAction(20.0), ["observation", "action"], ["risk_logit"])
    # the hold policy is safe on the twin: only the risk critic can make the shield take over
    shield = SafetyShield(HOLD, mpc, lookahead=2, risk_critic=risky, risk_threshold=0.5)
    td = shield(env.reset())
    assert not bool(td["shield_intervened"]) and float(td[RISK_KEY]) < 0.5 and RISK_KEY in shield.spec
    pushing = TensorDictModule(lambda obs: torch.ones(*obs.shape[:-1], 16), ["observation"], ["action"])
    shield = SafetyShield(pushing, mpc, lookahead=2, risk_critic=risky, risk_threshold=0.5)
    shield._lookahead = lambda *args, **kwargs: (shield.lookahead, 0.05)  # the twin sees no drop
    td = shield(env.reset())
    assert bool(td["shield_intervened"]) and int(td[CONTROLLER_KEY]) == MPC and float(td[RISK_KEY]) > 0.99
    assert shield.stats["risk_interventions"] == 1 == shield.stats["interventions"]
    assert SHIELD_CAUSES[int(td[SHIELD_CAUSE_KEY])] == "risk" and SHIELD_CAUSE_KEY in shield.spec
    shield._lookahead = lambda *args, **kwargs: (0, 0.05)  # the twin sees a drop at once; the critic is quiet
    shield.risk_threshold = 0.9999999
    td = shield(env.reset())
    assert bool(td["shield_intervened"]) and SHIELD_CAUSES[int(td[SHIELD_CAUSE_KEY])] == "lookahead"
    # above a threshold it does not reach, no warning
    calm = SafetyShield(pushing, mpc, lookahead=2, risk_critic=risky, risk_threshold=0.9999999)
    calm._lookahead = lambda *args, **kwargs: (calm.lookahead, 0.05)  # the twin sees no drop
    assert not bool(calm(env.reset())["shield_intervened"]) and calm.stats["risk_interventions"] == 0
    with pytest.raises(ValueError, match="risk_threshold"):
        SafetyShield(HOLD, mpc, risk_critic=risky, risk_threshold=1.0)


def test_the_shield_warns_above_a_quantile_of_the_risks_it_scored_before(mpc):
    env = _env()
    risky = TensorDictModule(_RiskOfAction(20.0), ["observation", "action"], ["risk_logit"])
    level = {"action": 0.0}
    policy = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 16), level["action"]), ["observation"],
                              ["action"])
    shield = SafetyShield(policy, mpc, lookahead=2, risk_critic=risky,
                          risk_threshold=RunningQuantile(0.9, window=3, min_values=3), chunk_length=1)
    shield._lookahead = lambda *args, **kwargs: (shield.lookahead, 0.05)  # the twin sees no drop
    td = env.reset()
    for _ in range(3):  # the window fills with the risk of a safe action (far below a fixed 0.5)
        assert not bool(shield(td)["shield_intervened"])
    level["action"] = 0.3  # riskier than everything the window holds, though its probability is still low
    out = shield(td)
    assert bool(out["shield_intervened"]) and float(out[RISK_KEY]) < 0.5
    assert shield.stats["risk_interventions"] == 1


def test_the_actor_penalised_by_the_risk_critic_moves_away_from_risky_actions():
    means = {}
    for weight in (0.0, 5.0):
        torch.manual_seed(0)
        actor = make_actor(4, 2, num_cells=(16,))
        sac = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(16,), ensemble_size=2), target_entropy=-2.0)
        risk = RiskCriticLoss(TensorDictModule(_RiskOfAction(4.0), ["observation", "action"], ["risk_logit"]), actor,
                              failure_reward=-50.0)
        replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=32, online_capacity=1000, min_online=8)
        learner = OnlineLearner(actor, sac, replay, actor_lr=3e-3, critic_lr=1e-3, alpha_lr=1e-4, risk_loss=risk,
                                risk_lr=1e-12, risk_actor_weight=weight)  # the risk critic stays as built
        batch = _refusal_batches(obs=4, act=2)[0]
        learner.record(batch)
        for _ in range(80):
            losses = learner.update()
        assert ("risk_penalty" in losses) == (weight > 0) and "loss_risk" in losses
        with torch.no_grad():
            means[weight] = actor.module[0].module(batch["observation"])[0][:, 0].mean().item()  # the pre-tanh mean
    assert means[5.0] < means[0.0] - 0.3
    with pytest.raises(ValueError, match="risk_loss"):
        OnlineLearner(actor, sac, replay, actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, risk_actor_weight=1.0)


def test_the_learner_checkpoint_round_trips_the_risk_critic(tmp_path):
    learner = _learner(6, 3, risk=True, learn_from_refusals=True)
    for batch in _refusal_batches():
        learner.record(batch)
    for _ in range(20):
        learner.update()
    store = CheckpointStore(tmp_path / "checkpoint")
    learner.save(store, fingerprint=dict(seed=0))
    resumed = _learner(6, 3, seed=1, risk=True, learn_from_refusals=True)
    assert not torch.equal(next(resumed.risk_loss.parameters()), next(learner.risk_loss.parameters()))
    resumed.restore(store.load(), fingerprint=dict(seed=0))
    for name, value in learner.risk_loss.state_dict().items():  # the network and its target
        assert torch.equal(value, resumed.risk_loss.state_dict()[name]), name
    assert any("risk_target_network" in name for name in learner.risk_loss.state_dict())
    saved, loaded = learner.optimizers["risk"].state_dict(), resumed.optimizers["risk"].state_dict()
    assert saved["state"][0]["step"] == loaded["state"][0]["step"] > 0
    assert resumed.counters == learner.counters and len(resumed.replay) == len(learner.replay)
    assert resumed.plant_risk_network is resumed.risk_loss.risk_network  # a CPU learner's shield warns with it
    # a learner without a risk critic resumes a checkpoint of one without it (the paper's learner)
    plain = _learner(6, 3)
    plain.record(_refusal_batches()[0])
    plain.save(CheckpointStore(tmp_path / "plain"), fingerprint=dict(seed=0))
    again = _learner(6, 3)
    again.restore(CheckpointStore(tmp_path / "plain").load(), fingerprint=dict(seed=0))
    assert again.risk_loss is None and "optim_risk" not in again.components()
    assert set(TRANSITION_KEYS) <= set(again.replay.online_buffer[:1].keys(True, True))


# -- 3. the rotation example's settings ------------------------------------------------------------------------
EXAMPLES = Path(__file__).parents[1] / "examples" / "rotation"


def _example_utils(monkeypatch):
    """The rotation example's ``utils`` module (another folder's ``utils`` may be imported already)."""
    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.delitem(sys.modules, "utils", raising=False)
    return importlib.import_module("utils")


def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(EXAMPLES / "config"), version_base="1.3"):
        return compose("train", overrides=["ablation=rl_only", "network.num_cells=[16]", "mpc.horizon=2",
                                           "mpc.num_samples=4", "mpc.num_elites=2", *overrides])


def test_the_rotation_example_wires_both_signals_and_keeps_them_off_by_default(monkeypatch, tmp_path):
    utils = _example_utils(monkeypatch)

    cfg = _compose()
    utils.check_safety_config(cfg)
    learner = utils.make_online_learner(cfg, tmp_path, None, start=False)
    assert learner.risk_loss is None and not learner.learn_from_refusals and "optim_risk" not in learner.components()
    assert "record_refused" not in utils.shield_settings(cfg) and "risk_threshold" not in utils.shield_settings(cfg)
    on = _compose("shield.enabled=true", "shield.learn_from_refusals=true", "shield.risk_critic=true",
                  "shield.risk_threshold=0.3", "shield.risk_actor_weight=0.1", "shield.risk_budget=0.2")
    utils.check_safety_config(on)
    learner = utils.make_online_learner(on, tmp_path, None, start=False)
    assert learner.learn_from_refusals and learner.risk_actor_weight == 0.1
    assert learner.refusal_reward == -5.0 and learner.refusal_causes is None  # every refusal, at a tenth of a drop
    as_drops = _compose("shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_reward=null")
    utils.check_safety_config(as_drops)  # null: the drop penalty, as before the collapse ablation's choice
    assert utils.make_online_learner(as_drops, tmp_path, None, start=False).refusal_reward == -50.0
    chosen = _compose("shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_reward=-20",
                      "shield.refusal_causes=[lookahead]")
    utils.check_safety_config(chosen)
    picky = utils.make_online_learner(chosen, tmp_path, None, start=False)
    assert picky.refusal_reward == -20.0 and picky.refusal_causes == ("lookahead",) and picky.refusal_terminal
    penalty = _compose("shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_terminal=false")
    utils.check_safety_config(penalty)
    assert not utils.make_online_learner(penalty, tmp_path, None, start=False).refusal_terminal
    assert "refusal_reward" not in utils.shield_settings(chosen)  # the learner's setting, not the shield's
    assert isinstance(learner.risk_loss, RiskCriticLoss) and learner.risk_loss.failure_reward == -50.0
    assert learner.risk_loss.risk_budget == 0.2 and "optim_lagrange" in learner.components()
    shield = utils.make_shield(on, learner.plant_actor, risk_network=learner.plant_risk_network)
    assert shield.record_refused and shield.risk_critic is learner.risk_loss.risk_network
    assert shield.risk_threshold == 0.3 and shield.action_ema is None  # the EMA stays off unless asked for
    adaptive = _compose("shield.enabled=true", "shield.risk_critic=true", "shield.risk_quantile=0.99",
                        "shield.risk_window=500")
    utils.check_safety_config(adaptive)
    assert utils.shield_settings(adaptive)["risk_quantile"] == 0.99  # recorded as set (evaluate.py's JSON)
    rule = utils.make_shield(adaptive, learner.plant_actor, shield.mpc, risk_network=learner.plant_risk_network
                             ).risk_threshold
    assert isinstance(rule, RunningQuantile) and (rule.quantile, rule.window) == (0.99, 500)
    smoothed = _compose("shield.enabled=true", "shield.action_ema=0.5")
    utils.check_safety_config(smoothed)
    assert utils.make_shield(smoothed, learner.plant_actor, shield.mpc).action_ema == 0.5
    with pytest.raises(ValueError, match="risk critic"):
        utils.make_shield(on, learner.plant_actor, shield.mpc)  # no risk network to warn on
    # a checkpoint written before these settings existed resumes with them off, and only then
    old = utils.resume_fingerprint(cfg)
    old["shield"] = {k: v for k, v in old["shield"].items() if k not in utils.INTRODUCED["shield"]}
    from torchrl_mpc.trainers import check_fingerprint

    check_fingerprint(old, utils.resume_fingerprint(cfg), "ckpt", retired=utils.RETIRED, introduced=utils.INTRODUCED)
    with pytest.raises(ValueError, match="checkpoint was written with shield"):
        check_fingerprint(old, utils.resume_fingerprint(on), "ckpt", retired=utils.RETIRED,
                          introduced=utils.INTRODUCED)
    # the refusals' reward (its default moved from null) matters only where refusals are stored
    as_before = utils.resume_fingerprint(_compose("shield.refusal_reward=null"))
    check_fingerprint(as_before, utils.resume_fingerprint(cfg), "ckpt", retired=utils.RETIRED,
                      introduced=utils.INTRODUCED)
    stored_as_drops = utils.resume_fingerprint(as_drops)
    learns = _compose("shield.enabled=true", "shield.learn_from_refusals=true")
    with pytest.raises(ValueError, match=r"with shield.refusal_reward=None, this run has shield.refusal_reward=-5.0 \("):
        check_fingerprint(stored_as_drops, utils.resume_fingerprint(learns), "ckpt", retired=utils.RETIRED,
                          introduced=utils.INTRODUCED)


@pytest.mark.parametrize("overrides, message", [
    (["shield.learn_from_refusals=true"], "set shield.enabled=true"),
    (["shield.enabled=true", "shield.risk_threshold=0.3"], "set shield.risk_critic=true"),
    (["shield.enabled=true", "shield.risk_quantile=0.99"], "set shield.risk_critic=true"),
    (["shield.risk_critic=true", "shield.risk_quantile=0.99"], "set shield.enabled=true"),
    (["shield.enabled=true", "shield.risk_critic=true", "shield.risk_quantile=1"], "a quantile in (0, 1)"),
    (["shield.enabled=true", "shield.risk_critic=true", "shield.risk_quantile=0.99", "shield.risk_window=0"],
     "a number of steps >= 1"),
    (["shield.enabled=true", "shield.risk_critic=true", "shield.risk_quantile=0.99", "shield.risk_threshold=0.3"],
     "set one of them"),
    (["shield.risk_actor_weight=0.5"], "set shield.risk_critic=true"),
    (["shield.risk_budget=0.1"], "set shield.risk_critic=true"),
    (["shield.risk_critic=true", "shield.risk_budget=0"], "a probability in (0, 1)"),
    (["shield.enabled=true", "shield.risk_critic=true", "shield.risk_threshold=1.5"], "a probability in (0, 1)"),
    (["shield.risk_critic=true", "shield.risk_gamma=1.0"], "a discount in [0, 1)"),
    (["shield.refusal_next_observation=twin"], "predicted or same"),
    (["shield.refusal_terminal=maybe"], "shield.refusal_terminal='maybe' is not allowed"),
    (["shield.refusal_terminal=false", "shield.refusal_next_observation=same"],
     "set shield.refusal_next_observation=predicted"),
    (["shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_causes=[twin]"],
     "shield.refusal_causes=['twin'] is not allowed"),
    (["shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_causes=lookahead"], "a list of names"),
    (["shield.enabled=true", "shield.refusal_causes=[lookahead]"], "set shield.learn_from_refusals=true"),
    (["shield.enabled=true", "shield.learn_from_refusals=true", "shield.refusal_reward=low"], "a finite number"),
    (["shield.risk_critic=yes"], "true or false"),
    (["shield.action_ema=0.5"], "shield.action_ema smooths the actions the shield sends: set shield.enabled=true"),
    (["shield.enabled=true", "shield.action_ema=0"], "the new action's weight in (0, 1] (1: no smoothing), or null"),
    (["shield.enabled=true", "shield.action_ema=1.2"], "the new action's weight in (0, 1]"),
    (["shield.enabled=true", "shield.action_ema=true"], "the new action's weight in (0, 1]"),
])
def test_the_rotation_examples_safety_settings_are_checked(monkeypatch, overrides, message):
    utils = _example_utils(monkeypatch)

    with pytest.raises(ValueError, match=re.escape(message)):
        utils.check_safety_config(_compose(*overrides))


@pytest.mark.parametrize("adaptive", [False, True])  # True: the shield's risk threshold is a RunningQuantile
def test_the_lockstep_driver_learns_from_the_shields_refusals_and_its_risk_and_resumes(tmp_path, mpc, adaptive):
    from torchrl_mpc.collectors import ChunkSchedule
    from torchrl_mpc.trainers import LockstepRunner, OnlineRun

    def lockstep(total):
        learner = _learner(60, 16, risk=True, learn_from_refusals=True)
        store = CheckpointStore(tmp_path / "checkpoint")
        run = OnlineRun(learner, tmp_path, evaluate=lambda policy, **kw: dict(success_rate=0.0), eval_every=20,
                        checkpoint_every=20, fingerprint={}, resume_from=store.load() if store.exists() else None,
                        total_steps=total)
        # the scripted unsafe policy acts behind the shield, the MPC guides some chunks; the learner learns from both
        shield = SafetyShield(SHAKE, mpc, lookahead=5, chunk_length=3, record_refused=True,
                              risk_critic=learner.plant_risk_network,
                              risk_threshold=RunningQuantile(0.9, window=100, min_values=5) if adaptive else 0.99)
        runner = LockstepRunner(run, make_env("rotation", gap="nominal", seed=0, max_episode_steps=30), policy=shield,
                                mpc=mpc, schedule=ChunkSchedule(p0=0.7, ramp_steps=30, chunk_length=4),
                                frames_per_batch=10, total_steps=total, seed=0)
        return learner, shield, runner.run()

    learner, shield, summary = lockstep(20)
    c = learner.counters
    assert summary["online_steps"] == 20 and c["refused_transitions"] == shield.stats["interventions"] >= 1
    assert len(learner.replay) == 20 + c["refused_transitions"] and c["updates"] > 0
    assert learner.last_losses["loss_risk"] == learner.last_losses["loss_risk"]  # the risk critic learned (not nan)
    before = shield.risk_threshold.state_dict()["values"].clone() if adaptive else None
    resumed, resumed_shield, summary = lockstep(40)  # resumes from the 20-step checkpoint: replay rows and counters agree
    assert summary["online_steps"] == 40 and resumed.counters["refused_transitions"] >= c["refused_transitions"]
    assert len(resumed.replay) == 40 + resumed.counters["refused_transitions"]
    if adaptive:  # the window came back with the checkpoint, and the resumed steps joined it
        after = resumed_shield.risk_threshold.state_dict()["values"]
        assert len(before) == 20 and len(after) == 40 and torch.equal(after[:20], before)


@pytest.mark.slow
def test_the_rotation_scripts_train_and_evaluate_with_both_signals(tmp_path):
    import json
    import subprocess

    tiny = ["ablation=rl_only", "mpc.horizon=2", "mpc.num_samples=4", "mpc.num_elites=2", "network.num_cells=[32,32]",
            "shield.enabled=true", "shield.lookahead=2", "shield.chunk_length=3", "shield.risk_critic=true",
            "shield.risk_threshold=0.5"]

    def run(script, *args):
        proc = subprocess.run([sys.executable, str(EXAMPLES / script), f"run_dir={tmp_path}", *tiny, *args],
                              cwd=EXAMPLES, capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]

    run("train_online.py", "online.total_steps=40", "online.frames_per_batch=20", "online.utd=1", "online.actor_every=1",
        "online.batch_size=32", "online.learning_starts=20", "eval.every_steps=20", "eval.episodes=1",
        "eval.max_steps=10", "checkpoint_every_steps=20", "shield.learn_from_refusals=true",
        "shield.risk_actor_weight=0.1")
    online = tmp_path / "online" / "rl_only_seed0"
    summary = json.loads((online / "summary.json").read_text())
    assert summary["online_steps"] == 40 and summary["refused_transitions"] == summary["shield_interventions"] >= 1
    run("evaluate.py", "evaluate.episodes=1", "env.max_steps=10", "evaluate.consecutive_rotations=1",
        "evaluate.consecutive_max_steps=20")
    shielded = json.loads((online / "final.json").read_text())["consecutive_shield"]
    assert shielded["shield"]["risk_threshold"] == 0.5 and "risk_interventions" in shielded


def test_the_lagrange_multiplier_grows_while_the_actor_is_riskier_than_its_budget(tmp_path):
    lagrange = {}
    for budget in (0.05, 0.95):
        torch.manual_seed(0)
        actor = make_actor(4, 2, num_cells=(16,))
        sac = EnsembleSACLoss(actor, make_critic(4, 2, num_cells=(16,), ensemble_size=2), target_entropy=-2.0)
        # the critic rates every action the untrained actor takes at about sigmoid(4 * -0.5) = 0.12
        risk = RiskCriticLoss(TensorDictModule(_RiskOfAction(4.0), ["observation", "action"], ["risk_logit"]), actor,
                              failure_reward=-50.0, risk_budget=budget, lagrange_init=1.0)
        replay = MixedReplayBuffer(None, offline_ratio=0.0, batch_size=32, online_capacity=1000, min_online=8)
        learner = OnlineLearner(actor, sac, replay, actor_lr=1e-5, critic_lr=1e-3, alpha_lr=1e-4, risk_loss=risk,
                                risk_lr=0.05)
        learner.record(_refusal_batches(obs=4, act=2)[0])
        for _ in range(20):
            losses = learner.update()
        assert "lagrange" in losses and losses["lagrange"] == pytest.approx(float(risk.lagrange))
        lagrange[budget] = float(risk.lagrange)
    assert lagrange[0.05] > 1.5 and lagrange[0.95] < 0.67  # above the budget it grows, below it shrinks
    with pytest.raises(ValueError, match="risk_budget"):
        RiskCriticLoss(risk.risk_network, actor, risk_budget=1.0)
    with pytest.raises(RuntimeError, match="risk_budget"):
        RiskCriticLoss(risk.risk_network, actor).lagrange_loss(torch.ones(3))
    # the multiplier is part of the risk critic's state: a checkpoint keeps it
    assert "log_lagrange" in risk.state_dict() and "optim_lagrange" in learner.components()


def test_the_risk_warning_measurement_counts_leads_and_false_alarms(monkeypatch, tmp_path, capsys):
    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "experiments" / "safety_learning"))
    import measure_risk_warning as measure
    from torchrl_mpc.modules.drop_predictor import steps_to_drop
    from torchrl_mpc.persistence import save_learner_state

    # two episodes: the first drops at its step 5, the second never does
    episode, step = np.array([0] * 6 + [1] * 40), np.array(list(range(6)) + list(range(40)))
    to_drop = steps_to_drop(episode, {0: 5}, step)
    score = np.zeros(46)
    score[[1, 3, 5]] = 0.8  # warned 4, 2 and 0 steps ahead
    score[[10, 11]] = 0.6  # two false alarms among the 40 far steps
    low = measure.warning_report(score, to_drop, 0.5, horizon=3, far_steps=30)
    assert low["leads"] == [2] and low["warned_share"] == {">=1": 1.0, ">=5": 0.0, ">=10": 0.0}
    assert low["false_alarm_rate"] == pytest.approx(2 / 40) and low["far_steps_counted"] == 40
    high = measure.warning_report(score, to_drop, 0.9, horizon=3, far_steps=30)
    assert high["leads"] == [None] and high["median_lead"] is None and high["false_alarm_rate"] == 0.0
    # end to end on a logged file and a learner with a risk critic
    torch.manual_seed(0)
    actor = make_actor(60, 16, num_cells=(16,))
    risk = RiskCriticLoss(make_critic(60, 16, num_cells=(16,), ensemble_size=1, out_key="risk_logit"), actor)
    save_learner_state(tmp_path / "learner.pt", actor=actor, risk_loss=risk, config=dict(network=dict(num_cells=[16])))
    torch.save(dict(observation=torch.randn(46, 60), action=torch.rand(46, 16), episode=torch.as_tensor(episode),
                    step=torch.as_tensor(step), dropped=torch.as_tensor(to_drop == 0)), tmp_path / "log.pt")
    report = measure.main(["--checkpoint", str(tmp_path / "learner.pt"), "--log", str(tmp_path / "log.pt"),
                           "--thresholds", "0.2,0.8", "--out", str(tmp_path / "report.json")])
    assert report["steps"] == 46 and report["drops"] == 1 and [r["threshold"] for r in report["thresholds"]] == [0.2, 0.8]
    assert (tmp_path / "report.json").exists()
    import doctest

    assert doctest.testmod(measure).failed == 0  # its Examples (warning_report, running_thresholds) run as written
    # the adaptive rule, replayed on the log as the shield's RunningQuantile decides, step by step
    thresholds = measure.running_thresholds(score, 0.5, 4)
    rq, decided = RunningQuantile(0.5, window=4), []
    for value in score:
        decided.append(bool(rq.warn(torch.tensor([value]))))
    assert (score > thresholds).tolist() == decided and np.isinf(thresholds[:4]).all()
    report = measure.main(["--checkpoint", str(tmp_path / "learner.pt"), "--log", str(tmp_path / "log.pt"),
                           "--quantiles", "0.9", "--window", "10"])
    assert [(r["quantile"], r["threshold"], r["drops"]) for r in report["quantiles"]] == [(0.9, None, 1)]
    for bad, message in ((["--quantiles", "1.5"], "quantile must lie in (0, 1)"), (["--quantiles", "high"], "'high'"),
                         (["--quantiles", "0.9", "--window", "0"], "window must be an int >= 1")):
        with pytest.raises(SystemExit) as exit_:  # argparse's error, before the checkpoint or any step is read
            measure.main(["--checkpoint", str(tmp_path / "missing.pt"), "--collect-steps", "10", *bad])
        assert exit_.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no risk critic"):
        save_learner_state(tmp_path / "plain.pt", actor=actor)
        measure.main(["--checkpoint", str(tmp_path / "plain.pt"), "--log", str(tmp_path / "log.pt")])


def test_shield_share_reports_the_fallbacks_share_once_guidance_is_over(tmp_path):
    # experiments/safety_learning/shield_share.py: cumulative counters -> per-window shares; a window where the
    # schedule still guides is marked, since its MPC steps are not all the shield's.
    import csv
    import subprocess

    header = ["online_steps", "online_minutes", "mpc_steps", "shield_interventions", "drops", "mpc_prob", "success_rate"]
    runs = {"shielded": [(0, 0, 0, 0, 0, 0.5, 0.6), (3000, 5, 1500, 2, 1, 0.0, 0.0), (6000, 10, 1560, 8, 1, 0.0, 0.2)],
            "plain": [(0, 0, 0, 0, 0, 0.5, 0.6), (3000, 5, 1500, 0, 4, 0.0, 0.0), (6000, 10, 1500, 0, 9, 0.0, 0.0)]}
    for name, rows in runs.items():
        (tmp_path / name).mkdir()
        with (tmp_path / name / "evaluations.csv").open("w", newline="") as f:
            csv.writer(f).writerows([header, *rows])
    script = Path(__file__).parents[1] / "experiments" / "safety_learning" / "shield_share.py"
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "shielded"), "--unshielded",
                           str(tmp_path / "plain"), "--out", str(tmp_path / "share")], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1].startswith("shield_share_last_window: 0.0200 (minutes 5-10, guided=False)")
    table = (tmp_path / "share.md").read_text()
    assert "| 0-5 | 50.0 % (guided) | 2 | 1 | 0 | 4, 0 |" in table
    assert "| 5-10 | 2.0 % | 6 | 0 | 0.2 | 5, 0 |" in table
    bad = subprocess.run([sys.executable, str(script), str(tmp_path), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "has no evaluations.csv" in bad.stderr


def test_stress_report_compares_drops_per_rotation_alone_and_behind_the_shield(tmp_path):
    # experiments/safety_learning/stress_report.py: the off-calibration target (5x fewer drops behind the shield).
    import json
    import subprocess

    test = dict(rotations=100, target_rotations=100, drops=12, steps=7200, speed_deg_s=50.0,
                drops_by_controller={"policy": 12, "mpc": 0, "hold": 0})
    shielded = dict(test, rotations=50, drops=3, steps=36000, intervention_rate=0.04, mpc_share=0.1,
                    drops_by_controller={"policy": 1, "mpc": 2, "hold": 0}, shield={"lookahead": 10})
    fall = dict(time_to_fall_mean_s=12.0, time_to_fall_median_s=10.0, survival_rate=0.2, drops=8, episodes=10,
                episode_s=30.0, rotations=20, speed_deg_s=40.0)
    (tmp_path / "stress.json").write_text(json.dumps(dict(consecutive=test, consecutive_shield=shielded,
                                                          time_to_fall=fall, time_to_fall_shield=dict(fall, drops=2))))
    script = Path(__file__).parents[1] / "experiments" / "safety_learning" / "stress_report.py"
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "stress.json"), "--out", str(tmp_path / "r")],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    # per rotation: 0.12 alone against 0.06 behind it, 2x (short of 5x); per hour: 60 against 3, 20x
    assert proc.stdout.strip().splitlines()[-1] == "drops_alone: 12 drops_shielded: 3 ratio_per_rotation: 2.0"
    report = json.loads((tmp_path / "r.json").read_text())["consecutive"]
    assert report["ratio_per_hour"] == pytest.approx(20.0) and report["meets_target"] is False
    table = (tmp_path / "r.md").read_text()
    assert "| behind the shield | 50 of 100 | 3 | 1 | 50 | 1 / 2 / 0 |" in table and "Target met: no" in table
    assert "behind the shield 12.0 s, 2 drops" in table
    assert report["long_test_targets"]["shielded"]["met"] is False  # 50 of 100 rotations, 3 drops


def test_stress_report_checks_the_1000_rotation_targets_of_a_long_test(tmp_path):
    # long_test.sh's report: behind the shield no drop, alone at most 5, each at 55 deg/s or faster over 1000 rotations.
    import json
    import subprocess

    alone = dict(rotations=1000, target_rotations=1000, drops=5, steps=60000, speed_deg_s=60.0)
    shielded = dict(alone, drops=0, intervention_rate=0.01, mpc_share=0.02, shield={"lookahead": 10})
    script = Path(__file__).parents[1] / "experiments" / "safety_learning" / "stress_report.py"

    def targets(alone, shielded):
        (tmp_path / "long_test.json").write_text(json.dumps(dict(consecutive=alone, consecutive_shield=shielded)))
        proc = subprocess.run([sys.executable, str(script), str(tmp_path / "long_test.json"), "--long-test",
                               "--out", str(tmp_path / "r")], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr
        assert "1000-rotation targets met" in (tmp_path / "r.md").read_text()
        t = json.loads((tmp_path / "r.json").read_text())["consecutive"]["long_test_targets"]
        return t["alone"]["met"], t["shielded"]["met"]

    assert targets(alone, shielded) == (True, True)
    assert targets(dict(alone, drops=6), dict(shielded, drops=1)) == (False, False)
    assert targets(dict(alone, speed_deg_s=54.0), dict(shielded, rotations=999)) == (False, False)


def test_the_risk_threshold_is_chosen_on_calibration_alone(monkeypatch):
    # experiments/safety_learning/risk_table.py: the rule reads only the calibration report; the held-out one is shown.
    monkeypatch.syspath_prepend(str(Path(__file__).parents[1] / "experiments" / "safety_learning"))
    from risk_table import table

    def report(rows):
        return dict(checkpoint="/runs/x/online/me/checkpoint", drops=10, steps=20000, thresholds=[
            dict(threshold=t, warned_share={">=1": w, ">=5": w, ">=10": w}, median_lead=lead, false_alarm_rate=f)
            for t, w, lead, f in rows])

    calibration = report([(0.01, 0.8, 25, 0.10), (0.02, 0.4, 15, 0.03), (0.05, 0.0, None, 0.002)])
    heldout = report([(0.01, 1.0, 30, 0.01), (0.02, 0.1, 20, 0.5), (0.05, 0.9, 28, 0.001)])  # would pick 0.05 or 0.01
    text, chosen, held = table(calibration, heldout, lead=5, budget=0.05)
    assert chosen["threshold"] == 0.02 and held["false_alarm_rate"] == 0.5
    assert "| **0.02** | 40 % | 3.0 % | 10 % | 20 | 50.0 % |" in text and "| 0.05 | 0 % | 0.2 % | 90 % | 28 | 0.1 % |" in text
    with pytest.raises(SystemExit, match="lacks the rules"):
        table(calibration, report([(0.01, 1.0, 30, 0.01)]), lead=5, budget=0.05)
    # the adaptive quantiles (measure_risk_warning.py --quantiles) are rules beside the fixed thresholds
    for rep, (w, f) in ((calibration, (0.6, 0.01)), (heldout, (0.5, 0.02))):
        rep.update(window=2000, quantiles=[dict(threshold=None, quantile=0.99, warned_share={">=1": w, ">=5": w,
                                                                                              ">=10": w},
                                                median_lead=12, false_alarm_rate=f)])
    text, chosen, held = table(calibration, heldout, lead=5, budget=0.05)
    assert chosen["quantile"] == 0.99 and held["false_alarm_rate"] == 0.02
    assert "| **quantile 0.99** | 60 % | 1.0 % | 50 % | 12 | 2.0 % |" in text and "2000 steps before" in text
