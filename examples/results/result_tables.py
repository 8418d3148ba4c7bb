"""The markdown tables of docs/results.md, each from logged result files, with the paper's figures beside ours."""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

# The paper's figures, from a data file (config/paper_figures.yaml), never typed into code.
_FIGURES = yaml.safe_load((Path(__file__).parent / "config" / "paper_figures.yaml").read_text())
PAPER = _FIGURES["ablations"]
PAPER_ORDER = list(PAPER)  # fastest to slowest in the paper
WINDOW_MIN = float(_FIGURES["window_min"])  # the paper's online window (minutes)
PAPER_EXTENDED = _FIGURES["extended"]


def read_rows(path: Path) -> list[dict]:
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def run_figures(run: Path) -> dict:
    rows = read_rows(run / "evaluations.csv")
    # The first 5/5 of online learning: minute 0 is the pretrained learner's evaluation, before any online step.
    first = next((r for r in rows if r["online_minutes"] > 0 and r["success_rate"] >= 1.0), None)
    return dict(
        online_minutes=rows[-1]["online_minutes"],
        first_5of5_min=None if first is None else first["online_minutes"],
        drops_at_first_5of5=None if first is None else first["drops"],
        drops_total=rows[-1]["drops"],
        last_success_rate=rows[-1]["success_rate"],
        last_speed=rows[-1]["rotation_speed_deg_s"],
        wall_s=rows[-1]["wall_s"],
        final=read_json(run / "final.json") or {},
        realtime=read_json(run / "realtime.json"),  # asynchronous runs (train_async.py) only
    )


def fmt(x, digits=1):
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def dataset_lines(d: dict) -> list[str]:
    return ["## MPC dataset", "",
            f"{d['trajectories']} trajectories kept of {d['attempts']} attempts, {d['drops']} drops, "
            f"{d['transitions']} transitions, {d['online_minutes']:.2f} simulated minutes of MPC interaction "
            f"(paper: 20 episodes, about 12 min), mean speed {d['speed_deg_s']:.1f} deg/s, plan time p50/p95 "
            f"{d['plan_ms_p50']:.0f}/{d['plan_ms_p95']:.0f} ms.", ""]


def _by_ablation(figures: dict[str, dict]) -> dict[str, list[dict]]:
    by_ablation: dict[str, list[dict]] = {}
    for run_name, f in figures.items():
        by_ablation.setdefault(run_name.rsplit("_seed", 1)[0], []).append(f)
    return by_ablation


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def speed_ratios(ext: dict, other_seeds: dict[str, dict]) -> list[float]:
    """Each seed's policy speed over the MPC's (the MPC is evaluated once, with the first seed's run)."""
    mpc = ext["mpc"]["rotation_speed_deg_s"]
    return [r["policy"]["rotation_speed_deg_s"] / mpc for r in [ext, *other_seeds.values()]]


def ablation_order(figures: dict[str, dict]) -> tuple[list[str], list[str]]:
    """Our ablations ranked (all seeds at 5/5 first, by mean time; the rest by mean drops), and the paper's order."""
    by_ablation = _by_ablation(figures)
    order = []
    for ablation, fs in by_ablation.items():
        first = [f["first_5of5_min"] for f in fs]
        reached_all = all(x is not None for x in first)
        order.append(((0, _mean(first)) if reached_all else (1, _mean([f["drops_total"] for f in fs])), ablation))
    return [a for _, a in sorted(order)], [a for a in PAPER_ORDER if a in by_ablation]


def ablation_lines(figures: dict[str, dict]) -> list[str]:
    """Mean over seeds per ablation, the paper beside it, and the ordering by time to the first 5/5."""
    by_ablation = _by_ablation(figures)
    lines = ["| ablation | seeds | online minutes | first 5/5 after minute 0 (min), mean of seeds reaching it | reached | "
             "paper | drops until then (mean) | drops in the window (mean, per seed) | paper drops |",
             "|---|---|---|---|---|---|---|---|---|"]
    for ablation in [a for a in PAPER_ORDER if a in by_ablation] + sorted(set(by_ablation) - set(PAPER)):
        fs = by_ablation[ablation]
        first = [f["first_5of5_min"] for f in fs]
        paper = PAPER.get(ablation, {})
        per_seed = ", ".join(f"{f['drops_total']:.0f}" for f in fs)
        lines.append(
            f"| {ablation} | {len(fs)} | {min(f['online_minutes'] for f in fs):.1f} | {fmt(_mean(first))} | "
            f"{sum(x is not None for x in first)}/{len(fs)} | {fmt(paper.get('first_5of5_min'))} | "
            f"{fmt(_mean([f['drops_at_first_5of5'] for f in fs]))} | "
            f"{fmt(_mean([f['drops_total'] for f in fs]))} ({per_seed}) | {fmt(paper.get('drops'))} |")
    ours, paper_order = ablation_order(figures)
    if len(paper_order) < 2:  # runs that are not the paper's ablations: no ordering to compare
        return lines + [""]
    short = [a for a in by_ablation if min(f["online_minutes"] for f in by_ablation[a]) < WINDOW_MIN]
    lines += ["", f"Ordering (all seeds at 5/5 first, by mean time; then by mean drops): ours {' < '.join(ours)}; "
                  f"paper {' < '.join(paper_order)}; {'same' if ours == paper_order else 'different'}"
                  + (f" (provisional: {', '.join(short)} not yet at {WINDOW_MIN} minutes)." if short else "."), ""]
    return lines


