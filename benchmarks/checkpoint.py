"""Size and write time of one online-training checkpoint at 10k and 100k online rows.

A checkpoint is one :class:`torchrl_mpc.persistence.CheckpointStore` generation: the learner (actor, 10 critics,
targets, temperature, three Adam states; paper sizes) and the online replay's filled rows in 8192-row
chunks. The first checkpoint at a given size and every later one (measured after one checkpoint
interval of new rows, ``--interval``, 600 by default as in ``config/train.yaml``) write every file: a
generation shares no inode with the previous one, its fallback (a damaged file would damage both). A
steady checkpoint also verifies the previous generation's hashes before pruning the one before it.

The baseline, measured in the same run on the same disk, is what the runner did before: TorchRL's
``ReplayBuffer.dumps`` of the online buffer at its configured capacity (1M rows, the paper's) plus a
``torch.save`` of the learner.

    python benchmarks/checkpoint.py            # writes benchmarks/results/checkpoint.json
    python benchmarks/checkpoint.py --quick    # small sizes, for smoke tests

Last line: ``checkpoint_mb: X write_s: Y`` (100k rows, steady state: the generation's size and the time
to commit it). ``steady_cpu_s`` is the process's CPU time for the same commit (less sensitive than the wall
time to other work on the machine; ``load_average_1min`` says how busy it was).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_mpc.persistence import CheckpointStore, buffer_payload, learner_state
from torchrl_mpc.modules import make_actor, make_critic
from torchrl_mpc.objectives import EnsembleSACLoss

OBS_DIM, ACT_DIM = 60, 16


def transitions(n: int, start: int = 0) -> TensorDict:
    """Rows with the online buffer's keys and dtypes (examples/rotation/utils.py TRANSITION_KEYS)."""
    g = torch.Generator().manual_seed(start)
    f = lambda *s: torch.randn(n, *s, generator=g)  # noqa: E731
    b = lambda: torch.zeros(n, 1, dtype=torch.bool)  # noqa: E731
    i = lambda: torch.arange(start, start + n, dtype=torch.int64)  # noqa: E731
    return TensorDict({
        "observation": f(OBS_DIM), "action": f(ACT_DIM), "controller": i(), "episode_id": i(),
        "episode_return": f(), "next_action_valid": b().squeeze(-1),
        "next": {"observation": f(OBS_DIM), "reward": f(1), "done": b(), "terminated": b(), "truncated": b(),
                 "action": f(ACT_DIM)},
    }, [n])


def learner_components() -> dict:
    actor = make_actor(OBS_DIM, ACT_DIM, num_cells=(256, 256))
    loss = EnsembleSACLoss(actor, make_critic(OBS_DIM, ACT_DIM, num_cells=(256, 256), ensemble_size=10))
    optims = dict(actor=torch.optim.Adam(loss.actor_network_params.values(True, True), lr=3e-4),
                  critic=torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=3e-5),
                  alpha=torch.optim.Adam([loss.log_alpha], lr=1e-4))
    for opt in optims.values():  # give every Adam its moment buffers, as in a running learner
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.zeros_like(p)
        opt.step()
    return dict(actor=actor, sac_loss=loss, **{f"optim_{k}": v for k, v in optims.items()})


def tree_mb(path: Path, only_new: bool = False) -> float:
    """MB of the files under ``path`` (``only_new``: not hard-linked from another generation)."""
    files = [p for p in path.rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files if not only_new or p.stat().st_nlink == 1) / 2**20


def disk_mb(path: Path) -> float:
    """MB the files under ``path`` take on disk, each inode counted once (the store's footprint)."""
    inodes = {p.stat().st_ino: p.stat().st_size for p in path.rglob("*") if p.is_file()}
    return sum(inodes.values()) / 2**20


def measure(rows: int, interval: int, repeats: int, root: Path, components: dict) -> dict:
    rb = ReplayBuffer(storage=LazyTensorStorage(1_000_000))
    rb.extend(transitions(rows))
    store = CheckpointStore(root / f"ckpt_{rows}")

    def commit() -> tuple[float, float, Path]:
        t0, c0 = time.perf_counter(), time.process_time()
        files, meta = buffer_payload(rb, "replay/online")
        files["learner.pt"] = learner_state(**components, counters=dict(online_steps=len(rb)))
        gen = store.save(files, meta=dict(replay=meta))
        return time.perf_counter() - t0, time.process_time() - c0, gen.path

    first_s, _, first = commit()
    result = dict(rows=rows, first_write_s=first_s, generation_mb=tree_mb(first))
    steady = []
    for k in range(repeats):
        rb.extend(transitions(interval, start=rows + k * interval))
        seconds, cpu_seconds, gen = commit()
        steady.append(dict(write_s=seconds, cpu_s=cpu_seconds, generation_mb=tree_mb(gen),
                           written_mb=tree_mb(gen, only_new=True), store_mb=disk_mb(store.root)))
    result.update(steady_write_s=statistics.median(s["write_s"] for s in steady),
                  steady_cpu_s=statistics.median(s["cpu_s"] for s in steady),
                  steady_generation_mb=statistics.median(s["generation_mb"] for s in steady),
                  steady_written_mb=statistics.median(s["written_mb"] for s in steady),
                  steady_store_mb=statistics.median(s["store_mb"] for s in steady))

    # Before: TorchRL's dump of the online buffer at its capacity, plus the learner file.
    t0 = time.perf_counter()
    rb.dumps(root / f"torchrl_dump_{rows}")
    torch.save(learner_state(**components), root / f"learner_{rows}.pt")
    result["baseline_write_s"] = time.perf_counter() - t0
    result["baseline_mb"] = tree_mb(root / f"torchrl_dump_{rows}") + (root / f"learner_{rows}.pt").stat().st_size / 2**20
    shutil.rmtree(root / f"torchrl_dump_{rows}")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1k and 5k rows, one repeat (smoke test)")
    parser.add_argument("--interval", type=int, default=600, help="online rows between two checkpoints")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dir", default=None, help="where to write (default: a temp dir; the disk matters)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "checkpoint.json"))
    args = parser.parse_args()
    sizes = (1_000, 5_000) if args.quick else (10_000, 100_000)
    repeats = 1 if args.quick else args.repeats
    torch.manual_seed(0)
    components = learner_components()
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        results = [measure(n, args.interval, repeats, Path(tmp), components) for n in sizes]
    for r in results:
        print(f"{r['rows']:>7} rows: generation {r['steady_generation_mb']:.1f} MB, {r['steady_written_mb']:.1f} MB "
              f"written, {r['steady_store_mb']:.1f} MB on disk with the fallback, {r['steady_write_s']:.3f} s per "
              f"checkpoint ({r['steady_cpu_s']:.3f} s CPU; first {r['first_write_s']:.3f} s); before: "
              f"{r['baseline_mb']:.0f} MB, {r['baseline_write_s']:.2f} s")
    if not args.quick:
        payload = dict(results=results, interval_rows=args.interval, repeats=repeats, machine=platform.platform(),
                       cpus=os.cpu_count(), load_average_1min=os.getloadavg()[0], torch=torch.__version__,
                       python=sys.version.split()[0])
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(payload, indent=2) + "\n")
    last = results[-1]
    print(f"checkpoint_mb: {last['steady_generation_mb']:.1f} write_s: {last['steady_write_s']:.3f}")


if __name__ == "__main__":
    main()
