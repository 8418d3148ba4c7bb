"""Write docs/benchmarks.md: one row per ``benchmarks/results/*.json``, every figure read from that file.

    python benchmarks/summary.py [--results benchmarks/results] [--out docs/benchmarks.md]

A JSON file with no row rule below is an error (add its rule), so a new benchmark cannot go unlisted.
The real-time results (``realtime.json`` idle, ``realtime_load<N>.json`` with ``--load N``) also go into a
load table, side by side, each with the raw MuJoCo rate of the machine it ran on.
Last line: the path written. ``tests/test_benchmark_summary.py`` fails when the committed doc is stale.
"""
from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _shield(d):
    s, ms = d["shield"], d["decision_ms"]
    what = (f"`shield.py`: per-step decision time behind the safety shield, fallback `{s['fallback']}`"
            + (", with the drop predictor" if s.get("drop_predictor") else "")
            + f", learner `{Path(d['checkpoint']).parent.name}`, {d['steps']} steps")
    head = (f"decision p50 {ms['p50']:.1f} / p95 {ms['p95']:.1f} / max {ms['p100']:.1f} ms; MPC steps p50 "
            f"{d['mpc_steps_ms']['p50']:.1f} ms; {d['over_tick']} steps over the tick; {d['interventions']} interventions")
    return what, head, f"every step within the {d['tick_ms']:g} ms tick"


def _checkpoint(d):
    rows = "; ".join(f"{r['rows']:,} rows: {r['steady_generation_mb']:.1f} MB generation, {r['steady_written_mb']:.1f} MB "
                     f"written, {r['steady_write_s']:.2f} s" for r in d["results"])
    return ("`checkpoint.py`: one training checkpoint (paper-size learner + the online replay's filled rows)",
            f"{rows}; TorchRL's dump at the full capacity: {d['results'][-1]['baseline_mb']:.0f} MB", "-")


def _fresh_clone(d):
    def machine(c):  # a row's own figures (rows written since --only keeps the other row), else the file's
        return (f"raw MuJoCo {c.get('raw_mujoco_realtime_factor', d['raw_mujoco_realtime_factor']):g}x real time, "
                f"load average {c.get('load_average_before', d['load_average_before'])[0]:g} before")

    rows = list(d["commands"].items())
    same = len({machine(c) for _, c in rows}) == 1
    times = "; ".join(f"{name.replace('_', ' ')} {c['minutes']:.1f} min (rc {c['returncode']})"
                      + ("" if same else f" ({machine(c)})") for name, c in rows)
    return ("`fresh_clone.py`: the README's two set-up commands on a fresh clone, install included",
            f"{times}" + (f"; the machine: {machine(rows[0][1])}" if same and rows else ""), "-")


def _soak(d):
    row, rss = d.get("final_row") or {}, d.get("rss_growth_steady_mib")
    replay = d.get("replay_bytes_steady") or {}
    measured = (("no steady phase (the replay was never full in a checkpoint)" if rss is None else
                 f"RSS of learner and plants {rss:+.1f} MiB over the steady phase (from {d['steady_from_s']:.0f} s; slope "
                 f"{d['total_rss_slope_mib_per_h']:+.1f} MiB/h)")
                + (f"; replay in the checkpoints {replay['min'] / 2**20:.2f}-{replay['max'] / 2**20:.2f} MiB" if replay else "")
                + (f"; {row['misses_policy']} policy and {row['misses_mpc']} MPC misses in {row['online_steps']} steps, "
                   f"{row['updates']} updates" if row else "")
                + f"; exit {d['exit_after_sigint_s']:g} s after Ctrl-C" + ("" if d["exited_after_sigint"] else " (did not exit)")
                + (f", processes left {d['processes_left']}" if d["processes_left"] else "")
                # other work on the machine: a busy one starves the niced learner and the 10 ms ticks
                + (f"; load average {d['load_average_end'][0]:.1f} at the end" if d.get("load_average_end") else ""))
    return (f"`soak.py` (experiments/reliability): `train_async.py` at tiny sizes on the wall clock (time scale "
            f"{d['time_scale']:g}, replay of {d['replay_capacity']:,} rows) for "
            + (f"{d['seconds'] / 3600:.3g} h" if d["seconds"] >= 3600 else f"{d['seconds'] / 60:.3g} min") + ", then Ctrl-C",
            measured, f"RSS growth <= {d['bound_mib']:g} MiB in the steady phase, flat replay, a clean exit")


