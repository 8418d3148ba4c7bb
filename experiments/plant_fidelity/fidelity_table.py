"""Write docs/fidelity.md: each observable the paper publishes, the paper's figure and each plant's, from result files.

Every cell is computed from a committed result file (the calibration's ``results/``, ``experiments/report/``'s run
files, ``benchmarks/results/``, the paper-settings runs' ``results/``); a cell whose run does not exist yet says so.
Nothing is typed by hand except the paper's published figures (``shared/notes/paper-settings.md``, "Observables").

    .venv/bin/python experiments/plant_fidelity/fidelity_table.py           # write docs/fidelity.md
    .venv/bin/python experiments/plant_fidelity/fidelity_table.py --check   # exit 1 if the committed doc is stale

Columns: the paper's hardware; ``hardware-like`` (the plant every earlier result used) with the example MPC;
``hardware-v2`` (the calibrated plant: public hand figures) with the example MPC; and ``hardware-v2`` with the
MPC paced to the paper's (``mpc.w_overspeed`` chosen on calibration seeds, see calibration/README.md).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import yaml

from torchrl_mpc.envs.hardware import CONTROL_DT

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
CAL = HERE / "calibration" / "results"
PAPER_RUNS = HERE / "paper_settings" / "results"
REPORT = ROOT / "experiments" / "report"
DOC = ROOT / "docs" / "fidelity.md"
sys.path.insert(0, str(ROOT / "examples" / "results"))
from result_tables import read_rows, run_figures  # noqa: E402  (the report's reading of a run's curve)

PACED_W = 1.0  # the pace weight chosen on the calibration seeds (calibration/README.md, "Pacing the MPC")

# The paper's hardware figures (shared/notes/paper-settings.md, "Observables the paper publishes").
PAPER = dict(
    mpc="20/20 attempts, about 12 min of interaction for 20; 9.9 deg/s, 0 drops (extended evaluation)",
    reach_mean="140 deg on average, 0/10 full rotations (sampling or mean action: not stated)",
    reach_sampled="(the same trials)",
    noise="trains with it (std 0.3 head, target entropy -16): 1, 3 and 6 training drops over 45 min (3 seeds)",
    first="7.4 min",
    speed20="55.3 deg/s (saturates after about 15 min)",
    speed45="saturated after about 15 min (55.3 deg/s at 20)",
    long="0 drops in 1000 at 55.2 deg/s",
    ppo="100/100 in simulation; on hardware 31.5 deg/s, 20 of 28",
)
NOT_RUN = "not run yet"
# The ablations' published first 5/5 and training drops: the report's data file (read, never retyped).
FIGURES = yaml.safe_load((ROOT / "examples" / "results" / "config" / "paper_figures.yaml").read_text())["ablations"]
PAPER["ablations"] = "; ".join(f"{name} {FIGURES[name]['first_5of5_min']} min, {FIGURES[name]['drops']:g} drops"
                               for name in ("full", "no_pretrain", "no_guidance")) + " (means of 3 seeds)"


def load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def sensitivity(path: Path, variant: str) -> str | None:
    entry = (load(path) or {}).get(variant)
    if not entry or not entry["episodes"]:
        return None
    eps = entry["episodes"]
    speeds = [e["speed_deg_s"] for e in eps if e["success"]]
    mean = f"{sum(speeds) / len(speeds):.1f} deg/s" if speeds else "no full turn"
    return (f"{sum(e['success'] for e in eps)}/{len(eps)} at {mean}, {sum(e['dropped'] for e in eps)} drops "
            "(calibration seeds)")


def collection(path: Path) -> str | None:
    s = load(path)
    if s is None:
        return None
    return (f"collection {s['trajectories']}/{s['attempts']}, {s['drops']} drops, {s['speed_deg_s']:.1f} deg/s, "
            f"{s['online_minutes']:.1f} min for {s['trajectories']}")


def mpc_cell(*parts: str | None) -> str:
    return "; ".join(p for p in parts if p) or NOT_RUN


def reach(name: str, row: int) -> str:
    s = load(CAL / f"pretrained_reach_{name}.json")
    if s is None:
        return NOT_RUN
    r = s["rows"][row]
    return f"{r['mean_reach_deg']} deg, {r['full_rotations']}/{r['episodes']} full, {r['drops']} drops"


def run_cells(run: Path) -> dict:
    """One run's cells: first 5/5 after minute 0, training drops and online minutes (the report's ``run_figures``),
    the speed at 20 and 45 minutes, and the 1000-rotation test (its final.json, or the report's
    consecutive_45min.json)."""
    figures = run_figures(run)
    rows = read_rows(run / "evaluations.csv")
    first = figures["first_5of5_min"]
    test = (load(run / "final.json") or load(run / "consecutive_45min.json") or {}).get("consecutive")
    return dict(first="-" if first is None else f"{first:.1f}", drops=int(figures["drops_total"]),
                minutes=figures["online_minutes"],
                **{f"speed{at}": next((f"{r['rotation_speed_deg_s']:.1f}" for r in rows if r["online_minutes"] == at), "-")
                   for at in (20, 45)},
                long=None if not test else long_test(test))


def long_test(test: dict) -> str:
    """The 1000-rotation test's cell; a test that ended short of its target says after how long and how it went."""
    cell = f"{test['drops']} drops in {test['rotations']} at {test['speed_deg_s']:.1f} deg/s"
    target = test.get("target_rotations", 1000)
    if test["rotations"] < target:
        hours = test["steps"] * CONTROL_DT / 3600
        stall_s = test.get("stall_steps", 600) * CONTROL_DT  # the test's default before it was recorded
        cell += (f" (ended after {test['steps']:,} steps, {hours:.1f} simulated h, short of {target}; "
                 f"{test['stalls']} stalls of {stall_s:g} s without a rotation)")
    return cell


