"""Soak: does the asynchronous runner stay flat in memory, on time and in checkpoint size over hours?

Runs ``examples/rotation/train_async.py`` (ablation ``guidance_only``: no MPC dataset or pretraining needed;
tiny networks and MPC; the plants on the wall clock at ``--time-scale``) for ``--seconds`` wall seconds, then
stops it with SIGINT to its process group, as a terminal's Ctrl-C does. Every ``--sample-every`` seconds it
records:

- the resident memory (RSS) of the learner process and of its plant workers (every descendant);
- the committed checkpoint: its step, the current generation's bytes (and those of its replay chunks and of
  its records, the curve and drop rows, which grow with the run) and the store's bytes on disk;
- the run's counters at the last evaluation row (online steps, updates, missed ticks per controller).

The online replay's capacity (``--replay-capacity``) is small, so that it is full early. The steady phase
starts past the warm-up (``--warmup-seconds``, default a quarter of the run) and once a committed checkpoint
holds a full replay (``steady_from_s``); from there on nothing the run keeps should grow but its curve and
drop rows. The verdict: ``memory_flat`` when the total RSS (learner and plants) grew by at most
``--bound-mib`` MiB from the first sample of the steady phase to the last (false without a steady phase); the
least-squares slope over it is reported as MiB per hour.
``exited_after_sigint`` says whether the runner exited within 120 s of the SIGINT, ``processes_left`` which
processes of its session were still alive 20 s after that. The runner starts with SIGINT at its default, as a
terminal's foreground job has it, even when the soak itself runs in the background (whose jobs a shell starts
with SIGINT ignored); ``sigint_ignored_in_runner`` reads the runner's disposition from the kernel to confirm it.

    .venv/bin/python experiments/reliability/soak.py --seconds 7200 --out benchmarks/results/soak.json
    .venv/bin/python experiments/reliability/soak.py --seconds 120 --replay-capacity 2000 --out /tmp/soak.json

``benchmarks/summary.py`` gives ``benchmarks/results/soak.json`` a row of ``docs/benchmarks.md``.
``tests/test_soak.py`` (``-m slow``) runs it for ``TORCHRL_MPC_SOAK_SECONDS`` (default 7200) and asserts the
verdicts. Last line: ``memory_flat: B growth_mib: X slope_mib_per_h: Y exited_after_sigint: B``.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "rotation" / "train_async.py"
TINY = ["ablation=guidance_only", "online.frames_per_batch=20", "online.utd=1", "online.actor_every=1",
        "online.batch_size=32", "online.learning_starts=20", "eval.episodes=1", "eval.max_steps=20",
        "schedule.ramp_steps=6000", "schedule.chunk_length=5", "mpc.horizon=2", "mpc.num_samples=4",
        "mpc.num_elites=2", "network.num_cells=[16,16]", "snapshot_steps=[]", "optim.actor_warmup_updates=0",
        "async_learning.frames_per_batch=10", "async_learning.publish_every_updates=20"]
PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE
    except (OSError, IndexError, ValueError):
        return None


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (its plant workers, their helpers)."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents.setdefault(ppid, []).append(int(entry))
    found, todo = [], [pid]
    while todo:
        for child in parents.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def _sigint_ignored(pid: int) -> bool | None:
    """From the kernel's view of the process: bit 1 of ``SigIgn`` is SIGINT (signal 2)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return bool(int(next(line for line in f if line.startswith("SigIgn:")).split()[1], 16) & 0x2)
    except (OSError, StopIteration, ValueError):
        return None


def _tree_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.exists() else 0


def checkpoint_state(out: Path) -> dict:
    store = out / "checkpoint"
    try:
        current = json.loads((store / "CURRENT").read_text())["generation"]
        manifest = json.loads((store / current / "manifest.json").read_text())
    except (OSError, ValueError, KeyError):
        return dict(checkpoint_step=None, generation_bytes=None, replay_bytes=None, records_bytes=None,
                    store_bytes=_tree_bytes(store))
    files = manifest["files"]
    part = lambda prefix: sum(e["bytes"] for name, e in files.items() if name.startswith(prefix))  # noqa: E731
    return dict(checkpoint_step=manifest["meta"]["counters"]["online_steps"],
                generation_bytes=sum(e["bytes"] for e in files.values()), replay_bytes=part("replay/"),
                records_bytes=part("records/"), store_bytes=_tree_bytes(store))