def _learner_cuda(d):
    rates, errors = d["learner_updates_per_s"], d.get("errors") or {}

    def variant(label, name, value):
        if name in errors:  # the benchmark records a variant that failed to compile or capture, and times the rest
            return f"{label} failed ({errors[name].split(':')[0]})"
        return None if value is None else f"{label} {value:.3f} ms"

    variants = [f"eager {d['update_ms']:.3f} ms", variant("CUDA graphs", "cudagraphs", d["cudagraphs_update_ms"]),
                variant("compiled + CUDA graphs", "compiled_cudagraphs", d["compiled_update_ms"])]
    return (f"`learner.py --device cuda`: {d['what']}, batch {d['batch_size']}, on {d['gpu']}",
            ", ".join(v for v in variants if v) + f"; fastest "
            f"({d['fastest'].replace('_', ' ')}) {d['updates_per_s']:.0f} updates/s, {d['speedup_over_eager']:.2f}x "
            f"eager, {d['speedup_over_stock']:.2f}x stock `REDQLoss` ({d['stock_ms']:.3f} ms); the learner's update "
            + ", ".join(f"{name.replace('_', ' ')} {rate:.0f}/s" for name, rate in rates.items())
            + f"; this host's CPU eager update {d['cpu_update_ms']:.1f} ms ({d['cpu_threads']} threads), "
            f"{d['speedup_over_cpu_eager']:.1f}x slower than the fastest GPU variant",
            f">= 5x the eager CPU update rate; >= {d['realtime_updates_per_s']:g} updates/s (UTD 8 at 10 Hz)")


def _realtime_cuda(d):
    what, measured, target = RULES["realtime"](d)
    return (what.replace("`realtime.py`", "`realtime.py --override learner.device=cuda` (scripts/gpu_check.sh)", 1),
            measured, target)


def _realtime_shield(d):
    what, measured, target = RULES["realtime"](d)
    return (what.replace("`realtime.py`", "`realtime.py --override shield.enabled=true` (the policy's steps behind the "
                         "MPC safety shield)", 1), measured, target)


