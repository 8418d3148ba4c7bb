"""The live view: what it shows of a batch (everywhere), and a rerun recording written and read back (where rerun
is installed: ``pip install -e '.[viewer]'``)."""
import functools

import numpy as np
import pytest
import torch

from torchrl_mpc.envs import MEASURED_STATE_LAYOUT, PlantTag, make_env
from torchrl_mpc.evaluation import view_columns
from torchrl_mpc.keys import CONTROLLER_KEY, MPC, POLICY, SHIELD_INTERVENED_KEY


def _plant_batch(steps=12, plant=1, seed=0):
    """A plant's steps as a collector yields them, with who acted and the shield's flags set by hand."""
    env = make_env("rotation", gap="nominal", seed=seed, max_episode_steps=30).append_transform(PlantTag(plant))
    batch = env.rollout(steps, break_when_any_done=False)
    controller = torch.tensor([POLICY] * 4 + [MPC] * 4 + [POLICY] * (steps - 8))
    batch.set(CONTROLLER_KEY, controller)
    batch.set(SHIELD_INTERVENED_KEY, controller == MPC)
    batch.set("shield_hold", torch.zeros(steps, dtype=torch.bool))
    env.close()
    return batch


def test_the_view_shows_the_measured_hand_and_object_and_who_acted():
    batch = _plant_batch()
    columns = view_columns(batch)
    state = batch["next", "measured_state"].double().numpy()
    assert np.array_equal(columns["hand/joint_pos"], state[:, MEASURED_STATE_LAYOUT["joint_pos"]])
    assert np.array_equal(columns["hand/joint_target"], state[:, MEASURED_STATE_LAYOUT["last_command"]])
    assert np.array_equal(columns["object/translation"], state[:, MEASURED_STATE_LAYOUT["object_pos"]])
    w, x, y, z = state[:, MEASURED_STATE_LAYOUT["object_quat"]].T
    assert np.array_equal(columns["object/quaternion_xyzw"], np.stack([x, y, z, w], axis=1))  # rerun's order
    assert columns["controller"].tolist() == batch[CONTROLLER_KEY].tolist()
    assert columns["shield/intervened"].sum() == 4 and columns["reward"].shape == (12,)
    assert "rotation_rad" in columns and "dropped" in columns


def _read_back(path):
    import rerun as rr

    rows = {}  # entity -> column -> values, in the order written (a chunk's rows are in timeline order)
    for chunk in rr.chunk.RrdReader(path).stream():
        table = chunk.to_record_batch()
        rows.setdefault(chunk.entity_path, {})
        for name in table.schema.names:
            if name == "plant_step" or name.split(":")[-1] in ("scalars", "translation", "text"):
                rows.setdefault(chunk.entity_path, {}).setdefault(name, []).extend(table.column(name).to_pylist())
    return rows


def test_a_recording_written_headless_reads_back_step_for_step(tmp_path):
    pytest.importorskip("rerun")
    from torchrl_mpc.evaluation import LiveView

    first, second = _plant_batch(seed=0), _plant_batch(seed=1)
    view = LiveView(tmp_path / "plants.rrd")
    view.log_batch(first)
    view.log_batch(second)  # the same plant: its steps go on along the timeline
    view.close()
    rows = _read_back(tmp_path / "plants.rrd")
    joints = rows["/plant1/hand/joint_pos"]
    assert joints["plant_step"] == list(range(24))
    logged = np.array(joints["Scalars:scalars"])
    expected = torch.cat([first["next", "measured_state"], second["next", "measured_state"]]).double().numpy()
    assert np.allclose(logged, expected[:, MEASURED_STATE_LAYOUT["joint_pos"]])
    assert len(rows["/plant1/object"]["plant_step"]) == 24
    assert any(entity.startswith("/plant1/hand/model/") for entity in rows)  # the 3D hand, from its MJCF
    assert len(rows["/plant1/hand/joints/thj3"]["plant_step"]) == 24  # posed at every step, joint by joint
    events = [text for row in rows["/plant1/events"]["TextLog:text"] for text in row]
    # who is in charge, each time it changes (policy, mpc, policy per batch), and every shield intervention
    assert events.count("mpc in charge") == 2 and sum("shield intervened" in e for e in events) == 8