@dataclass(frozen=True)
class Target:
    """One row of the targets table, computed from result files: the claim, the paper's figure (or the project's bar
    where the paper has none), ours in a few words, whether it is met, and every figure behind ``ours``."""

    key: str  # its note in results.yaml's target_notes: first_5of5, drops, ... (<key>:<window> for one window's row)
    claim: str
    paper: str
    ours: str
    met: bool
    detail: str = ""


def targets(windows: dict[str, tuple[str, dict[str, dict]]], ext: dict | None, other_seeds: dict[str, dict],
            consecutive: dict[str, dict], safety: dict | None = None, ext_run: str = "") -> list[Target]:
    """The project's targets, each with the measured figure and whether it is met (computed, never typed in).

    ``windows`` maps an experiment to (label, its runs' :func:`run_figures`): the window targets are checked on each
    experiment's full-method runs, or on its ``<ablation>_seed<k>`` runs for a key ``<experiment>/<ablation>`` (the
    label says what its runs changed; ``""`` for none), the ablation ordering on the first. ``ext`` and
    ``other_seeds`` the extended evaluations (``ext`` of the run named ``ext_run``), ``consecutive`` the
    1000-rotation tests by label, ``safety`` :func:`safety_figures`."""
    rows = []
    for experiment, (label, figures) in windows.items():
        full = _by_ablation(figures).get(experiment.partition("/")[2] or "full", [])
        if not full:
            continue
        setting = f" ({label})" if label else ""
        first = [f["first_5of5_min"] for f in full]
        reached, mean_first = sum(x is not None for x in first), _mean(first)
        drops = [f["drops_total"] for f in full]
        paper = PAPER["full"]
        rows.append(Target(f"first_5of5:{experiment}", f"first 5/5 of online learning, minute 0 not counted{setting}",
                           f"{paper['first_5of5_min']} min", f"{fmt(mean_first)} min ({reached}/{len(full)} seeds)",
                           reached == len(full) and mean_first <= paper["first_5of5_min"]))
        rows.append(Target(f"drops:{experiment}", f"training drops in the {WINDOW_MIN:g}-minute window, mean of seeds{setting}",
                           f"{paper['drops']:g}", f"{_mean(drops):.1f} ({', '.join(f'{d:.0f}' for d in drops)})",
                           _mean(drops) <= paper["drops"]))
    if ext and ext.get("mpc", {}).get("rotation_speed_deg_s"):
        ratios = speed_ratios(ext, other_seeds)
        names = [ext_run or "first seed", *other_seeds]  # <experiment>/<run>: a run of another setting
        p = PAPER_EXTENDED
        rows.append(Target("speed_ratio", "learned policy at least 5x the MPC's speed over 20 rotations",
                           f"{p['policy']['speed'] / p['mpc']['speed']:.1f}x",
                           f"{min(ratios):.2f}x to {max(ratios):.2f}x "
                           f"({sum(r >= 5 for r in ratios)} of {len(ratios)} seeds at 5x)",
                           all(r >= 5 for r in ratios),
                           ", ".join(f"{name} {r:.2f}x" for name, r in zip(names, ratios))))
    plain = {label: c for label, c in consecutive.items() if "shield" not in c}
    shielded = {label: c for label, c in consecutive.items() if "shield" in c}
    paper_long = PAPER_EXTENDED["consecutive"]
    if plain:
        fewest = min(plain.values(), key=lambda c: c["drops"])
        rows.append(Target("consecutive", "1000 consecutive rotations without a drop", f"{paper_long['drops']} drops",
                           f"fewest {fewest['drops']} drops ({_count(plain, 'learner')})",
                           any(c["rotations"] >= 1000 and c["drops"] == 0 for c in plain.values()),
                           "; ".join(f"{label}: {c['rotations']} rotations, {c['drops']} drops" for label, c in plain.items())))
        p = _FIGURES["targets"]["consecutive"]
        fast = [c for c in plain.values() if _test_speed(c) >= p["speed"]]
        best = min(fast, key=lambda c: c["drops"]) if fast else None
        rows.append(Target("consecutive_5",
                           f"1000 consecutive rotations, at most {p['drops']} drops at {p['speed']:g} deg/s or more",
                           f"{paper_long['drops']} drops at {paper_long['speed']} deg/s",
                           f"fewest at {p['speed']:g} deg/s or more: {best['drops']} drops at {_test_speed(best):.1f} deg/s"
                           if best else f"none at {p['speed']:g} deg/s or more",
                           any(c["rotations"] >= 1000 and c["drops"] <= p["drops"] for c in fast),
                           "; ".join(f"{label}: {c['drops']} drops at {_test_speed(c):.1f} deg/s" for label, c in plain.items())))
    if shielded:
        fewest = min(shielded.values(), key=lambda c: c["drops"])
        rows.append(Target("shield", "1000 consecutive rotations behind the MPC safety shield without a drop",
                           "- (no shield)",
                           f"fewest {fewest['drops']} drops, at {_test_speed(fewest):.1f} deg/s ({_count(shielded, 'test')})",
                           any(c["rotations"] >= 1000 and c["drops"] == 0 for c in shielded.values()),
                           "; ".join(f"{label}: {c['rotations']} rotations, {c['drops']} drops at {_test_speed(c):.1f} deg/s, "
                                     f"{100 * c['intervention_rate']:.1f} % of checks intervened"
                                     for label, c in shielded.items())))
    safety = safety or {}
    if safety.get("cylinder"):
        runs, p = safety["cylinder"], _FIGURES["adaptation"]["cylinder55"]
        fewest = min(runs.values(), key=lambda c: c["drops"])
        rows.append(Target("cylinder", f"cylinder adaptation: at most {p['drops']} training drops and 20/20",
                           f"{p['drops']} drops, 20/20",
                           f"fewest {fewest['drops']:.0f} drops, {fewest['successes']}/{fewest['trials']} "
                           f"({_count(runs, 'run')})",
                           any(c["drops"] <= p["drops"] and c["successes"] >= 20 and c["trials"] == c["successes"]
                               for c in runs.values()),
                           "; ".join(f"{name}: {c['drops']:.0f} drops, {c['successes']}/{c['trials']}"
                                     for name, c in runs.items())))
    if safety.get("reorientation"):
        runs, p = safety["reorientation"], _FIGURES["targets"]["reorientation"]
        best = max(runs.values(), key=lambda r: r["success_rate"])
        rows.append(Target("reorientation", f"reorientation: at least {100 * p['success_rate']:.0f} % success",
                           f"{100 * PAPER_REORIENTATION['success_rate']:.1f} %",
                           f"best {100 * best['success_rate']:.1f} % ({_count(runs, 'run')})",
                           any(r["success_rate"] >= p["success_rate"] for r in runs.values()),
                           "; ".join(f"{name}: {r['successes']}/{r['trials']} ({100 * r['success_rate']:.1f} %)"
                                     for name, r in runs.items())))
    figures = next(iter(windows.values()))[1] if windows else {}
    if len(_by_ablation(figures)) > 1:
        ours, paper = ablation_order(figures)
        same = sum(a == b for a, b in zip(ours, paper))
        rows.append(Target("ordering", "the ablation ordering holds", f"{paper[0]} first, {paper[-1]} last",
                           "the same" if ours == paper else f"{same} of {len(paper)} at the paper's rank", ours == paper,
                           f"{' < '.join(ours)}; the paper's: {' < '.join(paper)}"))
    return rows