RULES = {
    "fresh_clone": _fresh_clone,
    "soak": _soak,
    "env_throughput": lambda d: (
        f"`env_throughput.py`: plant control steps per second, one core, {d['steps']} steps",
        f"{d['realtime_factor']:.0f}x real time ({d['ms_per_step']:.2f} ms per 10 Hz control step)",
        f">= {d['target_realtime_factor']:g}x real time"),
    "mpc": lambda d: (
        f"`mpc.py`: the MPC on the {d['gap']} plant, {d['attempts']} attempts at a full rotation",
        f"{d['successes']}/{d['attempts']} rotations, {d['drops']} drops, {d['speed_deg_s']:.1f} deg/s, plan p50 "
        f"{d['plan_ms_p50']:.0f} / p95 {d['plan_ms_p95']:.0f} ms, efficiency {d['efficiency']:.2f}",
        "{successes}/{n}, {drops} drops, >= {speed_deg_s:g} deg/s, plan p95 <= {plan_ms_p95:g} ms, efficiency >= "
        "{efficiency:g}".format(n=d["attempts"], **d["targets"])),
    "mpc_deadline": lambda d: (
        f"`mpc.py --deadline-ms {d['deadline_ms']:g}`: the anytime MPC against a per-tick deadline on the {d['gap']} "
        f"plant, {d['attempts']} attempts (load average {d['load_avg_1min_at_end']:.1f} at the end)",
        f"{d['successes']}/{d['attempts']} rotations, {d['drops']} drops, {d['speed_deg_s']:.1f} deg/s, plan p50 "
        f"{d['plan_ms_p50']:.0f} / p95 {d['plan_ms_p95']:.0f} ms, {d['samples_mean']:.1f} candidates per plan, "
        f"{d['over_deadline_pct']:.1f} % of plans over the deadline",
        "{successes}/{n}, {drops} drops, >= {speed_deg_s:g} deg/s, plan p95 <= {plan_ms_p95:g} ms".format(
            n=d["attempts"], **d["targets"])),
    "checkpoint": _checkpoint,
    "realtime": lambda d: (
        f"`realtime.py`: the online stage (`train_async.py`) on the wall clock (plants: {d['plants']}), the learner "
        f"beside them, {d['online_minutes']:g} online minutes at time scale {d['time_scale']:g} (a miss: a tick whose "
        "command came late)",
        f"{d['deadline_miss_pct']:g} % of ticks missed ({d['misses_policy']} by the policy, {d['misses_mpc']} by the "
        f"MPC in {d['mpc_steps']} steps), MPC plan p50 {d['mpc_p50_ms']:.0f} / p95 {d['mpc_p95_ms']:.0f} ms, achieved "
        f"UTD {d['achieved_utd']:.2f} of {d['target_utd']}, weight staleness p50 {d['staleness_updates_p50']:g} updates",
        "misses {deadline_miss_pct} % of ticks, policy misses {policy_misses}, achieved UTD {achieved_utd}".format(
            **d["targets"])),
    "learner": lambda d: (
        f"`learner.py`: {d['what']}, batch {d['batch_size']}",
        f"{d['update_ms']:.1f} ms vs {d['stock_ms']:.1f} ms for stock `REDQLoss` ({d['speedup']:.2f}x); bf16 "
        f"{d['bf16_update_ms']:.1f} ms ({d['bf16_speedup']:.2f}x); critic-only {d['critic_only_update_ms']:.1f} ms; "
        f"roofline fraction {d['roofline_fraction']:.2f}" + (
            "" if d["compiled_update_ms"] is None else
            f"; `torch.compile` {d['compiled_update_ms']:.1f} ms ({d['stock_ms'] / d['compiled_update_ms']:.2f}x)") + (
            "" if d.get("compiled_bf16_update_ms") is None else
            f"; `torch.compile` with bf16 matmuls {d['compiled_bf16_update_ms']:.1f} ms ({d['compiled_bf16_speedup']:.2f}x; "
            f"native bf16 matmuls: {'yes' if d['cpu_bf16_matmuls'] else 'no'})") + (
            "" if d.get("torch_tanh_update_ms") is None else f"; with `torch.tanh` {d['torch_tanh_update_ms']:.1f} ms") + (
            "" if not d.get("learner_update_ms") else "; `OnlineLearner.update` (actor every 8, sampling included) "
            + ", ".join(f"{k} {v:.1f} ms" for k, v in d["learner_update_ms"].items())),
        f"<= {d['realtime_budget_ms']:g} ms per update (real time at the paper's UTD)"),
    "stock_parts": lambda d: (
        "`stock_parts.py`: our learner parts against the stock TorchRL parts that could replace them (x: stock / ours)",
        "; ".join(f"{k.replace('_', ' ')} {v['ours_ms']:.2f} vs stock {v['stock_ms']:.2f} ms ({v['stock_over_ours']:.2f}x)"
                  for k, v in d.items() if isinstance(v, dict)), "-"),
    **dict.fromkeys(("shield", "shield_hold", "shield_safer", "shield_predictor"), _shield),
    "learner_cuda": _learner_cuda,
    "realtime_cuda": _realtime_cuda,
    "realtime_shield": _realtime_shield,
}


def _realtime_load(d):
    what, measured, target = RULES["realtime"](d)
    return what.replace("`realtime.py`", f"`realtime.py --load {d['load_processes']}`", 1) + (
        f", {d['load_processes']} CPU-bound process(es) beside it"), measured, target


def _fresh_clone_load(d):
    what, measured, target = _fresh_clone(d)
    return (what.replace("`fresh_clone.py`", f"`fresh_clone.py --load {d['load_processes']}`", 1)
            + f", {d['load_processes']} CPU-bound process(es) beside it (the raw MuJoCo rate measured with them running)",
            measured, target)


def _threads(d):
    load = d["load_processes"]
    by = ", ".join(f"{n} thread(s) {ms:.1f} ms" for n, ms in d["update_ms_by_threads"].items())
    picks = d["tuner_picks"]
    return (f"`threads.py{f' --load {load}' if load else ''}`: {d['what']}"
            + (f", {load} CPU-bound process(es) beside it" if load else ", idle")
            + f" (raw MuJoCo {d['raw_mujoco_realtime_factor']:g}x real time)",
            f"{by}; `learner.threads=auto` picked {d['auto_pick']} in {round(d['auto_pick_share'] * len(picks))} of "
            f"{len(picks)} tries (a pick took {min(p['seconds'] for p in picks):.1f}-{max(p['seconds'] for p in picks):.1f} s), "
            f"{d['auto_speedup']:.2f}x torch's default of {d['default_threads']}", "-")