def last_row(out: Path) -> dict:
    try:
        with (out / "evaluations.csv").open() as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return {}
    if not rows:
        return {}
    row = rows[-1]
    return {k: int(float(row[k])) for k in ("online_steps", "updates", "misses_policy", "misses_mpc", "mpc_steps",
                                           "drops") if row.get(k) not in (None, "")}


def slope_mib_per_h(samples: list[dict], key: str, after_s: float) -> float | None:
    pts = [(s["t_s"], s[key]) for s in samples if s["t_s"] >= after_s and s[key] is not None]
    if len(pts) < 3:
        return None
    t, y = np.array(pts, dtype=float).T
    return float(np.polyfit(t / 3600.0, y / 2**20, 1)[0])


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=7200.0, help="wall seconds to run before the SIGINT")
    parser.add_argument("--sample-every", type=float, default=None, help="default: the run / 60, 2 to 30 s")
    parser.add_argument("--warmup-seconds", type=float, default=None, help="default: a quarter of the run")
    parser.add_argument("--bound-mib", type=float, default=64.0, help="allowed RSS growth past the warm-up")
    parser.add_argument("--time-scale", type=float, default=10.0, help="env.time_scale (10: ticks of 10 ms)")
    parser.add_argument("--plants", type=int, default=1)
    parser.add_argument("--replay-capacity", type=int, default=20_000)
    parser.add_argument("--checkpoint-every", type=int, default=6000, help="online steps between checkpoints")
    parser.add_argument("--eval-every", type=int, default=6000, help="online steps between evaluations")
    parser.add_argument("--run-dir", type=Path, default=None, help="default: a temporary directory, removed after")
    parser.add_argument("--out", type=Path, default=None, help="JSON results (default: print only)")
    parser.add_argument("--override", action="append", default=[], help="more hydra overrides for train_async.py")
    args = parser.parse_args(argv)
    sample_every = args.sample_every or min(30.0, max(2.0, args.seconds / 60))
    warmup = args.seconds / 4 if args.warmup_seconds is None else args.warmup_seconds
    tmp = None if args.run_dir else tempfile.TemporaryDirectory(prefix="soak_")
    run_dir = (args.run_dir or Path(tmp.name)).resolve()
    out = run_dir / "online" / "soak"
    overrides = [f"run_dir={run_dir}", "run_name=soak", "resume=false", "env.clock=wall",
                 f"env.time_scale={args.time_scale}", f"async_learning.plants={args.plants}",
                 "online.total_steps=1000000000", f"online.replay_capacity={args.replay_capacity}",
                 f"checkpoint_every_steps={args.checkpoint_every}", f"eval.every_steps={args.eval_every}",
                 *TINY, *args.override]
    log_path = run_dir / "soak.log"
    run_dir.mkdir(parents=True, exist_ok=True)
    samples: list[dict] = []
    # Ctrl-C reaches a terminal's foreground job; a soak started as a background job (`nohup soak.py &`) has SIGINT
    # ignored and would pass that on, and the SIGINT at the end would never reach the runner. With Python's own
    # handler here, the runner starts with SIGINT at its default (an exec resets handled signals; it keeps ignored
    # ones), and the soak itself stops on Ctrl-C.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with log_path.open("w") as log:
        # Unbuffered: the runner's own lines (the stop after Ctrl-C, the checkpoint) reach the log as they happen,
        # so a run killed after the 120 s shows how far its stop got.
        proc = subprocess.Popen([sys.executable, str(SCRIPT), *overrides], cwd=SCRIPT.parent, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        t0 = time.monotonic()
        try:
            while proc.poll() is None and (t := time.monotonic() - t0) < args.seconds:
                children = descendants(proc.pid)
                learner = _rss(proc.pid)
                plants = sum(r for r in (_rss(c) for c in children) if r is not None)
                samples.append(dict(t_s=round(t, 1), learner_rss_bytes=learner, plants_rss_bytes=plants,
                                    total_rss_bytes=None if learner is None else learner + plants,
                                    processes=1 + len(children), **checkpoint_state(out), **last_row(out)))
                time.sleep(max(0.0, sample_every - (time.monotonic() - t0 - t)))
            died_early = proc.poll() is not None
            sigint_ignored = _sigint_ignored(proc.pid)
            if not died_early:
                os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the runner and its plant workers
            t_stop = time.monotonic()
            try:
                proc.wait(timeout=120)
                exited = not died_early
            except subprocess.TimeoutExpired:
                exited = False
            exit_s = time.monotonic() - t_stop
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    deadline = time.monotonic() + 20  # the plant workers and multiprocessing's resource tracker go too
    while (left := [int(p) for p in subprocess.run(["pgrep", "-s", str(proc.pid)], capture_output=True,
                                                   text=True).stdout.split()]) and time.monotonic() < deadline:
        time.sleep(0.5)
    # The steady phase: past the warm-up and once a committed checkpoint holds a full replay.
    full = [s["t_s"] for s in samples if (s["checkpoint_step"] or 0) >= args.replay_capacity]
    steady_from = max(warmup, full[0]) if full else None
    past = [s for s in samples if steady_from is not None and s["t_s"] >= steady_from
            and s["total_rss_bytes"] is not None]
    growth = (past[-1]["total_rss_bytes"] - past[0]["total_rss_bytes"]) / 2**20 if len(past) >= 2 else None
    span = lambda key: (dict(min=min(v), max=max(v)) if (v := [s[key] for s in past if s[key] is not None])  # noqa: E731
                        else None)
    final = checkpoint_state(out)
    result = dict(
        what="train_async.py (guidance_only, tiny sizes, wall clock) run for --seconds, then SIGINT to its group",
        seconds=args.seconds, sample_every_s=sample_every, warmup_s=warmup, bound_mib=args.bound_mib,
        time_scale=args.time_scale, plants=args.plants, replay_capacity=args.replay_capacity,
        checkpoint_every=args.checkpoint_every, eval_every=args.eval_every, overrides=overrides,
        died_before_the_end=died_early, returncode=proc.returncode, sigint_ignored_in_runner=sigint_ignored,
        exited_after_sigint=exited,
        exit_after_sigint_s=round(exit_s, 1), processes_left=left,
        rss_growth_steady_mib=growth, memory_flat=growth is not None and growth <= args.bound_mib,
        steady_from_s=steady_from,
        total_rss_slope_mib_per_h=slope_mib_per_h(past, "total_rss_bytes", 0.0),
        learner_rss_slope_mib_per_h=slope_mib_per_h(past, "learner_rss_bytes", 0.0),
        generation_bytes_steady=span("generation_bytes"), replay_bytes_steady=span("replay_bytes"),
        records_bytes_steady=span("records_bytes"),
        final_checkpoint=final, final_row=last_row(out), samples=samples,
        cpu_count=os.cpu_count(), load_average_end=os.getloadavg(), date=time.strftime("%Y-%m-%d %H:%M:%S"),
        committed_on_sigint="checkpoint committed" in log_path.read_text(),  # the runner's line after a Ctrl-C
        log_tail=log_path.read_text()[-3000:],
        # the runner's own lines (warnings, the stop after Ctrl-C, the checkpoint), the progress bar left out
        runner_lines=[line[line.index("AsyncRunner:"):].strip() for line in
                      log_path.read_text().replace("\r", "\n").splitlines() if "AsyncRunner:" in line][-20:],
    )
    if tmp is not None:
        tmp.cleanup()
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
    print(f"memory_flat: {result['memory_flat']} growth_mib: {fmt(growth)} slope_mib_per_h: "
          f"{fmt(result['total_rss_slope_mib_per_h'])} exited_after_sigint: {exited}")
    return result


if __name__ == "__main__":
    main()
