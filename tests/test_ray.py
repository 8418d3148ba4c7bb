"""Plants on Ray: ScaffoldedCollector and AsyncRunner with ``backend="ray"`` on a local Ray cluster.

Skipped where Ray is not installed (``pip install -e '.[ray]'``; CI's install has no Ray). Slow: a local Ray
instance and one actor per plant take tens of seconds to start on two cores, before the first step.
"""
import functools
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from torchrl.envs import Transform

ray = pytest.importorskip("ray")

from torchrl_mpc.collectors import CONTROLLER_KEY, MPC, ChunkSchedule, ScaffoldedCollector, WEIGHTS_VERSION_KEY  # noqa: E402
from torchrl_mpc.envs import PLANT_ID_KEY, PlantTag, make_env  # noqa: E402
from torchrl_mpc.modules import make_actor, make_allegro_mpc  # noqa: E402

pytestmark = pytest.mark.slow

TESTS = str(Path(__file__).parent)
# Ray's workers unpickle the plant constructors below by reference: they import this folder's modules.
RAY_INIT = dict(num_cpus=2, include_dashboard=False, runtime_env={"env_vars": {"PYTHONPATH": TESTS}})


def _tagged_plant(seed):
    return make_env("rotation", gap="nominal", seed=seed, max_episode_steps=30).append_transform(PlantTag(seed))


class DieAfter(Transform):
    """Ends the plant's process after ``steps`` steps: a worker (or its node) lost mid-run."""

    def __init__(self, steps):
        super().__init__()
        self.left = steps

    def _step(self, tensordict, next_tensordict):
        self.left -= 1
        if self.left == 0:
            os._exit(1)
        return next_tensordict


def lost_plant(i, after):
    env = make_env("rotation", gap="nominal", seed=100 + i, max_episode_steps=30)
    return env.append_transform(PlantTag(i)).append_transform(DieAfter(after))


def plant_noting_its_node(i, folder):
    """Plant ``i``, noting the id of the Ray node it is built on as a line of ``folder/plant<i>.node``."""
    with open(Path(folder, f"plant{i}.node"), "a") as f:
        f.write(ray.get_runtime_context().get_node_id() + "\n")
    return _tagged_plant(i)


@pytest.fixture(scope="module")
def local_ray():
    ray.init(**RAY_INIT)
    yield
    ray.shutdown()


def test_two_plants_on_ray_act_with_the_published_weights_and_keep_their_own_schedules(local_ray):
    plants = [functools.partial(_tagged_plant, s) for s in (0, 1)]
    actor = make_actor(60, 16, num_cells=(16,))
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    ramp = 40  # per plant: after 40 of its own steps a plant never runs the MPC again
    collector = ScaffoldedCollector(plants, actor, mpc, ChunkSchedule(p0=0.0, ramp_steps=ramp, chunk_length=5),
                                    frames_per_batch=20, total_frames=4000, seed=0, backend="ray", sync=False)
    plant_steps, late_mpc_steps, after_publish = {0: 0, 1: 0}, 0, {0: [], 1: []}
    for i, batch in enumerate(collector):
        assert batch.shape == (20,) and batch.get(("next", "observation")).shape == (20, 60)
        plant = int(batch[PLANT_ID_KEY][0])
        if plant_steps[plant] >= ramp:  # past this plant's own ramp: a publish must not have reset its schedule
            late_mpc_steps += int((batch[CONTROLLER_KEY] == MPC).sum())
        plant_steps[plant] += batch.numel()
        if int(batch[WEIGHTS_VERSION_KEY].min()) >= 7:
            after_publish[plant].append(batch["action"][batch[CONTROLLER_KEY] != MPC])
        if i == 1:
            with torch.no_grad():  # the learner's new weights: a policy whose mean saturates at +1
                for name, p in actor.named_parameters():
                    p.zero_()
                    if "loc_head.bias" in name:
                        p.fill_(20.0)
            collector.send(7, collector.snapshot(7))  # a copy, as a driver's publishing thread sends it
        elif i > 1:
            collector.publish(version=7 + i)  # each publish must leave every plant's schedule alone
        if min(plant_steps.values()) > ramp + 40 and all(after_publish.values()):
            break
    collector.shutdown()
    assert min(plant_steps.values()) > ramp and late_mpc_steps == 0  # both plants fed the learner, past their ramps
    for actions in after_publish.values():  # the steps that record version 7 or later acted with the saturated weights
        acted = torch.cat(actions)
        assert acted.numel() and (acted > 0.9).float().mean() > 0.9


