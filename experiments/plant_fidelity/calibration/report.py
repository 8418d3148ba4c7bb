"""Write the calibration's tables into README.md (between its ``<!-- tables:begin -->`` / ``<!-- tables:end -->`` lines).

Reads only the result files the other scripts wrote (``results/*.md``, ``results/*.json``) and the MPC collection's
``summary.json`` when one is given, so the README's tables are never typed by hand:

    .venv/bin/python experiments/plant_fidelity/calibration/report.py [--collection RUN_DIR/mpc_data/summary.json ...]

A collection summary is copied to ``results/collect_<gap>.json`` (its config included), so the README can be rebuilt
without the run directory.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
BEGIN, END = "<!-- tables:begin -->", "<!-- tables:end -->"


def section(title: str, path: Path, note: str = "") -> list[str]:
    if not path.exists():
        return [f"### {title}", "", f"(not run yet: `{path.relative_to(HERE)}` is missing)", ""]
    return [f"### {title}", "", *([note, ""] if note else []), path.read_text().rstrip(), "",
            f"(`{path.relative_to(HERE)}`)", ""]


def collection_table() -> list[str]:
    files = sorted(RESULTS.glob("collect_*.json"))
    if not files:
        return ["### MPC data collection (`collect_mpc_data.py`)", "", "(not run yet)", ""]
    lines = ["### MPC data collection (`collect_mpc_data.py`, seed 0, 20 trajectories wanted)", "",
             "| plant | kept / attempts | drops | speed of kept turns (deg/s, mean) | kept turns x 360 deg / all simulated "
             "time (deg/s) | simulated minutes | wall minutes (this run) |",
             "|---|---|---|---|---|---|---|"]
    for f in files:
        s = json.loads(f.read_text())
        w = s["config"]["mpc"].get("w_overspeed", 0)
        plant = f"`{s['config']['env']['gap']}`" + (f", MPC paced (w_overspeed {w:g})" if w else "")
        lines.append(f"| {plant} | {s['trajectories']}/{s['attempts']} | {s['drops']} | "
                     f"{s['speed_deg_s']:.1f} | {s['trajectories'] * 360 / (s['online_minutes'] * 60):.1f} | "
                     f"{s['online_minutes']:.1f} | {s['wall_s_this_run'] / 60:.0f} |")
    return lines + ["", "(`results/collect_*.json`)", ""]


# The paper's hardware figures (shared/notes/paper-settings.md, "Observables"): the targets, not results.
PAPER = dict(mpc="20/20 trajectories, 9.9 deg/s", reach="140 deg, 0/10 full rotations (sampling or mean: not stated)")


def fidelity_table() -> list[str]:
    """The observables measured so far, per plant, from the result files (a cell is '-' until its run exists)."""
    sens = json.loads((RESULTS / "mpc_sensitivity.json").read_text()) if (RESULTS / "mpc_sensitivity.json").exists() else {}

    def mpc(gap: str) -> str:
        cells = []
        if gap in sens and sens[gap]["episodes"]:
            import mpc_sensitivity
            from variants import variants

            r = mpc_sensitivity.summarise({v.name: v for v in variants()}[gap], sens[gap]["episodes"])
            cells.append(f"{r['successes']}/{r['episodes']} at {r['speed_deg_s']} deg/s mean, {r['aggregate_deg_s']} "
                         "all rotation / all time (calibration seeds)")
        f = RESULTS / f"collect_{gap}.json"
        if f.exists():
            c = json.loads(f.read_text())
            cells.append(f"collection {c['trajectories']}/{c['attempts']}, {c['drops']} drops, {c['speed_deg_s']:.1f} deg/s, "
                         f"{c['online_minutes']:.1f} simulated min for {c['trajectories']} turns")
        bench = RESULTS.parents[3] / "benchmarks" / "results" / "mpc.json"  # benchmarks/mpc.py (20 attempts, seed 0)
        if bench.exists() and json.loads(bench.read_text())["gap"] == gap:
            b = json.loads(bench.read_text())
            cells.append(f"benchmarks/mpc.py {b['successes']}/{b['attempts']}, {b['drops']} drops, "
                         f"{b['speed_deg_s']:.1f} deg/s")
        return "; ".join(cells) or "-"

    def reach(name: str) -> str:
        f = RESULTS / f"pretrained_reach_{name}.json"
        if not f.exists():
            return "-"
        rows = json.loads(f.read_text())["rows"]
        return "; ".join(f"{r['policy']}: {r['mean_reach_deg']} deg, {r['full_rotations']}/{r['episodes']}, "
                         f"{r['drops']} drops" for r in rows)

    return ["### Fidelity so far (the observables measured here)", "",
            "| observable | paper (hardware) | `nominal` (plant = twin) | `hardware-like` | `hardware-v2` |",
            "|---|---|---|---|---|",
            f"| MPC success and speed | {PAPER['mpc']} | {mpc('nominal')} | {mpc('hardware-like')} | {mpc('hardware-v2')} |",
            f"| pretrained policy, 10 policy-only episodes (plant seed 100) | {PAPER['reach']} | - | "
            f"shipped learner: {reach('shipped_on_hardware-like')} | shipped learner (pretrained on hardware-like data): "
            f"{reach('shipped_on_hardware-v2')}; learner pretrained on hardware-v2 data: "
            f"{reach('hardware-v2_pretrained_on_hardware-v2')} |", ""]


def pace_table() -> list[str]:
    """The example MPC on hardware-v2 by pace weight (``mpc_sensitivity.py --set w_overspeed=W``; W = 0 is the sweep's row)."""
    runs = [(0.0, RESULTS / "mpc_sensitivity.json")] + sorted(
        (float(f.stem.removeprefix("overspeed_")), f) for f in RESULTS.glob("overspeed_*.json"))
    lines = ["### Pacing the MPC: `mpc.w_overspeed` on `hardware-v2` (calibration seeds 70000 + 1000 k)", "",
             "| w_overspeed | attempts | full turns | drops | timeouts | speed of full turns (deg/s, mean [min, max]) |",
             "|---|---|---|---|---|---|"]
    for w, f in runs:
        if not f.exists() or "hardware-v2" not in (store := json.loads(f.read_text())):
            continue
        eps = store["hardware-v2"]["episodes"]
        speeds = [e["speed_deg_s"] for e in eps if e["success"]]
        speed = f"{sum(speeds) / len(speeds):.1f} [{min(speeds):.1f}, {max(speeds):.1f}]" if speeds else "-"
        lines.append(f"| {w:g} | {len(eps)} | {sum(e['success'] for e in eps)} | {sum(e['dropped'] for e in eps)} | "
                     f"{sum(not e['success'] and not e['dropped'] for e in eps)} | {speed} |")
    return lines + ["", "(`results/overspeed_*.json`; w = 0: `results/mpc_sensitivity.json`)", ""]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--collection", type=Path, nargs="*", default=[], help="collect_mpc_data.py summary.json files")
    args = parser.parse_args()
    # The MPC tables are rebuilt from their JSON with the current summary (a sweep still running may have written
    # its tables with an older one).
    import mpc_sensitivity
    from variants import variants

    names = [v.name for v in variants()]
    for stem in ("mpc_sensitivity", "mpc_twin_shared", "slow_gait_mpc_0.15Hz"):
        path = RESULTS / f"{stem}.json"
        if path.exists():
            store = json.loads(path.read_text())
            table = {v.name: v for v in variants()}
            for name, entry in store.items():
                entry["summary"] = mpc_sensitivity.summarise(table[name], entry["episodes"])
            mpc_sensitivity.write_tables(store, [n for n in names if n in store], path)
    for path in args.collection:
        summary = json.loads(path.read_text())
        paced = "-paced" if summary["config"]["mpc"].get("w_overspeed", 0) else ""  # the MPC paced by w_overspeed
        (RESULTS / f"collect_{summary['config']['env']['gap']}{paced}.json").write_text(json.dumps(summary, indent=1) + "\n")
    blocks = [
        *fidelity_table(),
        *section("The example MPC, one plant factor at a time (`mpc_sensitivity.py`)", RESULTS / "mpc_sensitivity.md",
                 "Calibration seeds 70000 + 1000 k, the same gap draws in every row; the example MPC "
                 "(`config/mpc/cem_gait.yaml`) on the nominal twin unless the row says the twin shares the change."),
        *section("The example MPC on `hardware-v2` with a twin sharing its hand model "
                 "(`mpc_sensitivity.py --variants hardware-v2-twin --out results/mpc_twin_shared.json`; "
                 "the nominal-twin row is in the sweep above)",
                 RESULTS / "mpc_twin_shared.md"),
        *pace_table(),
        *collection_table(),
        *section("Our MPC with its prior gait slowed to 0.15 Hz (`slow_gait_mpc.py`: an MPC change, not a plant one)",
                 RESULTS / "slow_gait_mpc_0.15Hz.md"),
        *section("The MPC's prior gait alone, open loop, by frequency (`gait_speed.py`)", RESULTS / "gait_speed.md"),
        *section("The prior gait alone on `hardware-v2`, by frequency (`gait_speed.py --variants hardware-v2`)",
                 RESULTS / "gait_speed_hardware_v2.md"),
        *section("The prior gait alone (0.52 Hz) on every plant variant (`gait_speed.py --variants all`)",
                 RESULTS / "gait_speed_variants.md"),
    ]
    for f in sorted(RESULTS.glob("pretrained_reach_*.md")):
        blocks += section(f"Pretrained policy reach: {f.stem.removeprefix('pretrained_reach_')} (`pretrained_reach.py`)", f)
    readme = HERE / "README.md"
    text = readme.read_text()
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(head + BEGIN + "\n" + "\n".join(blocks) + END + tail)


if __name__ == "__main__":
    main()
