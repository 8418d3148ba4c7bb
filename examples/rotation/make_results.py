"""Generate docs/results.md from the logged runs: our figures side by side with the paper's.

``config/results.yaml`` names the experiments (a run_dir each, with the commands that made it), the
extended evaluation and the PPO baseline. For each, the small result files (evaluations.csv,
summary.json, final.json, extended.json; the PPO's training.csv and final.json; the MPC dataset
summary) are copied to ``docs/results/`` so that the doc can be regenerated from the repository alone
(``--from-docs``); then the curves are redrawn and the markdown written. Nothing in the doc is typed by
hand: every number is computed here from those files.

    python examples/rotation/make_results.py                 # from the run dirs in config/results.yaml
    python examples/rotation/make_results.py --from-docs     # from docs/results/ as committed
    python examples/rotation/make_results.py --run-dir runs/demo --docs-dir /tmp/docs   # one run dir
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import shutil
from pathlib import Path

import yaml

from plots import plot_consecutive, plot_ppo, plot_runs

HERE = Path(__file__).parent
ROOT = HERE.parents[1]

# The paper's figures (issue 6): first 5/5 evaluation (online minutes) and drops; speeds over 20 rotations.
PAPER = {
    "full": dict(first_5of5_min=7.4, drops=3.0),
    "no_pretrain": dict(first_5of5_min=15.5, drops=17.3),
    "guidance_only": dict(first_5of5_min=18.0, drops=35.0),
    "no_guidance": dict(first_5of5_min=25.8, drops=18.0),
    "replay_only": dict(first_5of5_min=None, drops=98.0),
    "rl_only": dict(first_5of5_min=None, drops=181.0),
}
PAPER_ORDER = list(PAPER)  # fastest to slowest in the paper
PAPER_EXTENDED = dict(policy=dict(speed=55.3, trials="20/20"), mpc=dict(speed=9.9, trials="20/20"),
                      ppo=dict(speed=31.5, trials="20/28"), consecutive=dict(rotations=1000, drops=0, speed=55.2))
RUN_FILES = ("evaluations.csv", "summary.json", "final.json", "extended.json")
PPO_FILES = ("training.csv", "final.json")


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def run_figures(run: Path) -> dict:
    rows = read_rows(run / "evaluations.csv")
    first = next((r for r in rows if r["success_rate"] >= 1.0), None)
    return dict(
        online_minutes=rows[-1]["online_minutes"],
        first_5of5_min=None if first is None else first["online_minutes"],
        drops_at_first_5of5=None if first is None else first["drops"],
        drops_total=rows[-1]["drops"],
        last_success_rate=rows[-1]["success_rate"],
        last_speed=rows[-1]["rotation_speed_deg_s"],
        wall_s=rows[-1]["wall_s"],
        final=read_json(run / "final.json") or {},
    )


def fmt(x, digits=1):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def copy_files(src: Path, dest: Path, names) -> bool:
    found = [n for n in names if (src / n).exists()]
    if found:
        dest.mkdir(parents=True, exist_ok=True)
        for name in found:
            shutil.copy2(src / name, dest / name)
    return bool(found)


def collect(experiments: dict, ppo: dict | None, docs: Path) -> None:
    """Copy the small result files of every run into docs/results/ (stale copies are replaced)."""
    for name, exp in experiments.items():
        run_dir = Path(exp["run_dir"])
        if not run_dir.is_absolute():
            run_dir = ROOT / run_dir
        target = docs / "runs" / name
        shutil.rmtree(target, ignore_errors=True)
        for run in sorted(run_dir.glob("online/*_seed*")):
            if (run / "evaluations.csv").exists():
                copy_files(run, target / run.name, RUN_FILES)
        copy_files(run_dir / "mpc_data", target, ["summary.json"])
    if ppo:
        copy_files(ROOT / ppo["run_dir"], docs / "ppo", PPO_FILES)


def plot_experiment(runs: list[Path], out: Path) -> None:
    staging = out.parent / ".plot"  # plots.read_runs expects <dir>/online/<run>/evaluations.csv
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "online").mkdir(parents=True)
    for run in runs:
        os.symlink(run.absolute(), staging / "online" / run.name)
    plot_runs(staging, out)
    shutil.rmtree(staging)


def dataset_lines(d: dict) -> list[str]:
    return ["## MPC dataset", "",
            f"{d['trajectories']} trajectories kept of {d['attempts']} attempts, {d['drops']} drops, "
            f"{d['transitions']} transitions, {d['online_minutes']:.2f} simulated minutes of MPC interaction "
            f"(paper: 20 episodes, about 12 min), mean speed {d['speed_deg_s']:.1f} deg/s, plan time p50/p95 "
            f"{d['plan_ms_p50']:.0f}/{d['plan_ms_p95']:.0f} ms.", ""]


def ablation_lines(figures: dict[str, dict]) -> list[str]:
    """Mean over seeds per ablation, the paper beside it, and the ordering by time to the first 5/5."""
    by_ablation: dict[str, list[dict]] = {}
    for run_name, f in figures.items():
        by_ablation.setdefault(run_name.rsplit("_seed", 1)[0], []).append(f)
    lines = ["| ablation | seeds | online minutes | first 5/5 (min), mean of seeds reaching it | reached | paper | "
             "drops until then (mean) | drops in the window (mean, per seed) | paper drops |",
             "|---|---|---|---|---|---|---|---|---|"]

    def mean(xs):
        xs = [x for x in xs if x is not None]
        return sum(xs) / len(xs) if xs else None

    order = []
    for ablation in [a for a in PAPER_ORDER if a in by_ablation] + sorted(set(by_ablation) - set(PAPER)):
        fs = by_ablation[ablation]
        first = [f["first_5of5_min"] for f in fs]
        reached = sum(x is not None for x in first)
        paper = PAPER.get(ablation, {})
        per_seed = ", ".join(f"{f['drops_total']:.0f}" for f in fs)
        lines.append(
            f"| {ablation} | {len(fs)} | {min(f['online_minutes'] for f in fs):.1f} | {fmt(mean(first))} | "
            f"{reached}/{len(fs)} | {fmt(paper.get('first_5of5_min'))} | {fmt(mean([f['drops_at_first_5of5'] for f in fs]))} | "
            f"{fmt(mean([f['drops_total'] for f in fs]))} ({per_seed}) | {fmt(paper.get('drops'))} |")
        # Rank: reached 5/5 first (by mean time), then the rest by drops in the window.
        key = (0, mean(first)) if reached == len(fs) else (1, mean([f["drops_total"] for f in fs]))
        order.append((key, ablation))
    ours = [a for _, a in sorted(order)]
    paper_order = [a for a in PAPER_ORDER if a in by_ablation]
    lines += ["", f"Ordering (all seeds at 5/5 first, by mean time; then by mean drops): ours {' < '.join(ours)}; "
                  f"paper {' < '.join(paper_order)}; {'same' if ours == paper_order else 'different'}.", ""]
    return lines


def extended_lines(ext: dict, ppo: dict | None, run_label: str) -> list[str]:
    lines = ["## Extended evaluation (learned policy after 20 online minutes)", "",
             f"Policy: the snapshot of `{run_label}` at 20 online minutes ({ext.get('checkpoint', '?')}). Episodes run until "
             "20 succeed (at most 40 trials), deterministic actions, plants seeded apart from training.", "",
             "| controller | where | successes / trials | speed (deg/s) | drops | paper |", "|---|---|---|---|---|---|"]

    def row(label, where, r, paper):
        lines.append(f"| {label} | {where} | {r['successes']}/{r['trials']} | {r['rotation_speed_deg_s']:.1f} | "
                     f"{r['eval_drops']} | {paper['trials']} at {paper['speed']} deg/s |")

    row("learned policy (SAC + MPC scaffolding)", "plant", ext["policy"], PAPER_EXTENDED["policy"])
    if "mpc" in ext:
        row("MPC (direct)", "plant", ext["mpc"], PAPER_EXTENDED["mpc"])
    if ppo:
        t = ppo["training"]
        row(f"PPO sim-to-real ({t['frames'] / 1e6:.2f}M sim steps)", "simulation", ppo["sim"], PAPER_EXTENDED["ppo"])
        row(f"PPO sim-to-real ({t['frames'] / 1e6:.2f}M sim steps)", "plant", ppo["plant"], PAPER_EXTENDED["ppo"])
    if "mpc" in ext and ext["mpc"]["rotation_speed_deg_s"] > 0:
        ratio = ext["policy"]["rotation_speed_deg_s"] / ext["mpc"]["rotation_speed_deg_s"]
        lines += ["", f"Speed ratio policy / MPC: {ratio:.2f}x (paper {55.3 / 9.9:.1f}x; target >= 5x). Decision time: "
                      f"policy {ext['policy_decision_ms']:.2f} ms, MPC {fmt(ext.get('mpc_decision_ms'))} ms."]
    if ppo:
        s = ppo["settings"]
        lines += ["", f"PPO budget: {ppo['training']['frames']:,} simulator steps ({s['num_envs']} envs x {s['rollout_steps']} "
                      f"steps per update, {ppo['training']['wall_s'] / 60:.0f} min of wall time) against the paper's 15M with "
                      "192 envs; settings otherwise the paper's SB3 table (config/ppo.yaml in examples/ppo_baseline). "
                      "Training curve: ![ppo](results/ppo_training.png)"]
    c = ext.get("consecutive")
    if c:
        p = PAPER_EXTENDED["consecutive"]
        lines += ["", "## Consecutive rotations", "",
                  "| rotations | drops (each a reset) | mean speed (deg/s) | simulated time (min) | wall (min) | paper |",
                  "|---|---|---|---|---|---|",
                  f"| {c['rotations']} of {c['target_rotations']} | {c['drops']} | {c['speed_deg_s']:.1f} | "
                  f"{c['steps'] / 600:.1f} | {c['wall_s'] / 60:.1f} | {p['rotations']} with {p['drops']} drops at {p['speed']} deg/s |",
                  "", "![consecutive](results/consecutive.png)"]
    return lines + [""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(HERE / "config" / "results.yaml"))
    parser.add_argument("--run-dir", default=None, help="report only this run dir (one experiment), not the config's")
    parser.add_argument("--from-docs", action="store_true", help="use docs/results/ as it is")
    parser.add_argument("--docs-dir", default=str(ROOT / "docs"), help="where results.md and results/ go")
    args = parser.parse_args()
    cfg = yaml.safe_load(Path(args.config).read_text())
    docs = Path(args.docs_dir) / "results"
    if args.run_dir:
        cfg = dict(experiments={"runs": dict(run_dir=str(Path(args.run_dir).absolute()), title=f"Runs in {args.run_dir}",
                                             commands=[])})
    experiments, ppo_cfg, ext_cfg = cfg["experiments"], cfg.get("ppo"), cfg.get("extended")
    if not args.from_docs:
        collect(experiments, ppo_cfg, docs)

    lines = ["# Results: in-hand rotation on the hardware-like plant", "",
             "Generated by `examples/rotation/make_results.py` from the files in `docs/results/`; do not edit by hand.",
             f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, no GPU. Online minutes = online env steps / 10 Hz. "
             "Paper figures from issue 6.", ""]
    dataset_done, found = False, 0
    commands = []
    for name, exp in experiments.items():
        root = docs / "runs" / name
        runs = sorted(p for p in root.glob("*_seed*") if (p / "evaluations.csv").exists())
        if not runs:
            continue
        found += 1
        dataset = read_json(root / "summary.json")
        if dataset and not dataset_done:
            lines += dataset_lines(dataset)
            dataset_done = True
        plot_experiment(runs, docs / f"curves_{name}.png")
        figures = {run.name: run_figures(run) for run in runs}
        lines += [f"## {exp['title']}", "", *( [exp["note"], ""] if exp.get("note") else []),
                  "| run | online minutes | first 5/5 eval (min) | paper | drops until then | total drops | paper drops | "
                  "last eval success | last eval speed (deg/s) | wall (h) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for run_name, f in figures.items():
            paper = PAPER.get(run_name.rsplit("_seed", 1)[0], {})
            lines.append(
                f"| {run_name} | {f['online_minutes']:.1f} | {fmt(f['first_5of5_min'])} | {fmt(paper.get('first_5of5_min'))} | "
                f"{fmt(f['drops_at_first_5of5'], 0)} | {f['drops_total']:.0f} | {fmt(paper.get('drops'))} | "
                f"{f['last_success_rate']:.2f} | {f['last_speed']:.1f} | {f['wall_s'] / 3600:.2f} |")
        lines += ["", "Paper windows are 45 online minutes; a run still in progress shows the minutes it has reached.", ""]
        if len({r.rsplit('_seed', 1)[0] for r in figures}) > 1:
            lines += ablation_lines(figures)
        finals = {n: f["final"] for n, f in figures.items() if f["final"].get("policy")}
        if finals:
            lines += ["Final evaluation of the last checkpoint (fresh plant episodes):", "",
                      "| run | policy success | policy speed (deg/s) | MPC success | MPC speed (deg/s) | paper: policy / MPC speed |",
                      "|---|---|---|---|---|---|"]
            for n, fin in finals.items():
                p, m = fin["policy"], fin.get("mpc") or {}
                lines.append(f"| {n} | {p['success_rate']:.2f} | {p['rotation_speed_deg_s']:.1f} | "
                             f"{fmt(m.get('success_rate'), 2)} | {fmt(m.get('rotation_speed_deg_s'))} | "
                             f"{PAPER_EXTENDED['policy']['speed']} / {PAPER_EXTENDED['mpc']['speed']} |")
            lines.append("")
        lines += [f"![curves {name}](results/curves_{name}.png)", ""]
        commands += exp.get("commands", [])
    if not found:
        raise SystemExit(f"no runs with evaluations.csv under {docs / 'runs'}")

    ppo = read_json(docs / "ppo" / "final.json")
    if ppo and (docs / "ppo" / "training.csv").exists():
        plot_ppo(read_rows(docs / "ppo" / "training.csv"), docs / "ppo_training.png")
        commands.append(ppo_cfg["command"])
    ext = None
    if ext_cfg:
        ext = read_json(docs / "runs" / ext_cfg["experiment"] / ext_cfg["run"] / ext_cfg["file"])
    if ext:
        if ext.get("consecutive"):
            plot_consecutive(ext["consecutive"], docs / "consecutive.png")
        lines += extended_lines(ext, ppo, f"{ext_cfg['experiment']}/{ext_cfg['run']}")
        commands.append(ext_cfg["command"])
    lines += ["## Regenerate", "", "```bash", *commands,
              "python examples/rotation/make_results.py          # or --from-docs, from the committed files", "```", ""]
    (docs.parent / "results.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
