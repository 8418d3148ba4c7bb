"""Fit a hand's joint parameters (gain and damping scale, armature, joint friction) to a recording of it.

Either record an excitation on a plant preset here, or fit a file a lab recorded on its rig with
``torchrl_mpc.envs.HandRecorder`` (``record_excitation(HandRecorder(driver), excitation_targets(40))`` on the rig,
then ``.save(path)``). Prints the fit and the +-20 % sensitivity table and writes them as JSON.

    python examples/identification/identify.py --plant hardware-v2 --out outputs/identification/v2.json
    python examples/identification/identify.py --recording rig.pt --torque-caps v4 --latency-steps 0 1
    # the test's truth (tests/test_identification.py):
    python examples/identification/identify.py --plant hardware-v2 --fix gain_scale=0.8 --fix damping_scale=1.2 \
        --fix size_scale=1 --fix init_y_offset=0 --fix latency=0 --latency-steps 0
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from torchrl_mpc.envs import HandModel, HandRecording, MujocoPlant, get_preset, identify
from torchrl_mpc.envs.identification import IDENTIFIABLE, excitation_targets, record_excitation
from torchrl_mpc.envs.reality_gap import V4_TORQUE_LIMITS


def plant_gap(preset: str, fixes: list[str]):
    """The preset with the ``name=value`` fixes applied (a range collapsed to the value; ``latency=k``: k steps)."""
    gap = get_preset(preset)
    for fix in fixes:
        name, _, value = fix.partition("=")
        if name == "latency":
            gap = dataclasses.replace(gap, latency_probs=tuple(float(i == int(value)) for i in range(int(value) + 1)))
        elif name in {f.name for f in dataclasses.fields(gap)} and isinstance(getattr(gap, name), tuple):
            gap = dataclasses.replace(gap, **{name: (float(value), float(value))})
        else:
            raise SystemExit(f"--fix {fix!r}: need latency=K or NAME=VALUE with NAME a range of RealityGap")
    return gap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--plant", default="hardware-v2", help="record on this plant preset (default hardware-v2)")
    source.add_argument("--recording", type=Path, help="fit this HandRecorder file instead")
    parser.add_argument("--fix", action="append", default=[], help="plant only: NAME=VALUE fixes a gap range")
    parser.add_argument("--seconds", type=float, default=4.0, help="plant only: excitation length (s)")
    parser.add_argument("--seed", type=int, default=0, help="plant only: plant and excitation seed")
    parser.add_argument("--save-recording", type=Path, help="plant only: also save the recording here")
    parser.add_argument("--torque-caps", choices=("mjcf", "v4"), default="mjcf",
                        help="recording only: the rig's torque caps (v4: the Allegro V4 driver's)")
    parser.add_argument("--params", nargs="+", default=list(IDENTIFIABLE), choices=list(IDENTIFIABLE))
    parser.add_argument("--latency-steps", type=int, nargs="+", default=[0, 1],
                        help="latencies to try; the one with the lower error is kept")
    parser.add_argument("--max-evals", type=int, default=120)
    parser.add_argument("--keep-object", action="store_true", help="replay with the object (see identification)")
    parser.add_argument("--out", type=Path, help="write the result JSON here")
    args = parser.parse_args()

    if args.recording is not None:
        recording = HandRecording.load(args.recording)
        known = HandModel(torque_limits=V4_TORQUE_LIMITS if args.torque_caps == "v4" else None)
        source, truth = str(args.recording), None
    else:
        gap = plant_gap(args.plant, args.fix)
        plant = MujocoPlant("hex45", gap=gap, seed=args.seed)
        targets = excitation_targets(int(round(args.seconds / plant.control_dt)), seed=args.seed)
        recording = record_excitation(plant, targets, meta={"plant_preset": args.plant, "fixes": args.fix})
        if args.save_recording:
            recording.save(args.save_recording)
        # What a lab would know of this hand without fitting it: the cone, impratio and torque caps.
        known = dataclasses.replace(gap.model, armature=None, frictionloss=None)
        draw = recording.meta["plant"]["gap_draws"][0]
        joint = plant.index.joint_dof[0]  # every hand joint has the same armature and friction
        truth = dict(gain_scale=draw["gain_scale"], damping_scale=draw["damping_scale"],
                     armature=float(plant.model.dof_armature[joint]),
                     frictionloss=float(plant.model.dof_frictionloss[joint]), latency_steps=draw["latency_steps"])
        source = f"plant {args.plant} {' '.join(args.fix)} seed {args.seed}".strip()

    fits = {lat: identify(recording, params=args.params, hand_model=known, latency_steps=lat, max_evals=args.max_evals,
                          keep_object=args.keep_object) for lat in args.latency_steps}
    latency = min(fits, key=lambda lat: fits[lat].error_fit)
    fit = fits[latency]
    result = dict(source=source, ticks=recording.n_ticks, latency_steps=latency,
                  error_fit_by_latency={str(k): v.error_fit for k, v in fits.items()}, truth=truth, **fit.as_dict())

    print(f"{source}: {recording.n_ticks} ticks, latency {latency} step(s), RMS joint error "
          f"{fit.error_initial:.5f} rad at the start -> {fit.error_fit:.5f} rad at the fit")
    print(f"{'parameter':<14}{'start':>10}{'fit':>10}{'truth':>10}{'err -20%':>11}{'err +20%':>11}{'rise':>10}")
    for name in fit.ranking:
        s = fit.sensitivity[name]
        true = f"{truth[name]:10.4g}" if truth and truth.get(name) is not None else f"{'-':>10}"
        print(f"{name:<14}{fit.initial[name]:10.4g}{fit.fitted[name]:10.4g}{true}{s['error_minus']:11.5f}"
              f"{s['error_plus']:11.5f}{s['rise']:10.5f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
