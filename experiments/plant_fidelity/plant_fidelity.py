"""How fast do the plant's fingers move under a learned policy, against the real Allegro driver's limits?

Runs a learner's deterministic policy for STEPS control steps on the hardware-like plant (continuous
episodes, a drop resets) and records, per control step, the fastest joint: its speed averaged over the
100 ms tick (finite difference of the encoder readings, what a rig measures) and at the end of the tick
(the simulator's joint velocity). Public reference (simlabrobotics/allegro_hand_ros, the velocity-saturation
controller allegro_node_velsat.cpp): the driver's joint speed limit is 10 rad/s ("with a max of 10 rad/s,
6 rad/s is achieved within the ~90 degree range of each finger joint"; "13 rad/s (envelope) is a high max";
"maxTorque = 0.7 N.m"), with the torque loop at 3 ms (Allegro CAN protocol v4.0, Wonik Robotics wiki).

    python experiments/plant_fidelity/plant_fidelity.py runs/paper/online/async_full_seed0/checkpoint --steps 3000
Writes experiments/plant_fidelity/joint_speeds.json; the last line is the summary.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from torchrl_mpc.persistence import load_learner_state, write_json
from torchrl_mpc.envs import make_env
from torchrl_mpc.envs.measured_state import MEASURED_STATE_LAYOUT
from torchrl_mpc.modules import make_actor

HERE = Path(__file__).resolve().parent  # this experiment's folder: its results are written beside it

DRIVER = dict(velocity_limit_rad_s=10.0, achieved_rad_s=6.0, envelope_rad_s=13.0, max_torque_nm=0.7, torque_loop_ms=3.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a learner: a run's checkpoint/ directory or a learner file")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--out", type=Path, default=HERE / "joint_speeds.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    actor = make_actor(60, 16)  # the paper's actor (examples/rotation/config/network); only the actor is loaded
    load_learner_state(args.checkpoint, actor=actor)
    env = make_env("rotation", gap="hardware-like", seed=args.seed, continuous=True, max_episode_steps=args.steps)
    plant = env.base_env._env.unwrapped.hand
    vel = MEASURED_STATE_LAYOUT["joint_vel"]
    tick_avg, end_of_tick, drops = [], [], 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(args.steps):
            td = env.step(actor(td))
            tick_avg.append(float(td["next", "measured_state"][vel].abs().max()))
            end_of_tick.append(float(np.abs(plant.data.qvel[plant.index.joint_dof]).max()))
            if td["next", "done"].any():
                drops += int(td["next", "terminated"].any())
                td = env.reset()
            else:
                td = step_mdp(td)
    pct = lambda x: {f"p{q}": round(float(np.percentile(x, q)), 2) for q in (50, 95, 99, 100)}  # noqa: E731
    result = dict(checkpoint=str(args.checkpoint), steps=args.steps, seed=args.seed, drops=drops,
                  tick_average_fastest_joint_rad_s=pct(tick_avg), end_of_tick_fastest_joint_rad_s=pct(end_of_tick),
                  share_of_ticks_above_achieved=round(float(np.mean(np.array(tick_avg) > DRIVER["achieved_rad_s"])), 4),
                  share_of_ticks_above_limit=round(float(np.mean(np.array(tick_avg) > DRIVER["velocity_limit_rad_s"])), 4),
                  driver=DRIVER)
    write_json(args.out, result)
    print(json.dumps(result, indent=2))
    t = result["tick_average_fastest_joint_rad_s"]
    print(f"fastest joint per tick p50 {t['p50']} p95 {t['p95']} max {t['p100']} rad/s; above 6 rad/s in "
          f"{100 * result['share_of_ticks_above_achieved']:.1f} % of ticks, above 10 in "
          f"{100 * result['share_of_ticks_above_limit']:.1f} %")


if __name__ == "__main__":
    main()