def test_plants_asking_for_resources_the_cluster_lacks_are_refused_before_anything_runs(local_ray):
    plants = [functools.partial(_tagged_plant, s) for s in (0, 1)]
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=4, num_elites=2, iterations=1, seed=0)
    with pytest.raises(ValueError, match="'rig': 1"):
        ScaffoldedCollector(plants, make_actor(60, 16, num_cells=(16,)), mpc, ChunkSchedule(), frames_per_batch=10,
                            backend="ray", backend_options={"remote_configs": {"num_cpus": 1, "resources": {"rig": 1}}})


def test_a_plant_lost_on_ray_stops_the_run_with_a_consistent_checkpoint_that_resumes(tmp_path):
    # In a subprocess with its own local Ray instance and a timeout: the run must stop, and the process exit.
    script = textwrap.dedent(f"""
        import functools, json, pathlib, sys
        sys.path.insert(0, {TESTS!r})
        import ray
        from test_ray import RAY_INIT, lost_plant
        from test_trainers import _async_plant, _evaluate, _plant_learner, _tiny_mpc
        from torchrl_mpc.collectors import ChunkSchedule
        from torchrl_mpc.persistence import CheckpointStore, MetricsTable
        from torchrl_mpc.trainers import AsyncRunner, OnlineRun
        ray.init(**RAY_INIT)
        out = pathlib.Path({str(tmp_path)!r})
        store = CheckpointStore(out / "checkpoint")

        def runner(plants):
            run = OnlineRun(_plant_learner(), out, evaluate=_evaluate, eval_every=20, checkpoint_every=20,
                            fingerprint={{}}, total_steps=120, resume_from=store.load() if store.exists() else None)
            return AsyncRunner(run, plants, mpc=_tiny_mpc(), schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5),
                               frames_per_batch=10, total_steps=120, publish_every_updates=2, backend="ray",
                               plants_table=MetricsTable(out / "plants.csv", resume=store.exists()))

        try:  # plant 1's process ends at its 25th step
            runner([functools.partial(_async_plant, 0), functools.partial(lost_plant, 1, 25)]).run()
            stopped = None
        except RuntimeError as err:
            stopped = str(err)
        at_stop = store.load().meta["counters"]["online_steps"]
        summary = runner([functools.partial(_async_plant, i) for i in range(2)]).run()  # the rerun resumes
        print(json.dumps(dict(stopped=stopped, at_stop=at_stop, steps=summary["online_steps"],
                              publishes=summary["realtime"]["publishes"], backend=summary["realtime"]["backend"],
                              plants=[r["steps"] for r in summary["realtime"]["plants_table"]])))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    import json

    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["stopped"] is not None and "a plant stopped" in result["stopped"]  # the run stopped, not degraded
    assert result["at_stop"] >= 10  # a checkpoint of the batches received before the loss (it loaded: consistent)
    assert result["steps"] >= 120 and result["backend"] == "ray" and result["publishes"] >= 1
    assert all(steps > 0 for steps in result["plants"])  # after the resume, both plants fed the one learner
    rows = (tmp_path / "evaluations.csv").read_text().splitlines()[1:]
    steps = [int(r.split(",")[0]) for r in rows]
    assert steps == sorted(steps) and steps[-1] >= 120  # one curve across the stop


def test_plants_asking_for_a_rig_run_on_the_node_that_has_one(tmp_path):
    # The head + workers setup of docs/ray.md on one machine: a head with cores but no rig, a worker node with
    # two rigs; ray_plant_resources asks each plant for a rig, so both must land on the worker node.
    script = textwrap.dedent(f"""
        import functools, json, pathlib, sys
        sys.path.insert(0, {TESTS!r})
        import ray
        from ray.cluster_utils import Cluster
        from test_ray import RAY_INIT, plant_noting_its_node
        from test_trainers import _evaluate, _plant_learner, _tiny_mpc
        from torchrl_mpc.collectors import ChunkSchedule
        from torchrl_mpc.trainers import AsyncRunner, OnlineRun
        cluster = Cluster(initialize_head=True, head_node_args=dict(num_cpus=2, include_dashboard=False))
        rigs = cluster.add_node(num_cpus=2, resources={{"rig": 2}})
        ray.init(address=cluster.address, runtime_env=RAY_INIT["runtime_env"])
        out = pathlib.Path({str(tmp_path)!r})
        run = OnlineRun(_plant_learner(), out / "run", evaluate=_evaluate, eval_every=20, checkpoint_every=20,
                        fingerprint={{}}, total_steps=40)
        summary = AsyncRunner(run, [functools.partial(plant_noting_its_node, i, out) for i in range(2)], mpc=_tiny_mpc(),
                              schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5), frames_per_batch=10,
                              total_steps=40, backend="ray",
                              ray_plant_resources={{"num_cpus": 1, "resources": {{"rig": 1}}}}).run()
        print(json.dumps(dict(steps=summary["online_steps"], rig_node=rigs.node_id,
                              plants=[r["steps"] for r in summary["realtime"]["plants_table"]])))
        ray.shutdown()
        cluster.shutdown()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, (proc.stdout[-2000:], proc.stderr[-3000:])
    import json

    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["steps"] >= 40 and all(steps > 0 for steps in result["plants"])
    # Every plant env was built where the rigs are, the collector's spec probe of plant 0 included: none in the
    # learner's process (a rig's env may only be buildable on its own machine).
    builds = {i: (tmp_path / f"plant{i}.node").read_text().split() for i in range(2)}
    assert builds[0] == [result["rig_node"]] * 2 and builds[1] == [result["rig_node"]]