def _count(items, noun: str) -> str:
    return f"{len(items)} {noun}{'' if len(items) == 1 else 's'}"


MINUTE_0 = ("Minute 0 is the pretrained learner's evaluation, before any online step: it does not count as the first "
            "5/5 of online learning, here or in the tables below.")


def _note(notes: dict, key: str) -> dict:
    """A target's note (``limit``: one line; ``why``: the reasoning), for one window's row or for the target."""
    return notes.get(key) or notes.get(key.partition(":")[0]) or {}


def targets_lines(rows: list[Target], notes: dict[str, dict] | None = None) -> list[str]:
    """The targets table (short cells: the paper's figure, ours, met, what limits a miss in one line), then the
    reasoning and every figure behind each missed target in its own section.

    ``notes`` maps a target key (first_5of5, drops, speed_ratio, consecutive, consecutive_5, shield, cylinder,
    reorientation, ordering; ``<key>:<window>`` for one window's row) to ``dict(limit=..., why=...)``: what we think
    limits it, shown only while it is missed."""
    notes = notes or {}
    lines = ["## Targets", "", "| target | paper | ours | met | what limits it |", "|---|---|---|---|---|"]
    for t in rows:
        limit = "" if t.met else _note(notes, t.key).get("limit", "")
        lines.append(f"| {t.claim} | {t.paper} | {t.ours} | {'yes' if t.met else 'no'} | {limit} |")
    lines += ["", MINUTE_0, ""]
    missed = [t for t in rows if not t.met]
    if missed:
        lines += ["### What limits each missed target", ""]
        for t in missed:
            why = _note(notes, t.key).get("why", "")
            lines += [f"**{t.claim}.** {why}".rstrip(), "", f"Ours: {t.detail or t.ours}.", ""]
    return lines


