"""Adapt a trained rotation policy to new object geometries with online MPC guidance only.

For each object in ``config/adaptation.yaml``:

1. **transfer**: the source policy (trained on the 45 mm hexagonal prism) runs on the new object,
   episodes until 20 succeed (at most 40): ``online/adapt_<obj>_seed<k>/transfer.json``;
2. **adapt**: ``train_online.py`` on the new object, starting from the source learner
   (``init_checkpoint``), with guidance only: the MPC plans on a twin with the new geometry; replay and
   pretraining are off, so no offline data is used (``evaluations.csv`` logs success, speed and drops);
3. **after**: the adapted policy, 20 rotations and 100 consecutive rotations: ``final.json``.

The transfer evaluation is skipped and training resumes when their outputs exist; the final
evaluation runs again on every call (so it always describes the last checkpoint).

    python examples/adaptation/run_adaptation.py
    python examples/adaptation/run_adaptation.py --objects hex35 --source runs/rotation/online/full_seed0/checkpoint
    python examples/adaptation/run_adaptation.py --run-dir runs/adaptation_low_noise --tag low_noise \
        --source runs/safety/online/full_seed0/checkpoint train:exploration=low_noise
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import yaml

from torchrl_mpc.persistence import atomic_torch_save, load_learner_file
from torchrl_mpc.envs import OBJECTS

HERE = Path(__file__).parent
ROTATION = HERE.parent / "rotation"


def stage(script: str, *args: str) -> None:
    print(f"\n=== {script} {' '.join(args)}", flush=True)
    subprocess.run([sys.executable, str(ROTATION / script), *args], check=True, cwd=ROTATION)


def main() -> None:
    cfg = yaml.safe_load((HERE / "config" / "adaptation.yaml").read_text())
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", default=cfg["run_dir"])
    parser.add_argument("--source", default=cfg["source"], help="checkpoint of the trained hex45 learner")
    parser.add_argument("--objects", default=",".join(cfg["objects"]), help="comma-separated, e.g. hex35,cylinder55")
    parser.add_argument("--seed", type=int, default=cfg["seed"])
    parser.add_argument("--tag", default="", help="names the runs adapt_<obj>_<tag>_seed<k> (e.g. the setting they change)")
    parser.add_argument("overrides", nargs="*", help="extra overrides: train:key=value or evaluate:key=value")
    args = parser.parse_args()
    args.objects = args.objects.split(",")
    if args.tag and not args.tag.replace("_", "").isalnum():
        raise SystemExit(f"--tag {args.tag!r} is not allowed: letters, digits and underscores only (it names a folder)")
    unknown = sorted(set(args.objects) - set(OBJECTS))
    if unknown:
        raise SystemExit(f"unknown objects {unknown}; valid objects: {sorted(OBJECTS)}")
    source = Path(args.source).absolute()
    if not source.exists():
        raise SystemExit(f"no source checkpoint at {source}: train the full method first "
                         "(examples/rotation/run_all.py or experiments/grid_utd2/grid_utd2.sh full:0)")
    run_dir = Path(args.run_dir).absolute()
    extra = {key: [o.split(":", 1)[1] for o in args.overrides if o.startswith(f"{key}:")] for key in ("train", "evaluate")}
    for obj in args.objects:
        name = f"adapt_{obj}{'_' + args.tag if args.tag else ''}_seed{args.seed}"
        out = run_dir / "online" / name
        common = [f"run_dir={run_dir}", f"seed={args.seed}", f"env.obj={obj}", f"run_name={name}"]
        evaluate = [*common, *cfg["evaluate"], *extra["evaluate"]]
        if not (out / "transfer.json").exists():
            # The source checkpoint, evaluated on the new object, before any adaptation.
            out.mkdir(parents=True, exist_ok=True)
            atomic_torch_save(load_learner_file(source), out / "source.pt")  # a checkpoint/ store or a .pt file
            stage("evaluate.py", *evaluate, "evaluate.checkpoint=source.pt", "evaluate.output=transfer.json")
        stage("train_online.py", *common, f"init_checkpoint={source}", *cfg["train"], *extra["train"])
        stage("evaluate.py", *evaluate, *cfg["after"], "evaluate.output=final.json")
        before = json.loads((out / "transfer.json").read_text())["policy"]
        after = json.loads((out / "final.json").read_text())
        summary = json.loads((out / "summary.json").read_text())
        print(json.dumps(dict(
            obj=obj, transfer=f"{before['successes']}/{before['trials']} at {before['rotation_speed_deg_s']:.1f} deg/s",
            adaptation_drops=summary["drops"], adaptation_minutes=summary["online_minutes"],
            after=(f"{after['policy']['successes']}/{after['policy']['trials']} at "
                   f"{after['policy']['rotation_speed_deg_s']:.1f} deg/s"),
            consecutive=f"{after['consecutive']['rotations']} rotations, {after['consecutive']['drops']} drops",
        ), indent=2))


if __name__ == "__main__":
    main()