def test_a_learner_that_fails_stops_the_ray_plants_and_commits_its_checkpoint(local_ray, tmp_path):
    from test_trainers import _async_plant, _evaluate, _plant_learner, _tiny_mpc

    from torchrl_mpc.persistence import CheckpointStore
    from torchrl_mpc.trainers import AsyncRunner, OnlineRun

    learner = _plant_learner()
    update, calls = learner.update, [0]

    def fail_on_the_fifth(batch=None):
        calls[0] += 1
        if calls[0] == 5:
            raise RuntimeError("injected learner fault")
        return update(batch)

    learner.update = fail_on_the_fifth
    run = OnlineRun(learner, tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={},
                    total_steps=400)
    runner = AsyncRunner(run, [functools.partial(_async_plant, i) for i in range(2)], mpc=_tiny_mpc(),
                         schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5), frames_per_batch=10,
                         total_steps=400, publish_every_updates=2, backend="ray")
    with pytest.raises(RuntimeError, match="injected learner fault"):
        runner.run()
    generation = CheckpointStore(tmp_path / "checkpoint").load()
    counters = generation.meta["counters"]
    assert counters["online_steps"] >= 16 and counters["updates"] == 4  # the steps received, the updates done
    _plant_learner().restore(generation, fingerprint={})  # its replay holds exactly the counted rows
    # The plants were stopped: their actors gave their cores back to the cluster.
    deadline = time.monotonic() + 30
    while ray.available_resources().get("CPU", 0) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert ray.available_resources().get("CPU", 0) == 2