def readme_targets_lines(rows: list[Target]) -> list[str]:
    """The README's short results table: claim, paper, ours, met (the same rows as the targets table)."""
    return ["| claim | paper | ours | met |", "|---|---|---|---|",
            *(f"| {t.claim} | {t.paper} | {t.ours} | {'yes' if t.met else 'no'} |" for t in rows)]


def _test_speed(c: dict) -> float:
    """Speed over a consecutive test, the time lost to drops and stalls included (deg/s)."""
    return 360.0 * c["rotations"] / (c["steps"] / 10.0) if c["steps"] else 0.0


def safety_figures(docs: Path, cfg: dict) -> dict:
    """The cylinder adaptations' training drops and final evaluations (by run), and reorientation's final evaluation."""
    out = {}
    for run in sorted((docs / "adaptation").glob("*cylinder*_seed*")) if cfg.get("adaptation") else []:
        rows, final = read_rows(run / "evaluations.csv"), read_json(run / "final.json") or {}
        if rows and final.get("policy"):
            out.setdefault("cylinder", {})[run.name] = dict(drops=rows[-1]["drops"], successes=final["policy"]["successes"],
                                                            trials=final["policy"]["trials"])
    for run in sorted((docs / "reorientation").glob("*_seed*")) if cfg.get("reorientation") else []:
        final = read_json(run / "final.json") or {}
        if final.get("policy"):
            out.setdefault("reorientation", {})[run.name] = final["policy"]
    return out


def hypothesis_lines(hyp: dict, runs: list[Path]) -> list[str]:
    """The drop-gap hypothesis runs: the same start and seed, one setting changed each."""
    lines = [f"## {hyp['title']}", "", hyp.get("note", ""), "",
             "| run | what changed | online minutes | training drops at 5 / 10 / 15 min | by the policy / in MPC chunks | "
             "drops with the object turning backwards / 0-30 / over 30 deg/s over the second before | "
             "success at 5 / 10 / 15 min | "
             "last eval speed (deg/s) |", "|---|---|---|---|---|---|---|---|"]

    def at(rows, minute, key):
        row = next((r for r in rows if abs(r["online_minutes"] - minute) < 1e-6), None)
        return "-" if row is None else f"{row[key]:.0f}" if key == "drops" else f"{row[key]:.2f}"

    for run in runs:
        rows = read_rows(run / "evaluations.csv")
        drops = list(csv.DictReader((run / "drops.csv").open())) if (run / "drops.csv").exists() else []
        by_policy = sum(d["controller"] == "policy" for d in drops)
        speeds = [float(d["speed_deg_s_1s"]) for d in drops]
        bands = f"{sum(v < 0 for v in speeds)} / {sum(0 <= v < 30 for v in speeds)} / {sum(v >= 30 for v in speeds)}"
        lines.append(f"| {run.name} | {hyp['runs'][run.name]} | {rows[-1]['online_minutes']:.1f} | "
                     f"{' / '.join(at(rows, m, 'drops') for m in (5, 10, 15))} | {by_policy} / {len(drops) - by_policy} | "
                     f"{bands} | {' / '.join(at(rows, m, 'success_rate') for m in (5, 10, 15))} | "
                     f"{rows[-1]['rotation_speed_deg_s']:.1f} |")
    return lines + [""]


