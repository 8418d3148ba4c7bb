"""docs/composing.md runs as written: its code blocks, executed in order, run the parts on gymnasium's
Pendulum-v1 with a scripted scaffold, and the collector's batches go into the mixed replay as they come."""
import math
import re
from pathlib import Path

import pytest
import torch

from torchrl_mpc.collectors import MPC, POLICY
from torchrl_mpc.data import OFFLINE, ONLINE

DOC = Path(__file__).resolve().parents[1] / "docs" / "composing.md"
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def _blocks(text: str) -> list[tuple[int, str]]:
    """``(first line number, code)`` of each python block."""
    return [(text.count("\n", 0, m.start(1)), m.group(1)) for m in FENCE.finditer(text)]


def _keys(td) -> set:
    return {k if isinstance(k, tuple) else (k,) for k in td.keys(True, True)}


@pytest.fixture(scope="module")
def doc():
    blocks = _blocks(DOC.read_text())
    namespace = {"__name__": "composing"}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small networks: one thread is faster than two on a shared 2-core machine
    try:
        for line, code in blocks:
            # Padded so that a traceback points at the line of the page.
            exec(compile("\n" * line + code, str(DOC), "exec"), namespace)
    finally:
        torch.set_num_threads(threads)
    namespace["_blocks"] = blocks
    return namespace


def test_the_page_has_its_code_and_extends_with_the_batches_as_they_come(doc):
    code = "\n".join(block for _, block in doc["_blocks"])
    assert len(doc["_blocks"]) == 6
    assert "replay.extend(batch)\n" in code  # the online loop hands the batch over untouched


def test_the_collector_batches_hold_more_than_the_replay_stores(doc):
    batch, replay, offline = doc["batch"], doc["replay"], doc["offline"]
    extras = {"collector", "episode_reward", "step_count", "loc", "scale", "action_log_prob", "weights_version",
              "controller"}
    assert extras <= set(batch.keys())
    assert batch.batch_size == (200,) and batch["observation"].shape == (200, 3) and batch["action"].shape == (200, 1)
    stored = {k if isinstance(k, tuple) else (k,) for k in replay.stored_keys}
    assert stored == _keys(offline[:1])  # the offline buffer's keys, by default
    assert {("loc",), ("scale",), ("action_log_prob",), ("controller",), ("weights_version",)}.isdisjoint(stored)
    assert {("next", "action"), ("next_action_valid",), ("collector", "traj_ids")} <= stored
    assert len(replay.online_buffer) == 600 and len(offline) == 600
    assert _keys(replay.online_buffer[:600]) == stored
    # the online rows are the collector's: the last batch is the newest 200 rows, in order
    torch.testing.assert_close(replay.online_buffer[400:600]["observation"], batch["observation"])


def test_the_mixed_sample_has_the_exact_offline_share(doc):
    replay = doc["replay"]
    for batch_size in (128, 10, 257):
        sample = replay.sample(batch_size)
        n_offline = math.floor(0.3 * batch_size + 0.5)
        assert sample["source"].tolist() == [OFFLINE] * n_offline + [ONLINE] * (batch_size - n_offline)
        assert _keys(sample) == {k if isinstance(k, tuple) else (k,) for k in replay.stored_keys} | {("source",)}
    # offline rows come from the scaffold's data, online rows from the collector's
    sample = replay.sample(128)
    offline_obs, online_obs = doc["offline"][:600]["observation"], replay.online_buffer[:600]["observation"]
    assert all((offline_obs == row).all(-1).any() for row in sample["observation"][:38])
    assert all((online_obs == row).all(-1).any() for row in sample["observation"][38:])


def test_a_batch_missing_a_stored_key_is_named_and_not_written(doc):
    assert doc["missing_key_error"].startswith("the data lacks stored keys ['next_action_valid']")
    replay = doc["replay"]
    with pytest.raises(ValueError, match=r"lacks stored keys \['next.action', 'next_action_valid'\]"):
        replay.extend(doc["batch"].exclude(("next", "action"), "next_action_valid"))
    assert len(replay.online_buffer) == 600


def test_the_losses_are_finite_and_pretraining_fits_the_scaffold(doc):
    bc, sarsa, sac = doc["bc_losses"], doc["sarsa_losses"], doc["sac_losses"]
    assert len(bc) == 100 and len(sarsa) == 100 and len(sac) == 75 == doc["updates"]
    assert all(math.isfinite(v) for v in bc + sarsa + [v for step in sac for v in step.values()])
    assert sum(bc[-10:]) < sum(bc[:10])  # BC fits the scaffold's actions
    assert sum(sarsa[-10:]) < sum(sarsa[:10])


def test_the_scaffold_and_the_policy_shared_the_steps_by_chunks(doc):
    collector, batch = doc["collector"], doc["batch"]
    steps = collector.controller_steps
    assert int(steps[POLICY]) > 0 and int(steps[MPC]) > 0 and int(steps.sum()) == 600
    # a controller keeps a chunk of 20 steps (an episode start, every 200 steps here, also starts one)
    controller = batch["controller"]
    switches = (controller[1:] != controller[:-1]).nonzero().squeeze(-1) + 1
    assert all(int(s) % 20 == 0 for s in switches)
    # the last batch acted with the weights published after the second batch's updates
    assert batch["weights_version"].unique().tolist() == [50]
