"""Our MPC with a slower prior gait: does it reach the paper's 9.9 deg/s, and on which plant does it still succeed?

``gait_speed.py`` shows the example MPC's speed is its prior gait's (about 65 deg per gait cycle at 0.52 Hz). This
runs the same MPC (``config/mpc/cem_gait.yaml``) with only its gait prior moved: the default gait's frequency set to
FREQ Hz and the search box's lower frequency bound lowered to it (the box is 0.25-1.5 Hz in the examples). It is an
MPC experiment, not a plant one: the library's MPC is untouched (the primitives are swapped on the built policy).

    nice -n 10 .venv/bin/python experiments/plant_fidelity/calibration/slow_gait_mpc.py --freq 0.15 \\
        --variants hardware-v2 nominal [--episodes 3]

Resumable, calibration seeds 70000 + 1000 k as ``mpc_sensitivity.py`` (whose ``episode`` and tables it reuses).
Writes ``results/slow_gait_mpc_<FREQ>Hz.{json,csv,md}``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

import mpc_sensitivity
from torchrl_mpc.modules import CEM
from torchrl_mpc.modules.primitives import GAIT_NAMES, GaitPrimitives
from variants import variants

HERE = Path(__file__).resolve().parent
FREQ = GAIT_NAMES.index("freq_hz")


class SlowGait(GaitPrimitives):
    """The example primitives with the default gait's frequency (and the box's lower bound) at ``freq_hz``."""

    def __init__(self, *, freq_hz: float, **kwargs):
        super().__init__(**kwargs)
        self.freq_hz = freq_hz
        self.low[FREQ] = min(self.low[FREQ], freq_hz)

    def default_mean(self) -> np.ndarray:
        mean = super().default_mean()
        mean[FREQ] = self.freq_hz
        return mean


def make_slow_mpc(freq_hz: float):
    """``make_allegro_mpc`` as the sensitivity sweep calls it, then the primitives, CEM box and prior swapped."""
    build = mpc_sensitivity.make_allegro_mpc

    def make(twin, **settings):
        mpc = build(twin, **settings)
        old = mpc.primitives
        slow = SlowGait(freq_hz=freq_hz, horizon=old.horizon, num_knots=old.num_knots,
                        residual_scale=settings["residual_scale"], control_dt=old.control_dt)
        cem = mpc.cem
        mpc.primitives = slow
        mpc.cem = CEM(slow.low, slow.high, num_samples=cem.num_samples, num_elites=cem.num_elites,
                      iterations=cem.iterations, alpha=cem.alpha, std_init=settings["std_init"],
                      std_min=settings["std_min"], seed=settings["seed"])
        mpc._prior, mpc._span = slow.default_mean(), slow.high - slow.low  # what MPCPolicy derived from the old ones
        return mpc

    return make


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--freq", type=float, default=0.15)
    parser.add_argument("--variants", nargs="+", default=["hardware-v2", "nominal", "hardware-like"])
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    table = {v.name: v for v in variants()}
    if set(args.variants) - set(table) or args.episodes < 1 or not 0.05 <= args.freq <= 1.5:
        parser.error(f"need variants among {sorted(table)}, --episodes >= 1 and --freq in [0.05, 1.5]")
    torch.set_num_threads(1)
    mpc_sensitivity.make_allegro_mpc = make_slow_mpc(args.freq)  # episode() builds its MPC through this name
    settings = mpc_sensitivity.mpc_settings()
    out = HERE / "results" / f"slow_gait_mpc_{args.freq}Hz.json"
    store = json.loads(out.read_text()) if out.exists() else {}
    out.parent.mkdir(parents=True, exist_ok=True)
    for name in args.variants:
        variant = table[name]
        entry = store.setdefault(name, dict(definition=variant.describe(), freq_hz=args.freq, episodes=[]))
        if entry["definition"] != variant.describe():
            raise SystemExit(f"variant {name!r} changed since its episodes were run: delete its entry in {out}")
        for k in range(len(entry["episodes"]), args.episodes):
            entry["episodes"].append(mpc_sensitivity.episode(variant, k, settings))
            entry["summary"] = mpc_sensitivity.summarise(variant, entry["episodes"])
            out.write_text(json.dumps(store, indent=1) + "\n")
            print(name, k, entry["episodes"][-1], flush=True)
        mpc_sensitivity.write_tables(store, [n for n in table if n in store], out)


if __name__ == "__main__":
    main()