def test_a_tapped_env_streams_each_step_and_each_episode_start(tmp_path):
    pytest.importorskip("rerun")
    from torchrl_mpc.evaluation import LiveView, LiveViewTap

    view = LiveView(tmp_path / "eval.rrd", hand_model=None)
    env = make_env("rotation", gap="nominal", seed=0, max_episode_steps=5).append_transform(LiveViewTap(view, "eval"))
    rollouts = [env.rollout(5, break_when_any_done=True) for _ in range(2)]
    view.close()
    rows = _read_back(tmp_path / "eval.rrd")
    assert rows["/eval/hand/joint_pos"]["plant_step"] == list(range(10))  # every step of both episodes, in order
    logged = np.array(rows["/eval/object"]["Transform3D:translation"]).reshape(10, 3)
    states = torch.cat([r["next", "measured_state"] for r in rollouts]).double().numpy()
    assert np.allclose(logged, states[:, MEASURED_STATE_LAYOUT["object_pos"]])
    events = [text for row in rows["/eval/events"]["TextLog:text"] for text in row]
    assert events.count("episode starts") == 2


@pytest.mark.slow  # a plant worker process starts in 15 to 35 s on two busy cores
def test_the_async_runner_streams_every_batch_it_receives_to_the_view(tmp_path):
    pytest.importorskip("rerun")
    from test_trainers import _async_plant, _evaluate, _plant_learner, _tiny_mpc

    from torchrl_mpc.collectors import ChunkSchedule
    from torchrl_mpc.evaluation import LiveView
    from torchrl_mpc.trainers import AsyncRunner, OnlineRun

    run = OnlineRun(_plant_learner(), tmp_path / "run", evaluate=_evaluate, eval_every=20, checkpoint_every=20,
                    fingerprint={}, total_steps=30)
    view = LiveView(tmp_path / "live.rrd")
    summary = AsyncRunner(run, [functools.partial(_async_plant, 0)], mpc=_tiny_mpc(),
                          schedule=ChunkSchedule(p0=0.5, ramp_steps=20, chunk_length=5), frames_per_batch=10,
                          total_steps=30, viewer=view).run()
    view.close()
    rows = _read_back(tmp_path / "live.rrd")
    assert len(rows["/plant0/hand/joint_pos"]["plant_step"]) == summary["online_steps"]
    logged = np.array(rows["/plant0/controller"]["Scalars:scalars"]).reshape(-1)
    assert int((logged == MPC).sum()) == summary["mpc_steps"]  # the controller in charge, step for step


class _Collecting:
    """A stand-in view: what the runner hands it, or an error on the second batch."""

    def __init__(self, fail_at=None):
        self.steps, self.fail_at = [], fail_at

    def log_batch(self, batch):
        if len(self.steps) == self.fail_at:
            raise OSError("the viewer went away")
        self.steps.append(batch.numel())


def test_the_lockstep_runner_feeds_its_view_and_goes_on_without_a_failed_one(tmp_path, capsys):
    from test_trainers import _evaluate, _plant_learner

    from torchrl_mpc.trainers import LockstepRunner, OnlineRun

    run = OnlineRun(_plant_learner(), tmp_path, evaluate=_evaluate, eval_every=20, checkpoint_every=20, fingerprint={},
                    total_steps=30)
    view = _Collecting(fail_at=2)
    runner = LockstepRunner(run, make_env("rotation", gap="nominal", seed=0, max_episode_steps=30), frames_per_batch=10,
                            total_steps=30, viewer=view)
    assert runner.run()["online_steps"] == 30  # the run went on after its view failed at the third batch
    assert view.steps == [10, 10] and runner.viewer is None and "live view failed" in capsys.readouterr().out
