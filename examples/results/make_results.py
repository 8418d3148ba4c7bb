"""Generate docs/results.md from the logged runs: our figures side by side with the paper's.

``config/results.yaml`` names the rotation experiments (a run_dir each, with the commands that made
it), the extended evaluation, the PPO baseline, the geometry adaptation and the reorientation runs. For
each, the small result files (evaluations.csv,
summary.json, final.json, extended.json; the PPO's training.csv and final.json; the MPC dataset
summary) are copied to ``docs/results/`` so that the doc can be regenerated from the repository alone
(``--from-docs``); then the curves are redrawn and the markdown written. Nothing in the doc is typed by
hand: every number is computed here from those files.

    python examples/results/make_results.py                 # from the run dirs in config/results.yaml
    python examples/results/make_results.py --from-docs     # from docs/results/ as committed
    python examples/results/make_results.py --run-dir runs/demo --docs-dir /tmp/docs   # one run dir
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
from pathlib import Path

import yaml

from drop_report import report as drop_report
from plots import plot_consecutive, plot_ppo, plot_runs
from result_tables import (adaptation_lines, consecutive_lines, dataset_lines, experiment_lines, extended_lines,
                           hypothesis_lines, read_json,
                           read_rows,
                           reorientation_lines, run_figures, safety_figures, shield_lines, targets_lines)

HERE = Path(__file__).parent
ROOT = HERE.parents[1]

RUN_FILES = ("evaluations.csv", "summary.json", "final.json", "extended.json", "consecutive*.json", "transfer.json",
             "realtime.json", "plants.csv", "drops.csv", "eval_drops.csv",
             "*.drops.csv")  # *.drops.csv: the consecutive tests' drops; eval_drops.csv: the periodic evaluations'
PPO_FILES = ("training.csv", "final.json")
# What a results.yaml section may hold: a misspelt or misplaced key (a target note indented under hypotheses:)
# would otherwise be dropped without a word.
TARGET_KEYS = ("first_5of5", "drops", "speed_ratio", "consecutive", "consecutive_5", "shield", "cylinder",
               "reorientation", "ordering")
SECTION_KEYS = dict(
    top=("experiments", "window_targets", "extended", "ppo", "adaptation", "reorientation", "target_notes", "hypotheses"),
    experiment=("run_dir", "runs", "title", "note", "commands"),
    hypotheses=("run_dir", "title", "note", "runs", "command"),
)


def check_config(cfg: dict) -> None:
    """Refuse unknown keys in ``results.yaml`` before any file is copied, naming what is allowed."""
    def unknown(where: str, keys, allowed) -> None:
        bad = sorted(set(keys) - set(allowed))
        if bad:
            raise SystemExit(f"results config: unknown key(s) {bad} in {where}; allowed: {list(allowed)}")

    unknown("the top level", cfg, SECTION_KEYS["top"])
    for name, exp in cfg.get("experiments", {}).items():
        unknown(f"experiments.{name}", exp, SECTION_KEYS["experiment"])
    unknown("hypotheses", cfg.get("hypotheses") or {}, SECTION_KEYS["hypotheses"])
    notes = cfg.get("target_notes") or {}
    experiments = set(cfg.get("experiments", {}))
    unknown("target_notes", [k for k in notes if ":" not in k], TARGET_KEYS)
    # The window targets' rows take a note per experiment: first_5of5:<experiment>, drops:<experiment>.
    unknown("target_notes (<target>:<experiment>)", [k.split(":", 1)[0] for k in notes if ":" in k],
            ("first_5of5", "drops"))
    unknown("target_notes (<target>:<experiment>)", [k.split(":", 1)[1].split("/")[0] for k in notes if ":" in k],
            sorted(experiments))
    unknown("window_targets (<experiment>[/<ablation>])", [k.split("/")[0] for k in cfg.get("window_targets") or {}],
            sorted(experiments))


def copy_files(src: Path, dest: Path, patterns) -> bool:
    found = sorted({p.name for pattern in patterns for p in src.glob(pattern) if p.is_file()})
    if found:
        dest.mkdir(parents=True, exist_ok=True)
        for name in found:
            shutil.copy2(src / name, dest / name)
    return bool(found)


def copy_runs(run_dir: str, target: Path, only: list[str] | None = None, beside: bool = False) -> None:
    """Copy the result files of every ``online/*_seed*`` run (of the runs named in ``only``, if given) and the
    MPC dataset summary into ``target``.

    ``beside=False``: ``target`` is this run_dir's alone, so all of it is replaced and the dataset summary sits
    at its top. ``beside=True``: the runs join another run_dir's in ``target`` (another setting, named apart), so
    only their own folders are replaced and each keeps its own dataset summary as ``<run>/mpc_summary.json``.
    """
    run_dir = ROOT / run_dir  # an absolute run_dir stays as it is
    if not run_dir.exists():
        print(f"skipping {run_dir}: not here (the committed copy in {target} is kept)")
        return
    if not beside:
        shutil.rmtree(target, ignore_errors=True)
    dataset = run_dir / "mpc_data" / "summary.json"
    for run in sorted(run_dir.glob("online/*_seed*")):
        if only is not None and run.name not in only:
            continue
        if (run / "evaluations.csv").exists():
            shutil.rmtree(target / run.name, ignore_errors=True)
            copy_files(run, target / run.name, RUN_FILES)
            if beside and dataset.exists():
                shutil.copy2(dataset, target / run.name / "mpc_summary.json")
    if not beside:
        copy_files(run_dir / "mpc_data", target, ["summary.json"])


def collect(cfg: dict, docs: Path) -> None:
    """Copy the small result files of every experiment in ``cfg`` into docs/results/."""
    for name, exp in cfg["experiments"].items():
        copy_runs(exp["run_dir"], docs / "runs" / name, only=exp.get("runs"))  # runs: some of a shared run_dir
    for section in ("adaptation", "reorientation"):
        if cfg.get(section):
            copy_runs(cfg[section]["run_dir"], docs / section)
            for more in cfg[section].get("also", []):  # runs of another setting, named apart (run_adaptation --tag)
                copy_runs(more["run_dir"], docs / section, beside=True)
    if cfg.get("hypotheses") and (ROOT / cfg["hypotheses"]["run_dir"]).exists():
        target = docs / "drop_hypotheses"
        shutil.rmtree(target, ignore_errors=True)
        for name in cfg["hypotheses"]["runs"]:
            copy_files(ROOT / cfg["hypotheses"]["run_dir"] / "online" / name, target / name, RUN_FILES)
    if cfg.get("ppo") and (ROOT / cfg["ppo"]["run_dir"]).exists():
        copy_files(ROOT / cfg["ppo"]["run_dir"], docs / "ppo", PPO_FILES)


def plot_experiment(runs: list[Path], out: Path) -> None:
    staging = out.parent / ".plot"  # plots.read_runs expects <dir>/online/<run>/evaluations.csv
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "online").mkdir(parents=True)
    for run in runs:  # a run named without a seed (a hypothesis run) is one seed of its own curve
        os.symlink(run.absolute(), staging / "online" / (run.name if "_seed" in run.name else f"{run.name}_seed0"))
    plot_runs(staging, out)
    shutil.rmtree(staging)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(HERE / "config" / "results.yaml"))
    parser.add_argument("--run-dir", default=None, help="report only this run dir (one experiment), not the config's")
    parser.add_argument("--from-docs", action="store_true", help="use docs/results/ as it is")
    parser.add_argument("--docs-dir", default=str(ROOT / "docs"), help="where results.md and results/ go")
    args = parser.parse_args()
    cfg = yaml.safe_load(Path(args.config).read_text())
    check_config(cfg)
    docs = Path(args.docs_dir) / "results"
    if args.run_dir:
        cfg = dict(experiments={"runs": dict(run_dir=str(Path(args.run_dir).absolute()), title=f"Runs in {args.run_dir}",
                                             commands=[])})
    experiments, ppo_cfg, ext_cfg = cfg["experiments"], cfg.get("ppo"), cfg.get("extended")
    if not args.from_docs:
        collect(cfg, docs)

    lines = ["# Results: in-hand rotation, adaptation and reorientation on the hardware-like plant", "",
             "Generated by `examples/results/make_results.py` from the files in `docs/results/`; do not edit by hand.",
             f"Machine: {platform.machine()}, {os.cpu_count()} CPU cores, no GPU. Online minutes = online env steps / 10 Hz. "
             "Paper figures are the paper's published ones (rotation, adaptation, reorientation).", ""]
    header_end, dataset_done, found = len(lines), False, 0
    commands, all_figures = [], {}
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
        all_figures[name] = {run.name: run_figures(run) for run in runs}
        lines += experiment_lines(exp, all_figures[name])
        lines += [f"![curves {name}](results/curves_{name}.png)", ""]
        drop_logs = [run for run in runs if (run / "drops.csv").exists()]
        for run in drop_logs:  # where the training drops came from (drop_report.py)
            (run / "drops.md").write_text(drop_report([run]) + "\n")
        if drop_logs:
            lines += ["Where the training drops came from: " + ", ".join(
                f"[{run.name}](results/runs/{name}/{run.name}/drops.md)" for run in drop_logs) + ".", ""]
        commands += exp.get("commands", [])
    if not found:
        raise SystemExit(f"no runs with evaluations.csv under {docs / 'runs'}")

    ppo = read_json(docs / "ppo" / "final.json") if ppo_cfg else None
    if ppo and (docs / "ppo" / "training.csv").exists():
        plot_ppo(read_rows(docs / "ppo" / "training.csv"), docs / "ppo_training.png")
        commands.append(ppo_cfg["command"])
    ext, consecutive, long_commands, other_seeds = None, {}, [], {}
    if ext_cfg:
        run = docs / "runs" / ext_cfg["experiment"] / ext_cfg["run"]
        ext = read_json(run / ext_cfg["file"])
        others = ext_cfg.get("other_seeds") or {}
        other_seeds = {name: r for name in others.get("runs", [])  # a run of this experiment, or <experiment>/<run>
                       if (r := read_json((docs / "runs" / name if "/" in name else run.parent / name) / ext_cfg["file"]))}
        for test in ext_cfg.get("consecutive", []):  # one long test per learner (another run if the test names one)
            test_run = docs / "runs" / test.get("experiment", ext_cfg["experiment"]) / test.get("run", ext_cfg["run"])
            result = (read_json(test_run / test["file"]) or {}).get(test.get("key", "consecutive"))
            if result:
                consecutive[test["label"]] = result
                if test.get("command") and test["command"] not in long_commands:
                    long_commands.append(test["command"])
    if ext:
        bench = read_json(ROOT / "benchmarks" / "results" / "mpc.json")  # the MPC's plan time on an idle machine
        lines += extended_lines(ext, ppo, f"{ext_cfg['experiment']}/{ext_cfg['run']}", bench, other_seeds)
        commands.append(ext_cfg["command"])
        if other_seeds:
            commands.append(others["command"])
    if consecutive:
        plot_consecutive(consecutive, docs / "consecutive.png")
        lines += consecutive_lines(consecutive)
        benches = ROOT / "benchmarks" / "results"
        lines += shield_lines({label: c for label, c in consecutive.items() if "shield" in c},
                              read_json(benches / "shield.json"),
                              {p.stem.removeprefix("shield_"): read_json(p) for p in sorted(benches.glob("shield_*.json"))})
        commands += long_commands
    if ext_cfg:  # the project's targets, up front
        # The experiments whose full-method runs (or <experiment>/<ablation>: other runs) the window targets use.
        windows = {name: (label, all_figures[name.split("/")[0]])
                   for name, label in (cfg.get("window_targets") or {ext_cfg["experiment"]: ""}).items()
                   if name.split("/")[0] in all_figures}
        lines[header_end:header_end] = targets_lines(windows, ext, other_seeds,
                                                     consecutive, cfg.get("target_notes"),
                                                     safety=safety_figures(docs, cfg))
    if cfg.get("hypotheses") and (docs / "drop_hypotheses").exists():
        hyp = cfg["hypotheses"]
        runs = [docs / "drop_hypotheses" / name for name in hyp["runs"]]
        runs = [run for run in runs if (run / "evaluations.csv").exists()]
        if runs:
            plot_experiment(runs, docs / "curves_drop_hypotheses.png")
            lines += hypothesis_lines(hyp, runs) + ["![curves drop hypotheses](results/curves_drop_hypotheses.png)", ""]
            for run in runs:
                if (run / "drops.csv").exists():
                    (run / "drops.md").write_text(drop_report([run]) + "\n")
            commands.append(hyp["command"])
    for section, make_lines in (("adaptation", adaptation_lines), ("reorientation", reorientation_lines)):
        runs = sorted(p for p in (docs / section).glob("*_seed*") if (p / "evaluations.csv").exists())
        if cfg.get(section) and runs:
            plot_experiment(runs, docs / f"curves_{section}.png")
            lines += make_lines(docs / section, runs) + [f"![curves {section}](results/curves_{section}.png)", ""]
            commands += [cfg[section]["command"], *(more["command"] for more in cfg[section].get("also", []))]
    lines += ["## Regenerate", "", "```bash", *commands,
              "python examples/results/make_results.py          # or --from-docs, from the committed files", "```", ""]
    (docs.parent / "results.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
