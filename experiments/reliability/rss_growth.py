"""How fast does the lockstep online stage's resident memory grow per step, and how much of it is the replay?

Runs ``examples/rotation/train_online.py`` in this process (ablation ``guidance_only``: no MPC dataset or
pretraining needed; tiny networks and MPC) for ``--steps`` online steps, samples the process's RSS every
``--every`` steps (after a ``gc.collect()``), and writes the samples and two least-squares slopes (bytes per
online step) to JSON:

- ``slope_bytes_per_step``: over the samples past ``--warmup`` steps;
- ``slope_after_replay_full_bytes_per_step``: over the samples past the online replay's capacity
  (``--replay-capacity``, when below ``--steps``), where the replay's rows no longer grow: what is left is
  what the run keeps per step beyond its replay, i.e. a leak unless it is bounded.

The replay's own share is stated too: ``replay_row_bytes`` is the bytes one stored row occupies in the
online buffer's storage (every stored key, summed), the growth a filling replay is expected to show.

    .venv/bin/python experiments/reliability/rss_growth.py --steps 4000 --every 200 --out /tmp/rss.json
    .venv/bin/python experiments/reliability/rss_growth.py --steps 4000 --replay-capacity 1000 --tracemalloc

``--tracemalloc`` also prints the 15 source lines whose Python allocations grew most between the first
sample past the warm-up and the last (tensors' storage is not traced by it; RSS is).

``--synthetic`` isolates the replay and its checkpoints (minutes for tens of thousands of rows, where the
real loop takes hours on a small machine): rows of the rotation task's layout are written 20 at a time
into the learner's kind of online replay and committed as checkpoint generations every
``--checkpoint-every`` rows (0: never), with :func:`~torchrl_mpc.runtime.configure_cpu_learner`'s malloc
settings as the runners use them (``--no-tune-malloc``: glibc's defaults). ``--all-at-once`` makes every
chunk's copy before the save, as checkpoints did before they made one chunk at a time:

    .venv/bin/python experiments/reliability/rss_growth.py --synthetic --steps 40000 --warmup 16400
    .venv/bin/python experiments/reliability/rss_growth.py --synthetic --steps 40000 --warmup 16400 --all-at-once

Last line: ``slope_bytes_per_step: X after_replay_full: Y replay_row_bytes: Z``.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import runpy
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "examples" / "rotation" / "train_online.py"
TINY = ["ablation=guidance_only", "online.frames_per_batch=20", "online.utd=1", "online.actor_every=1",
        "online.batch_size=32", "online.learning_starts=20", "eval.episodes=1", "eval.max_steps=20",
        "schedule.ramp_steps=600", "schedule.chunk_length=5", "mpc.horizon=2", "mpc.num_samples=4",
        "mpc.num_elites=2", "network.num_cells=[16,16]", "snapshot_steps=[]", "optim.actor_warmup_updates=0"]


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def slope(samples: list[dict], after: int) -> float | None:
    """Least-squares bytes per step over the samples at or past ``after`` steps (None: fewer than 3)."""
    pts = [(s["online_steps"], s["rss_bytes"]) for s in samples if s["online_steps"] >= after]
    if len(pts) < 3:
        return None
    x, y = np.array(pts, dtype=float).T
    return float(np.polyfit(x, y, 1)[0])


def replay_row_bytes(replay) -> int | None:
    """Bytes per row of the online buffer's storage (every stored leaf's element size times its row width)."""
    storage = getattr(replay.online_buffer, "_storage", None)
    data = getattr(storage, "_storage", None)
    if data is None:
        return None
    return int(sum(t[0].numel() * t.element_size() for t in data.values(True, True)))


def synthetic(args) -> tuple[list[dict], int | None]:
    """Rows into an online replay, a checkpoint generation every ``--checkpoint-every`` rows; RSS samples."""
    import torch
    from tensordict import TensorDict

    from torchrl_mpc.data import MixedReplayBuffer
    from torchrl_mpc.persistence import CheckpointStore, DeferredPayload, buffer_payload
    from torchrl_mpc.runtime import configure_cpu_learner

    if not args.no_tune_malloc:
        configure_cpu_learner()
    replay = MixedReplayBuffer(None, offline_ratio=0.0, online_capacity=args.replay_capacity)
    g = torch.Generator().manual_seed(0)

    def rows(n):  # the rotation task's stored layout: 60 observations, 16 actions
        return TensorDict({"observation": torch.randn(n, 60, generator=g), "action": torch.randn(n, 16, generator=g),
                           "episode_id": torch.zeros(n, dtype=torch.int64), "controller": torch.zeros(n, dtype=torch.int64),
                           "next": {"observation": torch.randn(n, 60, generator=g), "action": torch.randn(n, 16, generator=g),
                                    "reward": torch.randn(n, 1, generator=g), "done": torch.zeros(n, 1, dtype=torch.bool),
                                    "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])

    samples = []
    with tempfile.TemporaryDirectory(prefix="rss_synthetic_") as tmp:
        store = CheckpointStore(Path(tmp) / "checkpoint")
        t0 = time.perf_counter()
        for steps in range(20, args.steps + 1, 20):
            replay.extend(rows(20))
            if args.checkpoint_every and steps % args.checkpoint_every == 0:
                files, meta = buffer_payload(replay.online_buffer, "replay/online")
                if args.all_at_once:
                    files = {k: v.make() if isinstance(v, DeferredPayload) else v for k, v in files.items()}
                store.save(files, meta=dict(replay=meta))
                del files
            if steps % args.every == 0:
                gc.collect()
                samples.append(dict(online_steps=steps, rss_bytes=rss_bytes(), replay_rows=len(replay.online_buffer),
                                    wall_s=round(time.perf_counter() - t0, 2)))
    return samples, replay_row_bytes(replay)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--every", type=int, default=200, help="sample RSS every this many steps")
    parser.add_argument("--warmup", type=int, default=600, help="fit the slope past this many steps")
    parser.add_argument("--replay-capacity", type=int, default=1_000_000)
    parser.add_argument("--eval-every", type=int, default=400)
    parser.add_argument("--checkpoint-every", type=int, default=400)
    parser.add_argument("--run-dir", type=Path, default=None, help="default: a temporary directory, removed after")
    parser.add_argument("--out", type=Path, default=None, help="JSON results (default: print only)")
    parser.add_argument("--tracemalloc", action="store_true")
    parser.add_argument("--override", action="append", default=[], help="more hydra overrides for train_online.py")
    parser.add_argument("--synthetic", action="store_true", help="the replay and its checkpoints alone (see above)")
    parser.add_argument("--no-tune-malloc", action="store_true", help="--synthetic: glibc's malloc defaults")
    parser.add_argument("--all-at-once", action="store_true", help="--synthetic: every chunk's copy before the save")
    args = parser.parse_args(argv)
    if args.every % 20 or args.steps % 20 or args.checkpoint_every % 20:
        parser.error("--steps, --every and --checkpoint-every must be multiples of the batch (20 steps)")
    if args.synthetic:
        return finish(args, *synthetic(args), overrides=[], top=[], rss0=None, t0=None,
                      what="replay rows and checkpoint generations alone (--synthetic), RSS every --every rows")

    from torchrl_mpc.trainers import online_run

    samples: list[dict] = []
    state: dict = {}
    record = online_run.OnlineRun.record

    def sampled_record(self, batch):
        out = record(self, batch)
        steps = self.learner.counters["online_steps"]
        if steps % args.every == 0:
            gc.collect()
            samples.append(dict(online_steps=steps, rss_bytes=rss_bytes(), wall_s=round(time.perf_counter() - t0, 2),
                                replay_rows=len(self.learner.replay.online_buffer)))
            state.setdefault("row_bytes", replay_row_bytes(self.learner.replay))
            if args.tracemalloc and steps >= args.warmup and "first" not in state:
                state["first"] = tracemalloc.take_snapshot()
        return out

    online_run.OnlineRun.record = sampled_record
    tmp = None if args.run_dir else tempfile.TemporaryDirectory(prefix="rss_growth_")
    run_dir = args.run_dir or Path(tmp.name)
    overrides = [f"run_dir={run_dir}", "run_name=rss", "resume=false", f"online.total_steps={args.steps}",
                 f"online.replay_capacity={args.replay_capacity}", f"eval.every_steps={args.eval_every}",
                 f"checkpoint_every_steps={args.checkpoint_every}", *TINY, *args.override]
    if args.tracemalloc:
        tracemalloc.start(8)
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    argv0, path0 = sys.argv, list(sys.path)
    sys.argv, sys.path[:0] = [str(SCRIPT), *overrides], [str(SCRIPT.parent)]
    try:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    except SystemExit as done:
        if done.code not in (0, None):
            raise
    finally:
        sys.argv, sys.path[:] = argv0, path0
        online_run.OnlineRun.record = record
    top = []
    if args.tracemalloc and "first" in state:
        diff = tracemalloc.take_snapshot().compare_to(state["first"], "traceback")
        for stat in diff[:15]:
            frames = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in stat.traceback[:4])
            top.append(dict(size_diff_bytes=stat.size_diff, count_diff=stat.count_diff, where=frames))
            print(f"{stat.size_diff / 1024:+9.1f} KiB {stat.count_diff:+7d} blocks  {frames}")
    if tmp is not None:
        tmp.cleanup()
    return finish(args, samples, state.get("row_bytes"), overrides=overrides, top=top, rss0=rss0, t0=t0,
                  what="RSS of train_online.py (lockstep, guidance_only, tiny sizes) sampled every --every online steps")


def finish(args, samples, row_bytes, *, overrides, top, rss0, t0, what) -> dict:
    full_at = args.replay_capacity if args.replay_capacity < args.steps else None
    result = dict(
        what=what, synthetic=args.synthetic, tune_malloc=not args.no_tune_malloc, all_at_once=args.all_at_once,
        steps=args.steps, every=args.every, warmup=args.warmup, replay_capacity=args.replay_capacity,
        eval_every=None if args.synthetic else args.eval_every, checkpoint_every=args.checkpoint_every,
        overrides=overrides, rss_before_bytes=rss0, rss_end_bytes=samples[-1]["rss_bytes"] if samples else None,
        slope_bytes_per_step=slope(samples, args.warmup),
        slope_after_replay_full_bytes_per_step=slope(samples, max(full_at, args.warmup)) if full_at else None,
        replay_row_bytes=row_bytes, tracemalloc_top=top, samples=samples,
        wall_s=None if t0 is None else round(time.perf_counter() - t0, 1), cpu_count=os.cpu_count(),
        load_average=os.getloadavg(), date=time.strftime("%Y-%m-%d %H:%M:%S"),
    )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    fmt = lambda v: "n/a" if v is None else f"{v:.0f}"  # noqa: E731
    print(f"slope_bytes_per_step: {fmt(result['slope_bytes_per_step'])} after_replay_full: "
          f"{fmt(result['slope_after_replay_full_bytes_per_step'])} replay_row_bytes: {fmt(result['replay_row_bytes'])}")
    return result


if __name__ == "__main__":
    main()
