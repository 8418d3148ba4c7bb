"""How fast does the MPC's prior gait turn the prism by itself? The default gait open loop, at several frequencies.

The example MPC searches around a fixed periodic finger gait (``GaitPrimitives``' ``DEFAULT_GAIT``, 0.52 Hz) with a
prior cost (``w_prior``) that keeps plans near it; its rotation cost stops paying beyond ``target_speed_deg_s``
(10 deg/s). If the gait alone, with no planning, already turns the prism at the MPC's speed, the MPC's speed is its
gait's, not the plant's. This plays the default gait's joint targets open loop (phase advanced as the MPC
advances it) on a plant for up to 900 steps, at the default frequency and at lower ones inside the gait's search
box (0.25-1.5 Hz) and one below it, and records the rotation until a full turn, a drop or the timeout. With ``--freqs 0.52`` on
every plant variant of ``variants.py`` it is also a physics-only (no planning, seconds per variant) view of what
each plant property does to the gait the MPC starts from.

    nice -n 10 .venv/bin/python experiments/plant_fidelity/calibration/gait_speed.py [--episodes 3]
    nice -n 10 .venv/bin/python experiments/plant_fidelity/calibration/gait_speed.py --variants all --freqs 0.52 \
        --episodes 5 --out experiments/plant_fidelity/calibration/results/gait_speed_variants.json

Writes ``results/gait_speed.{json,md}``. Calibration seeds 70000 + 1000 k, as ``mpc_sensitivity.py``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from torchrl_mpc.envs import RotationEnv
from torchrl_mpc.modules.primitives import DEFAULT_GAIT, GAIT_NAMES, GaitPrimitives
from variants import SEED_BASE, variants

HERE = Path(__file__).resolve().parent
FREQ = GAIT_NAMES.index("freq_hz")


def open_loop(variant, freq_hz: float, seed: int) -> dict:
    env = RotationEnv(gap=variant.plant, max_episode_steps=900)
    env.reset(seed=seed)
    primitives = GaitPrimitives(horizon=1, num_knots=1)
    theta = primitives.default_mean()
    theta[FREQ] = freq_hz
    phase, steps, info = 0.0, 0, {}
    terminated = truncated = False
    while not (terminated or truncated):
        targets = primitives.targets(theta[None], phase)[0, 0]
        _, _, terminated, truncated, info = env.step(env.targets_to_action(targets))
        phase = primitives.advance_phase(phase, theta)
        steps += 1
    psi_deg = float(np.degrees(info["psi"]))
    success = bool(info["success"])
    return dict(variant=variant.name, freq_hz=freq_hz, seed=seed, success=success, dropped=bool(info["dropped"]), steps=steps,
                psi_deg=round(psi_deg, 1), rate_deg_s=round(psi_deg / (steps / 10), 2),
                speed_deg_s=round(360 / (steps / 10), 2) if success else None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--variants", nargs="+", default=["nominal", "hardware-like"],
                        help="plant variants of variants.py, or 'all'")
    parser.add_argument("--freqs", type=float, nargs="+", default=[float(DEFAULT_GAIT[FREQ]), 0.35, 0.25, 0.15],
                        help="gait frequencies (Hz); 0.15 lies below the MPC's search box, to show what 9.9 deg/s needs")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "gait_speed.json")
    args = parser.parse_args()
    table = {v.name: v for v in variants()}
    names = list(table) if args.variants == ["all"] else args.variants
    if set(names) - set(table) or args.episodes < 1:
        parser.error(f"need --episodes >= 1 and variants among {sorted(table)} or 'all'; got {args.variants}")
    rows = []
    for name in names:
        for freq in args.freqs:
            eps = [open_loop(table[name], freq, SEED_BASE + 1000 * k) for k in range(args.episodes)]
            speeds = [e["speed_deg_s"] for e in eps if e["success"]]
            rows.append(dict(variant=name, factor=table[name].factor, freq_hz=freq, episodes=len(eps),
                             successes=sum(e["success"] for e in eps),
                             drops=sum(e["dropped"] for e in eps),
                             speed_deg_s=round(float(np.mean(speeds)), 1) if speeds else None,
                             rate_deg_s=round(float(np.mean([e["rate_deg_s"] for e in eps])), 1), per_episode=eps))
            print({k: v for k, v in rows[-1].items() if k != "per_episode"}, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(default_gait=dict(zip(GAIT_NAMES, DEFAULT_GAIT.tolist())), rows=rows),
                                   indent=1) + "\n")
    lines = ["| plant variant | factor | gait frequency (Hz) | full turns | drops | speed of full turns (deg/s) | "
             "mean rate incl. failures (deg/s) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| `{r['variant']}` | {r['factor']} | {r['freq_hz']} | {r['successes']}/{r['episodes']} | {r['drops']} | "
                     f"{'-' if r['speed_deg_s'] is None else r['speed_deg_s']} | {r['rate_deg_s']} |")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
