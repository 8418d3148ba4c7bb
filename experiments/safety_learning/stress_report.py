"""Issue 29's shield targets from an evaluation alone and behind the shield: drops, speed and the ratio of drops.

Reads the JSON that ``evaluate.py`` wrote (the consecutive-rotation test and the time-to-fall test, each alone and
behind the shield, on the same plant seed) and writes ``<out>.json`` (the figures compared) and ``<out>.md``. Drops
are compared per rotation (the tests can end at their step cap with different rotation counts) and per simulated
hour. The off-calibration target (``stress_plant.sh``'s ``stress.json``) is at least 5x fewer behind the shield;
with ``--long-test`` (``long_test.sh``'s ``long_test.json``) the report checks the 1000-rotation targets instead:
behind the shield no drop, the policy alone at most 5, each at 55 deg/s or faster over the test.

    python experiments/safety_learning/stress_report.py /work/runs/stress/demo/online/full_seed0/stress.json \
        --out experiments/safety_learning/results/stress_main_job_seed0

The last line printed: ``drops_alone: A drops_shielded: S ratio_per_rotation: R``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

TARGET_RATIO = 5.0
# The 1000-rotation targets: (most drops, least speed over the test in deg/s), alone and behind the shield.
LONG_TEST_TARGETS = dict(alone=(5, 55.0), shielded=(0, 55.0))


def rates(test: dict) -> dict:
    hours = test["steps"] / 36000  # 10 Hz control steps
    return dict(rotations=test["rotations"], target_rotations=test["target_rotations"], drops=test["drops"],
                steps=test["steps"], simulated_h=round(hours, 3), speed_deg_s=round(test["speed_deg_s"], 1),
                drops_per_rotation=test["drops"] / max(test["rotations"], 1),
                drops_per_h=test["drops"] / hours if hours else 0.0,
                drops_by_controller=test.get("drops_by_controller"))


def _time_to_fall(test: dict) -> dict:
    keys = ("time_to_fall_mean_s", "time_to_fall_median_s", "survival_rate", "drops", "episodes", "episode_s",
            "rotations", "speed_deg_s", "drops_by_controller")
    return {k: test[k] for k in keys if k in test}


def ratio(alone: float, shielded: float) -> float | None:
    """How many times fewer drops behind the shield (None: no drop on either side; inf: none behind it)."""
    if shielded == 0:
        return None if alone == 0 else float("inf")
    return alone / shielded


def compare(result: dict) -> dict:
    """The figures compared, from ``evaluate.py``'s JSON.

    Examples:
        >>> test = dict(rotations=100, target_rotations=100, drops=10, steps=7200, speed_deg_s=50.0)
        >>> out = compare(dict(consecutive=test, consecutive_shield=dict(test, drops=1, intervention_rate=0.02,
        ...                                                               mpc_share=0.05, shield={"lookahead": 10})))
        >>> out["consecutive"]["ratio_per_rotation"], out["consecutive"]["meets_target"]
        (10.0, True)
    """
    out = {}
    for name in ("consecutive", "time_to_fall"):
        alone, shielded = result.get(name), result.get(f"{name}_shield")
        if not (alone and shielded):
            continue
        pick = rates if name == "consecutive" else _time_to_fall
        a, s = pick(alone), pick(shielded)
        row = dict(alone=a, shielded=s, intervention_rate=shielded.get("intervention_rate"),
                   mpc_share=shielded.get("mpc_share"), shield=shielded.get("shield"))
        if name == "consecutive":
            row["ratio_per_rotation"] = ratio(a["drops_per_rotation"], s["drops_per_rotation"])
            row["ratio_per_hour"] = ratio(a["drops_per_h"], s["drops_per_h"])
            r = row["ratio_per_rotation"]
            row["meets_target"] = r is not None and r >= TARGET_RATIO
        out[name] = row
    if "consecutive" in out:
        c = out["consecutive"]
        c["long_test_targets"] = {
            side: dict(most_drops=drops, least_speed_deg_s=speed, rotations_ok=c[side]["rotations"] >= 1000,
                       met=c[side]["rotations"] >= 1000 and c[side]["drops"] <= drops and c[side]["speed_deg_s"] >= speed)
            for side, (drops, speed) in LONG_TEST_TARGETS.items()}
    if "consecutive" not in out:
        raise SystemExit("the file holds no consecutive test behind the shield: run evaluate.py with shield.enabled=true "
                         "and evaluate.consecutive_rotations > 0 (stress_plant.sh does)")
    return out


def markdown(source: Path, out: dict, long_test: bool = False) -> str:
    c = out["consecutive"]
    fmt = lambda r: "-" if r is None else ("no drop behind it" if r == float("inf") else f"{r:.1f}x")  # noqa: E731
    if long_test:
        what = ("a learner of `collapse_ablation.sh` on its own plant, `long_test.sh`; the shield with its training "
                "run's settings). Targets: at least 1000 rotations with no drop behind the shield and at most "
                f"{LONG_TEST_TARGETS['alone'][0]} alone, each at {LONG_TEST_TARGETS['alone'][1]:g} deg/s or faster.")
    else:
        what = ("the main job's learned policy on the `stress` plant; shield at its default settings). Target: at "
                f"least {TARGET_RATIO:g}x fewer drops behind the shield.")
    lines = [f"Generated by `experiments/safety_learning/stress_report.py` from `{source.name}` ({what}", "",
             "| test | rotations (of target) | drops | simulated h | speed over the test (deg/s) | drops by "
             "policy / MPC / hold |", "|---|---|---|---|---|---|"]
    for label, r in (("alone", c["alone"]), ("behind the shield", c["shielded"])):
        by = r.get("drops_by_controller") or {}
        lines.append(f"| {label} | {r['rotations']} of {r['target_rotations']} | {r['drops']} | {r['simulated_h']:g} | "
                     f"{r['speed_deg_s']:g} | {by.get('policy', '-')} / {by.get('mpc', '-')} / {by.get('hold', '-')} |")
    lines += ["", f"Fewer drops behind the shield: {fmt(c['ratio_per_rotation'])} per rotation, "
              f"{fmt(c['ratio_per_hour'])} per simulated hour; the shield intervened on "
              f"{100 * (c['intervention_rate'] or 0):.1f} % of its checks and its fallback ran "
              f"{100 * (c['mpc_share'] or 0):.1f} % of the steps."
              + ("" if long_test else f" Target met: {'yes' if c['meets_target'] else 'no'}.")]
    if long_test:
        t = c["long_test_targets"]
        lines += ["", f"1000-rotation targets met: alone {'yes' if t['alone']['met'] else 'no'}, behind the shield "
                  f"{'yes' if t['shielded']['met'] else 'no'}."]
    if "time_to_fall" in out:
        t = out["time_to_fall"]
        a, s = t["alone"], t["shielded"]
        lines += ["", f"Time to fall over {a['episodes']} episodes of {a['episode_s']:g} s: alone "
                  f"{a['time_to_fall_mean_s']:.1f} s on average, {a['drops']} drops, {a['speed_deg_s']:.1f} deg/s; "
                  f"behind the shield {s['time_to_fall_mean_s']:.1f} s, {s['drops']} drops, {s['speed_deg_s']:.1f} deg/s."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("result", type=Path, help="evaluate.py's JSON (stress_plant.sh: <run>/stress.json)")
    parser.add_argument("--out", type=Path, required=True, help="writes <out>.json and <out>.md")
    parser.add_argument("--long-test", action="store_true",
                        help="a long_test.sh evaluation: report the 1000-rotation targets, not the stress plant's")
    args = parser.parse_args()
    if not args.result.exists():
        raise SystemExit(f"{args.result} does not exist: run experiments/safety_learning/stress_plant.sh (or "
                         "long_test.sh) first")
    result = json.loads(args.result.read_text())
    out = compare(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(dict(source=str(args.result), **out), indent=2) + "\n")
    args.out.with_suffix(".md").write_text(markdown(args.result, out, long_test=args.long_test))
    c = out["consecutive"]
    print(f"drops_alone: {c['alone']['drops']} drops_shielded: {c['shielded']['drops']} "
          f"ratio_per_rotation: {c['ratio_per_rotation']}")


if __name__ == "__main__":
    main()
