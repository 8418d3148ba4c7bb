"""The chunked MPC/policy schedule: math, chunk boundaries, resets, batches, K, state_dict, Collector."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded

from torchrl_mpc.collectors import CONTROLLER_KEY, ChunkSchedule, ChunkedMixturePolicy, MPC, POLICY

ACT = 3


class Constant(TensorDictModuleBase):
    """A controller that writes a constant action and counts the rows it was asked for."""

    def __init__(self, value, extra_key=None):
        super().__init__()
        self.value, self.extra_key = value, extra_key
        self.in_keys, self.out_keys = ["observation"], ["action"] + ([extra_key] if extra_key else [])
        self.rows_seen, self.calls, self.env_ids, self.is_init_seen = 0, 0, [], []

    def forward(self, td):
        self.calls += 1
        self.rows_seen += td.shape[0]
        self.env_ids.append(td.get("env_id", None))
        self.is_init_seen.append(td.get("is_init", None))
        td.set("action", torch.full((*td.shape, ACT), float(self.value)))
        if self.extra_key:
            td.set(self.extra_key, torch.full(td.shape, 7.0))
        return td


def make_mix(p0=0.5, K=100, L=4, seed=0):
    policy, mpc = Constant(0.0), Constant(1.0, extra_key="mpc_cost")
    spec = Composite(action=Bounded(-1, 1, shape=(ACT,)), mpc_cost=Unbounded(()))
    return ChunkedMixturePolicy(policy, mpc, ChunkSchedule(p0=p0, ramp_steps=K, chunk_length=L), spec=spec, seed=seed)


def step_td(n, is_init=None):
    td = TensorDict({"observation": torch.zeros(n, 5)}, [n])
    td["is_init"] = torch.zeros(n, 1, dtype=torch.bool) if is_init is None else torch.as_tensor(is_init).reshape(n, 1)
    return td


@pytest.mark.parametrize("k, expected", [(0, 0.5), (1500, 0.625), (6000, 1.0), (60000, 1.0)])
def test_schedule_math(k, expected):
    assert ChunkSchedule().policy_prob(k) == pytest.approx(expected)


def test_schedule_with_zero_ramp_is_policy_only():
    assert ChunkSchedule(ramp_steps=0).policy_prob(0) == 1.0


@pytest.mark.parametrize("kwargs, match", [
    (dict(chunk_length=0), "chunk_length"),
    (dict(p0=1.5), "p0"),
    (dict(p0=-0.1), "p0"),
    (dict(ramp_steps=-1), "ramp_steps"),
])
def test_invalid_schedules_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ChunkSchedule(**kwargs)


@pytest.mark.parametrize("n_envs", [1, 3])
def test_chunks_are_constant_and_switch_only_at_boundaries_or_resets(n_envs):
    L = 4
    mix = make_mix(p0=0.5, K=10_000, L=L, seed=1)
    gen = torch.Generator().manual_seed(0)
    controllers, resets = [], []
    for t in range(200):
        is_init = torch.rand(n_envs, generator=gen) < 0.03 if t else torch.ones(n_envs, dtype=torch.bool)
        out = mix(step_td(n_envs, is_init))
        controllers.append(out[CONTROLLER_KEY].clone())
        resets.append(is_init)
        # The action is the acting controller's own.
        assert torch.equal(out["action"][:, 0], out[CONTROLLER_KEY].float())
    controllers, resets = torch.stack(controllers), torch.stack(resets)
    for env in range(n_envs):
        since_start = 0
        for t in range(200):
            if resets[t, env] or since_start == L:
                since_start = 0  # a new chunk may start here
            elif t > 0:
                assert controllers[t, env] == controllers[t - 1, env], (env, t)
            since_start += 1
    assert (controllers == MPC).any() and (controllers == POLICY).any()


def test_draws_follow_the_ramp():
    mix = make_mix(p0=0.0, K=4000, L=1, seed=0)
    ctrl = torch.stack([mix(step_td(1))[CONTROLLER_KEY] for _ in range(4000)]).squeeze(-1).float()
    policy_share = 1 - ctrl  # expected share at step k: k / 4000
    assert policy_share[:1000].mean().item() == pytest.approx(0.125, abs=0.04)
    assert policy_share[3000:].mean().item() == pytest.approx(0.875, abs=0.04)


def test_mpc_is_never_called_after_K_even_mid_chunk():
    mix = make_mix(p0=0.0, K=10, L=40, seed=0)  # p0 = 0: the MPC owns the first chunk
    for _ in range(10):
        assert mix(step_td(1))[CONTROLLER_KEY].item() == MPC
    calls = mix.mpc.calls
    for _ in range(50):
        assert mix(step_td(1))[CONTROLLER_KEY].item() == POLICY
    assert mix.mpc.calls == calls and mix.mpc_fraction == 0.0


def test_only_owned_rows_reach_each_controller_with_env_ids_and_chunk_resets():
    mix = make_mix(p0=0.5, K=10_000, L=3, seed=2)
    n, steps = 4, 30
    for _ in range(steps):
        out = mix(step_td(n))
        assert out["mpc_cost"].shape == (n,)
        assert torch.all(out["mpc_cost"][out[CONTROLLER_KEY] == POLICY] == 0)
        assert torch.all(out["mpc_cost"][out[CONTROLLER_KEY] == MPC] == 7.0)
    assert mix.policy.rows_seen + mix.mpc.rows_seen == n * steps
    assert all(ids is not None and ids.max() < n for ids in mix.mpc.env_ids)
    # Every MPC chunk starts with is_init=True (3-step chunks: at least a third of MPC calls).
    starts = sum(int(x.sum()) for x in mix.mpc.is_init_seen)
    assert starts >= mix.mpc.rows_seen / 3 - 1


def test_the_env_id_key_follows_the_mpc():
    policy, mpc = Constant(0.0), Constant(1.0)
    mpc.env_id_key = "rig"  # an MPC that keeps its plans under another key (MPCPolicy(env_id_key="rig"))
    seen = []
    mpc.forward = lambda td, f=mpc.forward: (seen.append(td.get("rig", None)), f(td))[1]
    mix = ChunkedMixturePolicy(policy, mpc, ChunkSchedule(p0=0.0, ramp_steps=100, chunk_length=4), seed=0)
    out = mix(step_td(3))
    assert mix.env_id_key == "rig" and seen[0].tolist() == [0, 1, 2] and "rig" not in out.keys()
    assert ChunkedMixturePolicy(policy, Constant(1.0), ChunkSchedule(), env_id_key="plant").env_id_key == "plant"


def test_state_dict_round_trip_continues_the_same_draws():
    a = make_mix(seed=5)
    for _ in range(13):
        a(step_td(2))
    state = a.state_dict()
    b = make_mix(seed=99)
    b.load_state_dict(state)
    assert int(b.steps) == 26
    for _ in range(30):
        assert torch.equal(a(step_td(2))[CONTROLLER_KEY], b(step_td(2))[CONTROLLER_KEY])


def test_stock_collector_drives_the_mixture():
    from torchrl.collectors import Collector
    from torchrl.envs import InitTracker, TransformedEnv
    from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

    env = TransformedEnv(ContinuousActionVecMockEnv(), InitTracker())
    dim = env.action_spec.shape[-1]
    policy = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], dim), ["observation"], ["action"])
    mpc = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], dim), 0.5), ["observation"], ["action"])
    mix = ChunkedMixturePolicy(policy, mpc, ChunkSchedule(p0=0.5, ramp_steps=10_000, chunk_length=4),
                               spec=Composite(action=env.action_spec), seed=0)
    collector = Collector(env, mix, frames_per_batch=10, total_frames=50)
    batches = [b for b in collector]
    collector.shutdown()
    ctrl = torch.cat([b[CONTROLLER_KEY].reshape(-1) for b in batches])
    assert ctrl.numel() == 50 and int(mix.steps) == 50
    actions = torch.cat([b["action"][..., 0].reshape(-1) for b in batches])
    assert torch.equal(actions == 0.5, ctrl == MPC)
