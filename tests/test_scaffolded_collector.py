"""ScaffoldedCollector: the chunked mixture on TorchRL's Collector, in-process and with plants in worker processes."""
import functools

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Composite, Unbounded
from torchrl.testing.mocking_classes import ContinuousActionVecMockEnv

from tensordict import TensorDict

from torchrl_mpc.collectors import CONTROLLER_KEY, ChunkSchedule, MPC, ScaffoldedCollector, WEIGHTS_VERSION_KEY
from torchrl_mpc.envs import PLANT_ID_KEY, PlantTag, make_env
from torchrl_mpc.modules import make_actor, make_allegro_mpc


class CountingModule(TensorDictModule):
    """A constant controller with an output spec, like the MPC, that counts its calls."""

    def __init__(self, value, dim=7):
        super().__init__(lambda obs: torch.full_like(obs, value), ["observation"], ["action"])
        self.calls = 0
        self.dim = dim

    @property
    def spec(self):
        return Composite(action=Unbounded((self.dim,)))

    def forward(self, td, *args, **kwargs):
        self.calls += 1
        return super().forward(td, *args, **kwargs)


def test_mock_env_mixture_measures_the_mpc_share_and_never_plans_at_construction():
    env = ContinuousActionVecMockEnv()
    learned = TensorDictModule(lambda obs: torch.zeros_like(obs), ["observation"], ["action"])
    mpc = CountingModule(0.5)
    collector = ScaffoldedCollector(env, learned, mpc, ChunkSchedule(p0=0.5, ramp_steps=60, chunk_length=4),
                                    frames_per_batch=10, total_frames=80, seed=0)
    assert mpc.calls == 0  # the spec came from the learned policy and the env, not from a plan
    mpc_steps = 0
    for batch in collector:
        is_mpc = batch[CONTROLLER_KEY] == MPC
        mpc_steps += int(is_mpc.sum())
        assert (batch["action"][is_mpc] == 0.5).all() and (batch["action"][~is_mpc] == 0).all()
    collector.shutdown()
    assert 0 < mpc_steps < 80 and collector.mpc_fraction == pytest.approx(mpc_steps / 80)
    assert collector.policy.measured_mpc_fraction == pytest.approx(mpc_steps / 80)
    assert collector.policy.mpc_fraction == 0.0  # the schedule's probability after the ramp: a different figure


def test_several_plants_need_a_backend():
    fns = [functools.partial(ContinuousActionVecMockEnv)] * 2
    learned = TensorDictModule(lambda obs: torch.zeros_like(obs), ["observation"], ["action"])
    with pytest.raises(ValueError, match="need a backend"):
        ScaffoldedCollector(fns, learned, CountingModule(1.0), ChunkSchedule(p0=0.5, ramp_steps=10, chunk_length=2),
                            frames_per_batch=10)


def test_two_local_plants_feed_one_learner_and_receive_its_weights():
    plants = [functools.partial(_tagged_plant, s) for s in (0, 1)]
    actor = make_actor(60, 16, num_cells=(16,))
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    # Workers stream as soon as each is up, so under load one plant may fill the first batches alone: collect
    # until each plant has sent two batches after the publish (the frame budget is only a cap).
    collector = ScaffoldedCollector(plants, actor, mpc, ChunkSchedule(p0=0.5, ramp_steps=40, chunk_length=5),
                                    frames_per_batch=20, total_frames=4000, seed=0, backend="process", sync=False)
    after_publish = {0: [], 1: []}  # per plant: its policy steps' actions in batches after the publish
    published = False
    for i, batch in enumerate(collector):
        assert batch.shape == (20,) and batch.get(("next", "observation")).shape == (20, 60)
        if published:
            after_publish[int(batch[PLANT_ID_KEY][0])].append(batch["action"][batch[CONTROLLER_KEY] != MPC])
        if i == 1:
            with torch.no_grad():  # the learner's new weights: a policy whose mean saturates at +1
                for name, p in actor.named_parameters():
                    p.zero_()
                    if "loc_head.bias" in name:
                        p.fill_(20.0)
            collector.update_policy_weights_()
            published = True
        if all(len(actions) >= 2 for actions in after_publish.values()):
            break
    collector.shutdown()
    assert all(len(actions) >= 2 for actions in after_publish.values())  # both plants fed the learner
    for actions in after_publish.values():  # a batch in flight at the publish may hold the old weights, not the last
        last = torch.cat(actions[1:])
        assert last.numel() and (last > 0.9).float().mean() > 0.9  # each worker acts with the published weights


def _tagged_plant(seed):
    return make_env("rotation", gap="nominal", seed=seed).append_transform(PlantTag(seed))