def online(runs: list[Path]) -> dict[str, str]:
    """:func:`run_cells` over the runs that exist, each cell a list over them with how many and how long."""
    cells = [run_cells(r) for r in runs if (r / "evaluations.csv").exists()]
    if not cells:
        return dict(first=NOT_RUN, drops=NOT_RUN, speed20=NOT_RUN, speed45=NOT_RUN, long=NOT_RUN)
    minutes = [c["minutes"] for c in cells]
    label = f"({len(cells)} seed{'s' if len(cells) > 1 else ''}, {min(minutes):.0f}-{max(minutes):.0f} online min)"
    joined = lambda key: ", ".join(str(c[key]) for c in cells)  # noqa: E731
    long = [c["long"] for c in cells if c["long"]]
    return dict(first=f"{joined('first')} min {label}", drops=f"{joined('drops')} {label}",
                speed20=f"{joined('speed20')} deg/s {label}", speed45=f"{joined('speed45')} deg/s {label}",
                long="; ".join(long) + f" ({len(long)} of the runs)" if long else NOT_RUN)


def ablations(root: Path, names=("full", "no_pretrain", "no_guidance")) -> str:
    """First 5/5 after minute 0 and training drops of each ablation's seed-0 run (the paper's ordering test)."""
    cells = []
    for name in names:
        run = root / f"{name}_seed0"
        if not (run / "evaluations.csv").exists():
            cells.append(f"{name} {NOT_RUN}")
            continue
        c = run_cells(run)
        # a run stopped early is reported as far as it got: its drops are over its own minutes, not the window's
        cells.append(f"{name} {c['first']} min, {c['drops']} drops in {c['minutes']:.0f} online min")
    return "; ".join(cells) + " (seed 0)"


def ppo_cell(path: Path) -> str:
    s = load(path)
    if s is None:
        return NOT_RUN
    sim, plant = s["sim"], s["plant"]
    return (f"{sim['successes']}/{sim['trials']} in simulation; on the plant {plant['rotation_speed_deg_s']:.1f} deg/s, "
            f"{plant['successes']}/{plant['trials']}")


def paced_reach(row: int) -> str:
    """The calibration's BC policy, then the one the paper-settings runs start from (their own 20 trajectories):
    two collections on the same plant, so the spread between them is the collection's, not the plant's."""
    return (f"calibration: {reach('hardware-v2-paced_pretrained_on_hardware-v2', row)}; the paper-settings runs' own: "
            f"{reach('paper-settings-collection_pretrained_on_hardware-v2', row)}")


