"""Run every stage of the rotation pipeline: collect MPC data, pretrain, train online, evaluate, report.

Each stage is its own script with its own config (``config/*.yaml``); this runs them in order, in this process
(each script's hydra ``main`` with its composed config: the same run as the script's command line), with
the overrides of a scale (``config/scales.yaml``: ``small`` for a short demo, ``paper`` for the
paper's settings) plus your own, prints the headline metrics and writes ``<run_dir>/report.md``
(headline table, the curves with the MPC's level, a video of the final policy and a strip of its frames). Stages whose outputs
exist are resumed or skipped by the stages themselves (the collection keeps its trajectories, training
its checkpoint).

A scale may start from a shipped pretrained learner (``start_from``: ``pretrained/<name>.pt``, checked
against the sha256 in ``pretrained/<name>.json`` and loaded with ``weights_only``): the small demo does,
since the paper-scale pretraining is slow on a small CPU. ``--from-scratch`` pretrains on the run's own
MPC data instead.

    python examples/rotation/run_all.py --scale small --ablation full --seed 0 --run-dir runs/demo
    python examples/rotation/run_all.py --scale small --from-scratch --run-dir runs/demo_scratch
    python examples/rotation/run_all.py --scale paper --run-dir runs/rotation train:online.total_steps=9000
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
import time
from pathlib import Path

import yaml

HERE = Path(__file__).parent
PRETRAINED = HERE / "pretrained"
if str(HERE.parent / "results") not in sys.path:  # the results tooling (plots.py), imported where it is used
    sys.path.insert(0, str(HERE.parent / "results"))
ABLATIONS = sorted(p.stem for p in (HERE / "config" / "ablation").glob("*.yaml"))
STAGE_KEYS = ("collect", "pretrain", "train", "evaluate")


def load_scales() -> dict:
    return yaml.safe_load((HERE / "config" / "scales.yaml").read_text())


def build_parser(scales: dict) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scale", default="small", choices=sorted(scales))
    parser.add_argument("--ablation", default="full", choices=ABLATIONS)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", default="runs/demo")
    parser.add_argument("--from-scratch", action="store_true",
                        help="pretrain on this run's MPC data instead of starting from the scale's shipped learner")
    parser.add_argument("overrides", nargs="*",
                        help="extra hydra overrides: key=value for every stage, or stage:key=value for one "
                             "stage (collect, pretrain, train, evaluate), e.g. train:online.total_steps=9000")
    return parser


def install_pretrained(name: str, pretrain_dir: Path) -> dict:
    """Put the shipped learner ``pretrained/<name>.pt`` in ``pretrain_dir`` after checking its sha256 and
    loading it with ``weights_only``; pretrain.py then skips (its learner exists)."""
    from torchrl_mpc.persistence import atomic_torch_save, load_learner_file

    meta = json.loads((PRETRAINED / f"{name}.json").read_text())
    path = PRETRAINED / meta["file"]
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if digest != meta["sha256"]:
        raise SystemExit(f"{path} has sha256 {digest}, {PRETRAINED / (name + '.json')} says {meta['sha256']}: the "
                         "shipped learner is damaged or was changed; restore it (git checkout) or use --from-scratch")
    if not (pretrain_dir / "learner.pt").exists():
        atomic_torch_save(load_learner_file(path), pretrain_dir / "learner.pt")
        (pretrain_dir / "summary.json").write_text(json.dumps(dict(shipped=meta["file"], sha256=digest,
                                                                   made_by=meta["made_by"]), indent=2) + "\n")
    return meta


def settings_line(scale: str, overrides: list[str]) -> str:
    """The report's line on the online stage's settings: the scale's, then the run's own overrides, if any.

    Examples:
        >>> settings_line("paper", ["env.gap=hardware-v2"])
        "The `paper` scale's online settings (`config/scales.yaml`): `the paper defaults`; this run's own overrides, \
applied after them: `env.gap=hardware-v2`."
    """
    line = (f"The `{scale}` scale's online settings (`config/scales.yaml`): "
            f"`{' '.join(load_scales()[scale]['train']) or 'the paper defaults'}`")
    return line + (f"; this run's own overrides, applied after them: `{' '.join(overrides)}`." if overrides else ".")


def run_stage(script: str, config_name: str, overrides: list[str]) -> None:
    """One stage in this process: ``<script>``'s hydra ``main`` called with ``config/<config_name>.yaml`` composed
    with ``overrides``, which is what ``python <script> <overrides>`` runs, without another interpreter paying for
    the imports again (a few seconds a stage on a small machine)."""
    import importlib

    from hydra import compose, initialize_config_dir

    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))  # the scripts and their utils.py
    module = importlib.import_module(Path(script).stem)
    with initialize_config_dir(config_dir=str(HERE / "config"), version_base="1.3", job_name=Path(script).stem):
        cfg = compose(config_name=config_name, overrides=overrides)
    module.main(cfg)  # hydra.main hands a given config straight to the task function


def main() -> None:
    scales = load_scales()
    parser = build_parser(scales)
    args = parser.parse_args()
    added = [o for o in args.overrides if o.startswith("+") or o.split(":", 1)[-1].startswith("+")]
    if added:  # hydra would add such a key silently: a typo would leave the setting it meant to change as it was
        parser.error(f"{added} add keys the configs do not have: set existing keys without '+'")
    ablation = yaml.safe_load((HERE / "config" / "ablation" / f"{args.ablation}.yaml").read_text())
    run_dir = str(Path(args.run_dir).absolute())
    start_from = None if args.from_scratch or not ablation["pretrain"] else scales[args.scale].get("start_from")
    if start_from:
        pretrain_dir = Path(run_dir) / "pretrain"
        pretrain_dir.mkdir(parents=True, exist_ok=True)
        install_pretrained(start_from, pretrain_dir)
        print(f"starting from the shipped pretrained learner {PRETRAINED / start_from}.pt (paper-scale BC + "
              "Soft-SARSA; --from-scratch pretrains here instead)")
    common = [f"run_dir={run_dir}", f"seed={args.seed}"]
    stages = []
    if ablation["replay"] or ablation["pretrain"]:
        stages.append(("collect_mpc_data.py", "collect"))
    if ablation["pretrain"] and not start_from:  # a shipped learner needs none (train_online.py checks its settings)
        stages.append(("pretrain.py", "pretrain"))
    stages += [("train_online.py", "train"), ("evaluate.py", "evaluate")]
    start = time.perf_counter()
    for script, key in stages:
        extra = [f"ablation={args.ablation}"] if key in ("train", "evaluate") else []
        mine = [o.split(":", 1)[1] for o in args.overrides if o.startswith(f"{key}:")]
        shared = [o for o in args.overrides if o.split(":", 1)[0] not in STAGE_KEYS]
        print(f"\n=== {script} ({time.perf_counter() - start:.0f} s) ===", flush=True)
        run_stage(script, key, [*common, *extra, *scales[args.scale][key], *shared, *mine])
    run = Path(run_dir) / "online" / f"{args.ablation}_seed{args.seed}"
    summary = json.loads((run / "summary.json").read_text())
    final = json.loads((run / "final.json").read_text())
    mpc, mpc_ms = mpc_reference(Path(run_dir), final)
    # the curves with the MPC's level (the results tooling, in this process, which has paid for its imports once)
    from plots import plot_runs, reference_level

    plot_runs(Path(run_dir), Path(run_dir) / "curves.png", reference=reference_level(mpc) if mpc else None)
    headline = dict(
        ablation=args.ablation,
        seed=args.seed,
        started_from=f"pretrained/{start_from}.pt" if start_from else "this run's pretraining",
        online_minutes=round(summary["online_minutes"], 2),
        training_drops=summary["drops"],
        final_success_rate=final["policy"]["success_rate"],
        final_speed_deg_s=round(final["policy"].get("rotation_speed_deg_s", float("nan")), 1),
        mpc_success_rate=mpc.get("success_rate"),
        mpc_speed_deg_s=round(mpc["rotation_speed_deg_s"], 1) if "rotation_speed_deg_s" in mpc else None,
        policy_decision_ms=round(final["policy_decision_ms"], 2),
        mpc_decision_ms=round(mpc_ms, 1),
        mpc_measured_on=mpc.get("source", "evaluation") if mpc else None,
        wall_s=round(time.perf_counter() - start),
        curves=str(Path(run_dir) / "curves.png"),
        video=final.get("video", {}).get("video"),
        video_strip=final.get("video", {}).get("strip"),
        report=str(write_report(Path(run_dir), run, final, summary, args, start_from, mpc, mpc_ms)),
    )
    print("\n" + json.dumps(headline, indent=2))


def video_lines(run_dir: Path, video: dict) -> list[str]:
    """The report's lines on the final policy's video (``evaluate.py``'s ``final.json["video"]``) and its strip."""
    link = Path(video["video"])
    said = f"{video['sim_time_s']:.0f} s ({video['steps']} steps) of the policy alone"
    shown = "the simulated time, the controller in charge"
    if "rotations" in video:  # the rotation task
        said += (f": {video['rotations']} full rotation{'s' * (video['rotations'] != 1)}, {video['drops']} "
                 f"drop{'s' * (video['drops'] != 1)}, {video['speed_deg_s']:.1f} deg/s over the whole video")
        shown += ", the rotations, the speed over the last seconds"
    else:
        said += f": {video['drops']} drop{'s' * (video['drops'] != 1)}, {'a' if video['success'] else 'no'} success"
    lines = [f"Video of the final policy: [{link.name}]({link.relative_to(run_dir)}) ({said}; every frame shows "
             f"{shown} and the drops so far).", ""]
    if video.get("strip"):
        lines += [f"![evenly spaced frames of {link.name}]({Path(video['strip']).relative_to(run_dir)})", ""]
    return lines


def learning_lines(run: Path) -> list[str]:
    """The report's lines on what online learning added: the evaluation at online minute 0 (the starting learner,
    before any online step) against the last one and the best later one, from the run's ``evaluations.csv``."""
    with open(run / "evaluations.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["success_rate"] not in ("", "nan")]
    if not rows or float(rows[0]["online_minutes"]) != 0.0:
        return []  # no evaluation before online learning (eval at step 0 is the runner's default)

    def level(r) -> str:
        speed = float(r["rotation_speed_deg_s"] or "nan")  # the mean over successful episodes
        return (f"{int(float(r['successes']))}/{int(float(r['trials']))} successes"
                + (f" at {speed:.1f} deg/s" if speed == speed and float(r["successes"]) else ""))

    start, later = rows[0], rows[1:]
    if not later:
        return [f"At online minute 0 (the starting learner, before online learning): {level(start)}.", ""]
    best = max(later, key=lambda r: (float(r["success_rate"]), float(r["rotation_speed_deg_s"] or 0)))
    return [f"Online learning against the starting learner (its evaluation at online minute 0, before any online "
            f"step): {level(start)} at minute 0; {level(later[-1])} at the last evaluation (minute "
            f"{float(later[-1]['online_minutes']):.0f}); best later evaluation {level(best)} (minute "
            f"{float(best['online_minutes']):.0f}). Each evaluation: {int(float(start['trials']))} policy-only "
            "episodes.", ""]


def deployed_lines(run: Path, final: dict) -> list[str]:
    """The report's line on which learner the final evaluation ran: the run's last one, or (``eval.keep_best``,
    ``evaluate.checkpoint=best.pt``) the one of its best periodic evaluation, with that evaluation's figures."""
    if final.get("checkpoint") != "best.pt":
        return []
    best = json.loads((run / "best.json").read_text())
    scores = ", ".join(f"{k} {v:.3g}" for k, v in best["scores"].items())
    when = "the starting learner's" if best["online_step"] == 0 else f"online minute {best['online_minutes']:.3g}'s"
    return [f"The learned policy above is the run's best periodic evaluation's learner ({when}: {scores}; "
            "`eval.keep_best`, ranked by success, then speed), not necessarily its last; the curve below shows every "
            "evaluation.", ""]


def mpc_reference(run_dir: Path, final: dict) -> tuple[dict, float]:
    """The MPC's level beside the policy's, and its decision (or plan) time in ms: ``evaluate.py``'s MPC episodes
    when it ran some (``evaluate.mpc_episodes``), else the run's own MPC collection (``mpc_data/summary.json``: the
    same MPC on the same plant, its attempts until the demonstrations were kept; ``source`` says which), else
    nothing. The small scale uses the collection, which costs the main job no extra MPC episodes."""
    if "mpc" in final:
        return final["mpc"], final.get("mpc_decision_ms", float("nan"))
    path = run_dir / "mpc_data" / "summary.json"
    if not path.exists():
        return {}, float("nan")
    from plots import collection_reference

    summary = json.loads(path.read_text())
    return collection_reference(summary), summary["plan_ms_p50"]


def write_report(run_dir: Path, run: Path, final: dict, summary: dict, args, start_from, mpc: dict,
                 mpc_ms: float) -> Path:
    """``<run_dir>/report.md``: what ran, the headline table, the curves, the video, where to go next."""
    policy = final["policy"]
    mpc_name = ("MPC (CEM on the twin; its collection episodes, median plan time)" if mpc.get("source") == "collection"
                else "MPC (CEM on the twin)")

    def row(name, m, ms):
        speed = m.get("rotation_speed_deg_s")  # the mean over successful episodes: none without a success
        shown = f"{speed:.1f}" if speed is not None and m["successes"] else "-"
        return f"| {name} | {m['successes']}/{m['trials']} | {shown} | {m.get('eval_drops', 0)} | {ms:.1f} |"

    lines = [
        f"# Demo run: {args.ablation}, seed {args.seed} ({args.scale} scale)", "",
        f"Started from {'the shipped learner `pretrained/' + start_from + '.pt`' if start_from else 'its own pretraining'}; "
        f"{summary['online_minutes']:.1f} simulated online minutes of MPC-guided SAC ({summary['drops']} training drops, "
        f"{summary['updates']} critic updates), then the learned policy alone on fresh plant episodes, beside the MPC "
        f"({'its own collection episodes' if mpc.get('source') == 'collection' else 'evaluated on the same plant'}).", "",
        settings_line(args.scale, args.overrides), "",
        "| controller | successes | rotation speed (deg/s) | drops | decision time (ms) |", "|---|---|---|---|---|",
        row("learned policy", policy, final["policy_decision_ms"]),
        *([row(mpc_name, mpc, mpc_ms)] if mpc else []), "",
        *deployed_lines(run, final), *learning_lines(run), "![training curves](curves.png)", "",
    ]
    video = final.get("video")
    if video:
        lines += video_lines(run_dir, video)
    lines += ["## Go further", "",
              "- the paper's settings: `python examples/rotation/run_all.py --scale paper --run-dir runs/rotation`",
              "- the whole pipeline from scratch: add `--from-scratch`",
              "- the ablation grid, adaptation and reorientation: see `examples/rotation/README.md` and `docs/results.md`", ""]
    out = run_dir / "report.md"
    out.write_text("\n".join(lines))
    return out


if __name__ == "__main__":
    main()