def test_publishing_sends_the_actor_only_and_each_plant_keeps_its_schedule():
    plants = [functools.partial(_tagged_plant, s) for s in (0, 1)]
    actor = make_actor(60, 16, num_cells=(16,))
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    ramp = 40  # per plant: after 40 of its own steps a plant never runs the MPC again
    # The frame budget is a cap: collect until both plants are past their ramp (one may start late under load).
    collector = ScaffoldedCollector(plants, actor, mpc, ChunkSchedule(p0=0.0, ramp_steps=ramp, chunk_length=5),
                                    frames_per_batch=20, total_frames=4000, seed=0, backend="process", sync=False)
    late_mpc_steps, versions, plant_steps = 0, [], {0: 0, 1: 0}
    for i, batch in enumerate(collector):
        versions.append(int(batch[WEIGHTS_VERSION_KEY].max()))
        plant = int(batch[PLANT_ID_KEY][0])
        if plant_steps[plant] >= ramp:  # this plant's own steps are past its ramp
            late_mpc_steps += int((batch[CONTROLLER_KEY] == MPC).sum())
        plant_steps[plant] += batch.numel()
        collector.publish(version=i + 1)  # the learner's counters (all zero) must not reset the workers'
        if min(plant_steps.values()) > ramp + 40:
            break
    collector.shutdown()
    assert min(plant_steps.values()) > ramp  # both plants got past the ramp
    assert late_mpc_steps == 0
    assert max(versions) >= 1  # steps record the version of the weights they acted with


def test_stale_or_incompatible_weights_are_refused():
    env = make_env("rotation", gap="nominal", seed=0)
    actor = make_actor(60, 16, num_cells=(16,))
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    collector = ScaffoldedCollector(env, actor, mpc, ChunkSchedule(p0=0.5, ramp_steps=40, chunk_length=5),
                                    frames_per_batch=10, total_frames=10, seed=0, weights_version=5)
    with pytest.raises(ValueError, match="not newer"):
        collector.publish(version=5)
    wrong = TensorDict.from_module(make_actor(60, 16, num_cells=(8,))).data
    with pytest.raises(ValueError, match="incompatible weights"):
        collector.publish(version=6, weights=wrong)
    right = TensorDict.from_module(make_actor(60, 16, num_cells=(16,))).data.apply(torch.zeros_like)
    collector.publish(version=6, weights=right)
    assert all(float(p.detach().abs().sum()) == 0 for p in actor.parameters()) and int(collector.policy.weights_version) == 6
    assert int(next(iter(collector))[WEIGHTS_VERSION_KEY].max()) == 6
    collector.shutdown()


def test_every_step_carries_its_own_controller_outputs():
    # The collector carries the spec's keys from step to step: each step must still hold this step's
    # outputs (the MPC's plan time, the policy's loc), not the carried-over ones.
    env = make_env("rotation", gap="nominal", seed=0)
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    collector = ScaffoldedCollector(env, make_actor(60, 16, num_cells=(16,)), mpc,
                                    ChunkSchedule(p0=0.5, ramp_steps=1000, chunk_length=3),
                                    frames_per_batch=30, total_frames=30, seed=0)
    batch = next(iter(collector))
    collector.shutdown()
    by_mpc = batch[CONTROLLER_KEY] == MPC
    assert by_mpc.any() and (~by_mpc).any()
    assert (batch["mpc_plan_ms"][by_mpc] > 0).all() and (batch["mpc_plan_ms"][~by_mpc] == 0).all()
    loc = batch["loc"][~by_mpc]
    assert (loc[1:] != loc[:-1]).any(-1).all()  # a fresh loc every policy step


FAILING_START = """
import functools
from torchrl_mpc.collectors import ChunkSchedule, ScaffoldedCollector
from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import make_actor, make_allegro_mpc

def lost_plant():
    raise OSError("plant 1: the hand's driver is not connected")

if __name__ == "__main__":
    plants = [functools.partial(make_env, "rotation", gap="nominal", seed=0), lost_plant]
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    try:
        schedule = ChunkSchedule(p0=0.5, ramp_steps=40, chunk_length=5)
        ScaffoldedCollector(plants, make_actor(60, 16, num_cells=(16,)), mpc, schedule,
                            frames_per_batch=20, total_frames=400, seed=0, backend="process", sync=False)
    except OSError as err:
        print("refused:", str(err).splitlines()[0])
"""


def test_plants_that_fail_to_start_leave_a_process_that_exits(tmp_path):
    # The weight-sync scheme made for the workers used to be left to the interpreter's exit, whose __del__ then
    # waited for ever on a queue: a run whose plant could not start (or was Ctrl-C'd while starting) never exited.
    import subprocess
    import sys

    script = tmp_path / "failing_start.py"
    script.write_text(FAILING_START)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "refused: plant 1: the hand's driver is not connected", proc.stdout