def rule(stem: str):
    """The row rule of a results file (``realtime_load<N>`` shares the real-time one, ``fresh_clone_load<N>`` the
    fresh clone's)."""
    if re.fullmatch(r"realtime_load\d+", stem):
        return _realtime_load
    if re.fullmatch(r"fresh_clone_load\d+", stem):
        return _fresh_clone_load
    if re.fullmatch(r"threads(_load\d+)?", stem):
        return _threads
    return RULES.get(stem)


def _cell(d, key, form="{}", missing="not recorded"):
    return missing if d.get(key) is None else form.format(d[key])


def load_table(results: Path) -> list[str]:
    """The real-time benchmark idle and under load, one row per file, with the machine's raw MuJoCo rate."""
    paths = sorted(results.glob("realtime*.json"), key=lambda p: (json.loads(p.read_text()).get("load_processes", 0),
                                                                 p.name))
    paths = [p for p in paths if rule(p.stem) in (RULES["realtime"], _realtime_load)]
    if not paths:
        return []
    lines = ["", "## Real time, idle and under load", "",
             "`realtime.py` idle and with `--load N` CPU-bound processes beside it (targets: misses below 1 % of ticks "
             "and none by the policy). The raw MuJoCo rate is the plant's model stepped alone before the run: the "
             "machine's speed.", "",
             "| results file | CPU-bound processes beside it | raw MuJoCo (x real time) | load average before | "
             "MPC deadline | ticks missed | policy misses | MPC misses (MPC steps) | MPC plan p50 / p95 | achieved UTD "
             "(target) | UTD warnings | drops |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for path in paths:
        d = json.loads(path.read_text())
        load_avg = d.get("load_average_before")
        lines.append("| " + " | ".join([
            f"[`{path.name}`](../benchmarks/results/{path.name})", str(d.get("load_processes", 0)),
            _cell(d, "raw_mujoco_realtime_factor", "{:g}x"), "not recorded" if load_avg is None else f"{load_avg[0]:g}",
            # a file without the key predates the deadline's record; null: the fixed budget
            "not recorded" if "mpc_deadline_ms" not in d else _cell(d, "mpc_deadline_ms", "{:g} ms", "none"),
            f"{d['deadline_miss_pct']:g} %", str(d["misses_policy"]), f"{d['misses_mpc']} ({d['mpc_steps']})",
            f"{d['mpc_p50_ms']:.0f} / {d['mpc_p95_ms']:.0f} ms", f"{d['achieved_utd']:.2f} ({d['target_utd']})",
            _cell(d, "utd_warnings"), str(d["drops"])]) + " |")
    return lines


def machine(d):
    """What the JSON records about where and when it ran (nothing is guessed)."""
    fields = [(("machine", "cpu"), "{}"), (("cpu_count", "cpus"), "{} cores"), (("threads", "torch_threads"), "torch threads {}"),
              (("torch",), "torch {}"), (("python",), "Python {}"), (("date",), "{}")]
    found = [(next((d[k] for k in keys if d.get(k) is not None), None), form) for keys, form in fields]
    return ", ".join(form.format(value) for value, form in found if value is not None) or "-"


def summary(results: Path) -> str:
    lines = ["# Benchmarks", "",
             "<!-- generated by `python benchmarks/summary.py` from benchmarks/results/*.json; do not edit -->", "",
             "| results file | what it measures | measured | target (as the file states it) | recorded on |",
             "|---|---|---|---|---|"]
    for path in sorted(results.glob("*.json")):
        if rule(path.stem) is None:
            raise ValueError(f"{path}: no row rule in benchmarks/summary.py RULES (known: {sorted(RULES)}); add one")
        data = json.loads(path.read_text())
        row = [f"[`{path.name}`](../benchmarks/results/{path.name})", *rule(path.stem)(data), machine(data)]
        lines.append("| " + " | ".join(row) + " |")
    lines += load_table(results)
    lines += ["", "Each row is what its file holds; where a file records no date, `git log <file>` says when it was committed."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md")
    args = parser.parse_args()
    args.out.write_text(summary(args.results))
    print(args.out)
