"""The plant says when each reading was taken (``tick_start``), and a deadline-aware MPC counts its budget from it."""
import time

import torch

from torchrl_mpc.envs import make_env
from torchrl_mpc.modules import make_allegro_mpc


def test_a_wall_clock_plant_publishes_when_each_reading_was_taken():
    env = make_env("rotation", gap="nominal", seed=0, clock="wall", time_scale=10.0)  # 10 ms ticks
    td = env.reset()
    starts = [float(td["tick_start"])]
    for _ in range(4):
        td["action"] = torch.zeros(16)
        td = env.step(td)["next"]
        starts.append(float(td["tick_start"]))
    assert td["tick_start"].dtype == torch.float64
    ticks = [b - a for a, b in zip(starts[1:], starts[2:])]  # after the first command the ticks run on the clock
    # Tick boundaries: a whole number of ticks apart (more than one where a late command missed some).
    assert all(round(t / 0.01) >= 1 and abs(t - round(t / 0.01) * 0.01) < 1e-6 for t in ticks), ticks
    assert starts[-1] <= time.monotonic()
    env.close()


def test_the_mpc_counts_its_deadline_from_the_published_tick_start():
    env = make_env("rotation", gap="nominal", seed=0)
    mpc = make_allegro_mpc("hex45", horizon=2, num_samples=16, num_elites=2, iterations=2, seed=0,
                           deadline_s=5.0, sub_batch=4)  # 5 s: ample on any machine
    td = env.reset()
    fresh = mpc(td.clone())
    assert int(fresh["mpc_samples"]) == 32  # a fresh reading leaves the whole budget: 2 iterations of 16
    stale = td.clone()
    stale["tick_start"] = td["tick_start"] - 10.0  # a reading 10 s old: its deadline is long past
    late = mpc(stale)
    assert int(late["mpc_samples"]) == 4 and int(late["mpc_iterations"]) == 1  # only the always-run sub-batch
    env.close()
