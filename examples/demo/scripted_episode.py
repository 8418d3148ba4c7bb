"""One episode of a scripted finger gait on the hardware-like plant: prints metrics, writes a video.

The gait is an open-loop travelling wave over the three fingers' flexion joints around the home
posture (no feedback, no twin): a sanity check of the world and the rendering, and a floor that the
MPC and the learned policy must beat.

    MUJOCO_GL=egl python examples/demo/scripted_episode.py [--seconds 30] [--out outputs/demo/episode.mp4]
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from torchrl_mpc.envs import RotationEnv
from torchrl_mpc.envs.scene import HOME_QPOS
from torchrl_mpc.envs.video import record_episode


def finger_wave(step: int, period: int = 16, proximal: float = 0.35, distal: float = 0.4) -> np.ndarray:
    """Joint targets of the travelling wave at control step ``step`` (thumb held at home)."""
    q = HOME_QPOS.copy()
    for finger in range(3):
        phase = 2 * math.pi * step / period + finger * math.pi / 3
        q[4 * finger + 1] += proximal * math.sin(phase)
        q[4 * finger + 2] -= distal * math.cos(phase)
        q[4 * finger + 3] -= distal * math.cos(phase)
    return q


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="episode length (s of robot time)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gap", default="hardware-like", help="reality-gap preset of the plant")
    parser.add_argument("--out", default="outputs/demo/episode.mp4")
    args = parser.parse_args()
    if args.seconds <= 0:
        parser.error("--seconds must be > 0")

    env = RotationEnv(gap=args.gap, render_mode="rgb_array", continuous=True,
                      max_episode_steps=int(round(args.seconds * 10)))
    step = {"k": 0}

    def policy(obs, info):
        step["k"] += 1
        return env.targets_to_action(finger_wave(step["k"]))

    start = time.perf_counter()
    metrics = record_episode(env, policy, args.out, seed=args.seed)
    metrics["wall_s"] = time.perf_counter() - start
    total_deg = 360.0 * metrics.get("rotations", 0) + metrics["psi_deg"]  # psi restarts after each rotation
    metrics["rotation_speed_deg_s"] = total_deg / (metrics["steps"] / 10)
    metrics["drops"] = env.drops
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    main()