def table() -> str:
    bench = load(ROOT / "benchmarks" / "results" / "mpc.json")
    bench_cell = (f"benchmarks/mpc.py {bench['successes']}/{bench['attempts']}, {bench['drops']} drops, "
                  f"{bench['speed_deg_s']:.1f} deg/s" if bench and bench["gap"] == "hardware-like" else None)
    w = f"{PACED_W:g}"
    like = online([REPORT / "runs" / "grid_utd2" / f"full_seed{s}" for s in range(3)])
    v2 = online(sorted(PAPER_RUNS.glob("full_seed*")))
    cells = [
        ("MPC success and speed", PAPER["mpc"],
         mpc_cell(sensitivity(CAL / "mpc_sensitivity.json", "hardware-like"), bench_cell),
         mpc_cell(sensitivity(CAL / "mpc_sensitivity.json", "hardware-v2"), collection(CAL / "collect_hardware-v2.json")),
         mpc_cell(sensitivity(CAL / f"overspeed_{w}.json", "hardware-v2"),
                  collection(CAL / "collect_hardware-v2-paced.json"))),
        ("pretrained policy, mean action, 10 policy-only episodes (plant seed 100)", PAPER["reach_mean"],
         reach("shipped_on_hardware-like", 0), reach("shipped_on_hardware-v2", 0) + " (learner pretrained on "
         "hardware-like data)", paced_reach(0)),
        ("pretrained policy, sampled at std 0.3 (the paper's exploration noise: a check, not a fit target)",
         PAPER["reach_sampled"], reach("shipped_on_hardware-like", 1), reach("shipped_on_hardware-v2", 1),
         paced_reach(1)),
        ("full method, training drops with the paper's exploration (the test: never fitted)", PAPER["noise"],
         like["drops"] + ", UTD 2", "-", v2["drops"]),
        ("full method, first 5/5 after minute 0", PAPER["first"], like["first"] + ", UTD 2", "-", v2["first"]),
        ("full method, speed at 20 online minutes", PAPER["speed20"], like["speed20"] + ", UTD 2", "-", v2["speed20"]),
        ("full method, speed at 45 online minutes", PAPER["speed45"], like["speed45"] + ", UTD 2", "-", v2["speed45"]),
        ("1000 rotations in a row, the policy alone", PAPER["long"], like["long"], "-", v2["long"]),
        ("ablations: first 5/5 after minute 0, training drops", PAPER["ablations"],
         ablations(REPORT / "runs" / "grid_utd2") + ", UTD 2", "-", ablations(PAPER_RUNS)),
        ("sim-to-real PPO (our budget: see docs/results.md)", PAPER["ppo"], ppo_cell(REPORT / "ppo" / "final.json"),
         NOT_RUN, NOT_RUN),
    ]
    lines = [
        "# Plant fidelity: the paper's published observables on each plant",
        "",
        "Generated by `experiments/plant_fidelity/fidelity_table.py` from committed result files; do not edit by hand. "
        "The paper's figures are its hardware's (published); every other cell names its runs. Calibration seeds "
        "(70000 + 1000 k) served the choices; the pretrained-policy rows use plant seed 100 and the online rows seeds "
        "0-2, which no choice saw. Drops are never a fit target. How the plants differ and why: "
        "[experiments/plant_fidelity/calibration](../experiments/plant_fidelity/calibration/README.md).",
        "",
        f"| observable | paper (hardware) | `hardware-like`, example MPC | `hardware-v2`, example MPC | "
        f"`hardware-v2`, MPC paced (`mpc.w_overspeed={w}`) |",
        "|---|---|---|---|---|",
    ]
    lines += [f"| {' | '.join(c)} |" for c in cells]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/fidelity.md is not what this gives")
    args = parser.parse_args()
    text = table()
    if args.check:
        if not DOC.exists() or DOC.read_text() != text:
            sys.exit(f"{DOC.relative_to(ROOT)} is stale: run experiments/plant_fidelity/fidelity_table.py")
        print(f"{DOC.relative_to(ROOT)} is what the committed result files give")
        return
    DOC.write_text(text)
    print(f"wrote {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