def shield_lines(shielded: dict[str, dict], bench: dict | None = None,
                 fallback_benches: dict[str, dict] | None = None) -> list[str]:
    """The consecutive test behind the MPC safety shield: drops, how often it intervened, what it costs."""
    if not shielded:
        return []
    lines = ["## MPC safety shield", "",
             "The policy behind `torchrl_mpc.modules.SafetyShield`: every step its next actions are played forward on "
             "the nominal twin from the measured state; when the object would leave the hand, the fallback takes over "
             "for a chunk: the MPC (mpc), the last joint command held (hold), or per step whichever of the two the twin "
             "predicts keeps the object (safer). Warned by twin + drop predictor: the fallback also takes over where a "
             "drop predictor fitted on the plant's own rollouts warns (`torchrl_mpc.modules.DropPredictor`). Same "
             "learner and plant seed as the test without it (the consecutive table).", "",
             "| learner | look-ahead (steps; drop radius, m) | warned by | fallback | chunk (steps) | rotations | drops "
             "| drops with the policy / the MPC / the hold in charge | speed over the test (deg/s) "
             "| interventions (share of checks; by the predictor) | fallback share of steps "
             "| decision p50 / p95 / max (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    predictors = []
    for label, c in shielded.items():
        s = c["shield"]
        by = c.get("drops_by_controller")  # absent from tests run before evaluate.py logged who was in charge
        who = f"{by['policy']} / {by['mpc']} / {by.get('hold', 0)}" if by else "-"
        radius = s.get("drop_radius") or 0.10  # null: the task's rule
        warned_by = "twin + drop predictor" if s.get("drop_predictor") else "twin"
        by_predictor = f"; {c.get('predictor_interventions', 0)}" if s.get("drop_predictor") else ""
        lines.append(f"| {label} | {s['lookahead']}; {radius:.2f} | {warned_by} | {s.get('fallback', 'mpc')} | "
                     f"{s['chunk_length']} | {c['rotations']} of {c['target_rotations']} | "
                     f"{c['drops']} | {who} | {_test_speed(c):.1f} | "
                     f"{c['interventions']} ({100 * c['intervention_rate']:.1f} %{by_predictor}) | "
                     f"{100 * c['mpc_share']:.1f} % | {c['decision_ms_p50']:.1f} / {c['decision_ms_p95']:.1f} / "
                     f"{c['decision_ms_max']:.1f} |")
        report = c.get("drop_predictor_report")
        if report and all(report != seen for seen in predictors):  # the tests that share a predictor: once
            predictors.append(report)
    for r in predictors:  # fit_drop_predictor.py's report on its held-out calibration episodes
        rollouts = r["rollouts"]
        lines += ["", f"The drop predictor of {r['run']}: fitted by `examples/rotation/fit_drop_predictor.py` on "
                  f"{sum(p['steps'] for p in rollouts.values())} plant steps of the learner on calibration plants "
                  f"(seed offset {r['seed_offset']}; {sum(p['drops'] for p in rollouts.values())} drops, deterministic "
                  f"and sampled actions); on its held-out episodes ROC AUC {r['roc_auc']:.3f} for a drop within "
                  f"{r['horizon']} steps, false alarms on {100 * r['false_alarm_rate']:.2f} % of the steps more than "
                  f"30 from a drop, and of {r['held_out_drops']} held-out drops "
                  f"{100 * r['warned_ahead']['5']:.0f} % warned of at least 5 steps ahead, "
                  f"{100 * r['warned_ahead']['10']:.0f} % at least 10."]
    lines += ["", "Decision time: the policy, the look-ahead and, on the fallback's steps, the MPC's plan and its "
              "look-aheads; the budget is the 100 ms control tick. The tests above ran with up to eight processes sharing "
              "the 2 cores (three to four for the fallback tests), which inflates their times."]
    if bench:
        d, p, m = bench["decision_ms"], bench["policy_steps_ms"], bench["mpc_steps_ms"]
        lines.append(f"On an idle machine (`python benchmarks/shield.py`, {bench['steps']} steps of the same test): "
                     f"p50 {d['p50']:.1f} / p95 {d['p95']:.1f} / max {d['p100']:.1f} ms over every step; on the policy's "
                     f"steps (policy + look-ahead) p50 {p['p50']:.1f} / p95 {p['p95']:.1f} ms, on the MPC's p50 "
                     f"{m.get('p50', float('nan')):.1f} / p95 {m.get('p95', float('nan')):.1f} ms; {bench['over_tick']} "
                     "steps over the tick.")
    for b in (fallback_benches or {}).values():  # benchmarks/shield.py --fallback <fallback> [--drop-predictor]
        m = b["mpc_steps_ms"]
        flags = f"--fallback {b['shield'].get('fallback', 'mpc')}"
        flags += " --drop-predictor" if b["shield"].get("drop_predictor") else ""
        same = not bench or b.get("checkpoint") == bench.get("checkpoint")
        test = "the same test" if same else f"the same test, learner `{b.get('checkpoint')}`"
        lines.append(f"With `{flags}` ({test}): p50 {b['decision_ms']['p50']:.1f} / p95 "
                     f"{b['decision_ms']['p95']:.1f} / max {b['decision_ms']['p100']:.1f} ms over every step; on the "
                     f"fallback's steps p50 {m.get('p50', float('nan')):.1f} / p95 {m.get('p95', float('nan')):.1f} ms; "
                     f"{b['over_tick']} steps over the tick.")
    return lines + [""]


def extended_lines(ext: dict, ppo: dict | None, run_label: str, bench: dict | None = None,
                   other_seeds: dict[str, dict] | None = None) -> list[str]:
    """The 20-rotation comparison. ``other_seeds`` maps further runs of the same method to their policy-only
    evaluation under the same protocol: one more policy row each, and the speed ratio over all seeds."""
    other_seeds = other_seeds or {}
    lines = ["## Extended evaluation (learned policy after 20 online minutes)", "",
             f"Policy: the snapshot of `{run_label}` at 20 online minutes ({ext.get('checkpoint', '?')})"
             + (f", and of {', '.join(f'`{r}`' for r in other_seeds)} (policy only)" if other_seeds else "")
             + ". Episodes run until 20 succeed (at most 40 trials), deterministic actions, plants seeded apart from "
             "training.", "",
             "| controller | where | successes / trials | speed (deg/s) | drops | paper |", "|---|---|---|---|---|---|"]

    def row(label, where, r, paper):
        lines.append(f"| {label} | {where} | {r['successes']}/{r['trials']} | {r['rotation_speed_deg_s']:.1f} | "
                     f"{r['eval_drops']} | {paper['trials']} at {paper['speed']} deg/s |")

    row(f"learned policy (SAC + MPC scaffolding), {run_label.rsplit('/', 1)[-1]}", "plant", ext["policy"],
        PAPER_EXTENDED["policy"])
    for run_name, other in other_seeds.items():
        row(f"learned policy (SAC + MPC scaffolding), {run_name}", "plant", other["policy"], PAPER_EXTENDED["policy"])
    if "mpc" in ext:
        row("MPC (direct)", "plant", ext["mpc"], PAPER_EXTENDED["mpc"])
    if ppo:
        t = ppo["training"]
        row(f"PPO sim-to-real ({t['frames'] / 1e6:.2f}M sim steps)", "simulation", ppo["sim"], PAPER_EXTENDED["ppo"])
        row(f"PPO sim-to-real ({t['frames'] / 1e6:.2f}M sim steps)", "plant", ppo["plant"], PAPER_EXTENDED["ppo"])
    if "mpc" in ext and ext["mpc"]["rotation_speed_deg_s"] > 0:
        ratios = speed_ratios(ext, other_seeds)
        over_seeds = (f"; over the {len(ratios)} policies {min(ratios):.2f}x to {max(ratios):.2f}x"
                      if other_seeds else "")
        paper_ratio = PAPER_EXTENDED["policy"]["speed"] / PAPER_EXTENDED["mpc"]["speed"]
        lines += ["", f"Speed ratio policy / MPC: {ratios[0]:.2f}x{over_seeds} (paper {paper_ratio:.1f}x; "
                  "target >= 5x). Decision time: "
                      f"policy {ext['policy_decision_ms']:.2f} ms, MPC {fmt(ext.get('mpc_decision_ms'))} ms (median, timed while "
                      "other runs shared the 2 cores" + (f"; `benchmarks/mpc.py` on an idle machine: p50 "
                      f"{bench['plan_ms_p50']:.0f} ms" if bench else "") + ")."]
    if ppo:
        s = ppo["settings"]
        lines += ["", f"PPO budget: {ppo['training']['frames']:,} simulator steps ({s['num_envs']} envs x {s['rollout_steps']} "
                      f"steps per update, {ppo['training']['wall_s'] / 60:.0f} min of wall time) against the paper's 15M with "
                      "192 envs; settings otherwise the paper's SB3 table (config/ppo.yaml in examples/ppo_baseline). "
                      "Training curve: ![ppo](results/ppo_training.png)"]
    return lines + [""]


def consecutive_lines(tests: dict[str, dict]) -> list[str]:
    """The long tests, one row per learner: rotations in a row on one continuous episode; drops and stalls reset
    and are counted."""
    p = PAPER_EXTENDED["consecutive"]
    lines = ["## Consecutive rotations", "",
             "| learner | rotations | drops (each a reset) | stalls (60 s without a rotation; reset) | "
             "speed over the test (deg/s) | speed while rotating (deg/s) | simulated time (min) | wall (min) | "
             "drops and stalls before the run's 1st rotation |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, c in tests.items():
        # Every run but the last ends in a drop or a stall; those ending without a rotation failed on the kind of
        # state training episodes start from, the others after a rotation (absent from older files).
        per_run, failed, early = c.get("rotations_per_run"), c["drops"] + c.get("stalls", 0), "-"
        if per_run is not None:
            failed_runs = per_run if failed == len(per_run) else per_run[:-1]  # else the last reached the target
            early = f"{sum(r == 0 for r in failed_runs)} of {failed}"
        # Both speeds from the raw counts: files written before speed_while_rotating_deg_s existed hold the
        # while-rotating speed under speed_deg_s, so the stored fields do not mean the same in every file.
        overall = 360.0 * c["rotations"] / (c["steps"] / 10.0)  # the time lost to drops and stalls included
        rotating = 360.0 * c["rotations"] / sum(c["rotation_durations_s"]) if c["rotations"] else 0.0
        lines.append(f"| {label} | {c['rotations']} of {c['target_rotations']} | {c['drops']} | {c.get('stalls', '-')} | "
                     f"{overall:.1f} | {rotating:.1f} | {c['steps'] / 600:.1f} | {c['wall_s'] / 60:.1f} | {early} |")
    lines.append(f"| paper | {p['rotations']} | {p['drops']} | - | {p['speed']} | - | - | - | - |")
    return lines + ["", "![consecutive](results/consecutive.png)", ""]


def experiment_lines(exp: dict, figures: dict[str, dict]) -> list[str]:
    """One rotation experiment: a row per run, the per-ablation summary, the final evaluations."""
    lines = [f"## {exp['title']}", "", *([exp["note"], ""] if exp.get("note") else []),
             "| run | online minutes | first 5/5 after minute 0 (min) | paper | drops until then | total drops | paper drops | "
             "last eval success | last eval speed (deg/s) | wall (h) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for run_name, f in figures.items():
        paper = PAPER.get(run_name.rsplit("_seed", 1)[0].removeprefix("async_"), {})
        lines.append(
            f"| {run_name} | {f['online_minutes']:.1f} | {fmt(f['first_5of5_min'])} | {fmt(paper.get('first_5of5_min'))} | "
            f"{fmt(f['drops_at_first_5of5'], 0)} | {f['drops_total']:.0f} | {fmt(paper.get('drops'))} | "
            f"{f['last_success_rate']:.2f} | {f['last_speed']:.1f} | {f['wall_s'] / 3600:.2f} |")
    lines += ["", "Paper windows are 45 online minutes; a run still in progress shows the minutes it has reached.", ""]
    if len(_by_ablation(figures)) > 1:
        lines += ablation_lines(figures)
    lines += realtime_lines(figures)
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
    return lines


def realtime_lines(figures: dict[str, dict]) -> list[str]:
    """Runs on the wall clock (train_async.py): the plant's deadlines and what the learner achieved beside it."""
    rows = {n: f["realtime"] for n, f in figures.items() if f.get("realtime")}
    if not rows:
        return []
    lines = ["On the clock (the plants in their own processes, the learner beside them):", "",
             "| run | time scale | plants | achieved UTD (cap) | missed ticks | policy misses | MPC misses | "
             "MPC plan p50/p95 (ms) | weight staleness p50/p95 (updates) | CPU share (cores) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for n, r in rows.items():
        cpu = ", ".join(f"{k} {v:.2f}" for k, v in r["cpu_share"].items() if v is not None)
        lines.append(
            f"| {n} | {r['time_scale']:g} | {r['plants']} | {r['achieved_utd']:.2f} ({r['target_utd']}) | "
            f"{r['deadline_miss_pct']:.2f} % | {r['misses_policy']} ({r['policy_miss_pct']:.2f} %) | "
            f"{r['misses_mpc']} ({r['mpc_miss_pct']:.2f} % of MPC steps) | {fmt(r['mpc_plan_ms_p50'], 0)}/"
            f"{fmt(r['mpc_plan_ms_p95'], 0)} | {fmt(r['staleness_updates_p50'], 0)}/{fmt(r['staleness_updates_p95'], 0)} | "
            f"{cpu} |")
    return lines + [""]


PAPER_ADAPTATION = _FIGURES["adaptation"]
PAPER_REORIENTATION = _FIGURES["reorientation"]


def _trials(r: dict | None) -> str:
    return "-" if not r else f"{r['successes']}/{r['trials']} at {r['rotation_speed_deg_s']:.1f} deg/s"


def adaptation_lines(root: Path, runs: list[Path]) -> list[str]:
    lines = ["## Geometry adaptation (MPC guidance only, no offline data)", "",
             "The full-method policy trained on the 45 mm prism, adapted per object; the MPC plans on a twin with the new "
             "geometry. Speeds over episodes until 20 successes (at most 40 trials).", "",
             "| object | transferred policy | adaptation: minutes, training drops, first 5/5 after minute 0 (min) | "
             "after adaptation | "
             "100 consecutive: rotations, drops | paper: speed before -> after, drops |", "|---|---|---|---|---|---|"]
    for run in runs:
        obj, _, tag = run.name.removeprefix("adapt_").rsplit("_seed", 1)[0].partition("_")  # adapt_<obj>[_<tag>]_seed<k>
        f = run_figures(run)
        before = (read_json(run / "transfer.json") or {}).get("policy")
        after, consecutive = f["final"].get("policy"), f["final"].get("consecutive")
        long_test = "-" if not consecutive else f"{consecutive['rotations']}, {consecutive['drops']}"
        paper = PAPER_ADAPTATION.get(obj, {})
        label = f"{obj} ({tag})" if tag else obj
        lines.append(
            f"| {label} | {_trials(before)} | {f['online_minutes']:.1f}, {f['drops_total']:.0f}, {fmt(f['first_5of5_min'])} | "
            f"{_trials(after)} | {long_test} | "
            f"{fmt(paper.get('before'))} -> {fmt(paper.get('after'))}, {paper.get('drops', '-')} (all 20/20, 100/100) |")
    return lines + [""]


def reorientation_lines(root: Path, runs: list[Path]) -> list[str]:
    lines = ["## Goal-conditioned reorientation (full method)", ""]

    def dataset_line(dataset: dict | None, whose: str) -> list[str]:
        if not dataset:
            return []
        return [f"MPC data{whose}: {dataset['trajectories']} successful episodes kept of {dataset['attempts']} attempts, "
                f"{dataset['online_minutes']:.2f} simulated minutes of MPC interaction (paper: about 7), "
                f"{dataset['drops']} drops"
                + (f", mean final heading error {dataset['final_heading_error_deg']:.1f} deg."
                   if dataset.get("final_heading_error_deg") is not None else "."), ""]

    lines += dataset_line(read_json(root / "summary.json"), "")
    p = PAPER_REORIENTATION
    for run in runs:
        lines += dataset_line(read_json(run / "mpc_summary.json"), f" of `{run.name}` (its own run_dir)")
        rows = read_rows(run / "evaluations.csv")
        picked = [r for r in rows if round(r["online_minutes"]) % 5 == 0 or r is rows[-1]]
        lines += [f"`{run.name}`: mean final heading error at every 5th evaluation (5 episodes each; all of them are in "
                  f"the curve below); training drops {rows[-1]['drops']:.0f} in {rows[-1]['online_minutes']:.1f} online "
                  f"minutes (paper: {p['training_drops']} in 45).", "",
                  "| online minutes | success rate | mean final heading error (deg) | training drops |", "|---|---|---|---|"]
        lines += [f"| {r['online_minutes']:.1f} | {r['success_rate']:.2f} | {r['heading_error_deg']:.1f} | {r['drops']:.0f} |"
                  for r in picked]
        final = read_json(run / "final.json") or {}
        if final.get("policy"):
            lines += ["", "| final evaluation | successes / trials | success rate | mean final heading error (deg) | "
                      "reaching speed (deg/s) | drops |", "|---|---|---|---|---|---|"]
            for label, r in (("learned policy", final["policy"]), ("MPC", final.get("mpc"))):
                if r:
                    lines.append(f"| {label} | {r['successes']}/{r['trials']} | {r['success_rate']:.3f} | "
                                 f"{r['heading_error_deg']:.1f} | {r['reaching_speed_deg_s']:.1f} +- "
                                 f"{r['reaching_speed_std_deg_s']:.1f} | {r['eval_drops']} |")
            lines.append(f"| paper (learned policy) | 100/{p['trials']} | {p['success_rate']} | - | "
                         f"{p['speed']} +- {p['speed_std']} | {p['drops']} |")
        lines.append("")
    return lines
