"""Fault injection: kills at random points and inside checkpoint writes, damaged and crafted files, two processes.

A hostile but careful user's checks, at tiny sizes: every interrupted run must resume to exactly the
parameters, replay rows and counters of an uninterrupted one; every damaged file must be caught and
named; no file read back may run code; a second process on a run must be refused.

experiments/reliability/README.md maps each case of the hostile user's list (kills, damaged and crafted
files, NaN/inf, the lock, a full disk, bad settings, the failures found) to the test that covers it, here or
in the other test files.
"""
import csv
import functools
import io
import json
import os
import pickle
import random
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from torchrl_mpc.persistence import (
    CheckpointError,
    CheckpointStore,
    DeferredPayload,
    DropLog,
    InsufficientDiskSpace,
    MetricsTable,
    NonFiniteError,
    RunLock,
    buffer_payload,
    load_buffer,
    load_learner_file,
    read_json,
    restore_buffer,
    save_buffer,
)
from torchrl_mpc.persistence.generations import _sha256
from torchrl_mpc.trainers.stop_signals import restore_default_sigint

ROOT = Path(__file__).parents[1]
EXAMPLES = ROOT / "examples" / "rotation"
RUNNER = Path(__file__).parent / "fault_runner.py"
TINY = [
    "online.frames_per_batch=20", "online.utd=1", "online.actor_every=1", "online.batch_size=32",
    "online.learning_starts=20", "eval.every_steps=40", "eval.episodes=1", "eval.max_steps=5",
    "schedule.ramp_steps=60", "schedule.chunk_length=5", "checkpoint_every_steps=20", "mpc.horizon=2",
    "mpc.num_samples=4", "mpc.num_elites=2", "network.num_cells=[16,16]", "snapshot_steps=[]",
]
TOTAL = 100  # checkpoints at 0 and every 20 steps: learner, curve and drop rows, replay chunks, manifest, CURRENT


def stage(script, *args, check=True, runner=(), timeout=600):
    proc = subprocess.run([sys.executable, *runner, str(EXAMPLES / script), *args], cwd=EXAMPLES,
                          capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def train(run_dir, name, *extra, total=TOTAL, check=True, runner=()):
    return stage("train_online.py", f"run_dir={run_dir}", f"run_name={name}", f"online.total_steps={total}", *TINY,
                 *extra, check=check, runner=runner)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny MPC dataset, a pretrained learner and one uninterrupted reference run."""
    run_dir = tmp_path_factory.mktemp("reliability")
    stage("collect_mpc_data.py", f"run_dir={run_dir}", "collect.num_trajectories=1", "collect.max_attempts=3")
    stage("pretrain.py", f"run_dir={run_dir}", "pretrain.bc_steps=10", "pretrain.sarsa_steps=10",
          "pretrain.batch_size=32", "network.num_cells=[16,16]")
    train(run_dir, "reference")
    return run_dir


def final_state(run_dir, name):
    """Learner, counters and online replay rows of a run's last checkpoint."""
    gen = CheckpointStore(Path(run_dir) / "online" / name / "checkpoint").load()
    learner = gen.load("learner.pt")
    rows = ReplayBuffer(storage=LazyTensorStorage(1_000_000))
    restore_buffer(rows, gen, "replay/online", gen.meta["replay"])
    return learner, rows


def flat(obj, prefix=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from flat(v, f"{prefix}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from flat(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def assert_same_run(run_dir, name, reference="reference"):
    (mine, my_rows), (ref, ref_rows) = final_state(run_dir, name), final_state(run_dir, reference)
    mine, ref = dict(flat(mine)), dict(flat(ref))
    assert mine.keys() == ref.keys()
    differ = [k for k in ref if k not in (".counters.wall_s", ".rng.numpy", ".rng.python")
              and not (torch.equal(mine[k], ref[k]) if isinstance(ref[k], torch.Tensor) else mine[k] == ref[k])]
    assert not differ, f"{name} differs from the uninterrupted run in {differ[:8]}"
    assert len(my_rows) == len(ref_rows) == TOTAL
    assert (my_rows[:TOTAL] == ref_rows[:TOTAL]).all()
    curve = lambda n: [(r["online_steps"], r["success_rate"], r["updates"], r["eval_return"])  # noqa: E731
                       for r in csv.DictReader((Path(run_dir) / "online" / n / "evaluations.csv").open())]
    assert curve(name) == curve(reference)  # one row per evaluation: none lost, none duplicated
    drop_rows = lambda n, log: (Path(run_dir) / "online" / n / log).read_text().splitlines()  # noqa: E731
    for log in ("drops.csv", "eval_drops.csv"):  # the same drop rows, training's and the evaluations'
        assert drop_rows(name, log) == drop_rows(reference, log), log
    assert not list((Path(run_dir) / "online" / name / "checkpoint").glob(".tmp-*"))


def resume_until_done(run_dir, name):
    for _ in range(3):
        proc = train(run_dir, name, check=False)
        if proc.returncode == 0:
            return proc
    raise AssertionError(proc.stderr[-3000:])


# -- kill -9 inside checkpoint writes and at random moments -----------------------------------------
# One kill point of each kind in the default run; the other seeds' kill points with -m slow (CI's time budget).
@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)])
def test_kill_inside_a_checkpoint_write_then_resume_is_exact(run_dir, seed):
    kill_at = random.Random(seed).randint(1, 3 + 4 * (TOTAL // 20) - 1)
    proc = train(run_dir, f"write_kill{seed}", check=False, runner=(str(RUNNER), "--kill-at-write", str(kill_at)))
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    resume_until_done(run_dir, f"write_kill{seed}")
    assert_same_run(run_dir, f"write_kill{seed}")


@pytest.mark.slow
@pytest.mark.parametrize("name, nth", [("chunk-", 1), ("learner.pt", 3), ("evaluations.csv", 2), ("manifest.json", 4),
                                       ("CURRENT", 5)])
def test_kill_inside_each_kind_of_generation_write_then_resume_is_exact(run_dir, name, nth):
    # One kill per kind of file a generation holds: a replay chunk, the learner, a curve's rows, the manifest
    # and the CURRENT pointer (the commit point), each half written and fsynced when the power goes.
    run = f"file_kill_{name.strip('-.')}"
    proc = train(run_dir, run, check=False, runner=(str(RUNNER), "--kill-at-file", name, str(nth)))
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    resume_until_done(run_dir, run)
    assert_same_run(run_dir, run)


@pytest.mark.parametrize("seed", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_kill_at_a_random_moment_then_resume_is_exact(run_dir, seed):
    name = f"random_kill{seed}"
    cmd = [sys.executable, str(EXAMPLES / "train_online.py"), f"run_dir={run_dir}", f"run_name={name}",
           f"online.total_steps={TOTAL}", *TINY]
    proc = subprocess.Popen(cmd, cwd=EXAMPLES, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out = Path(run_dir) / "online" / name / "checkpoint"
    deadline = time.time() + 120
    while not (out / "CURRENT").exists() and time.time() < deadline:  # past start-up: inside the run
        time.sleep(0.05)
    time.sleep(random.Random(seed).uniform(0.0, 1.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    resume_until_done(run_dir, name)
    assert_same_run(run_dir, name)


PRETRAIN = ["pretrain.bc_steps=10", "pretrain.sarsa_steps=10", "pretrain.batch_size=32", "network.num_cells=[16,16]",
            "pretrain.checkpoint_every=5"]


def test_a_pretraining_killed_inside_a_checkpoint_resumes_to_the_same_learner(run_dir):
    # Killed inside the third checkpoint's commit (step 15, in the Soft-SARSA phase): the rerun goes on from step 10.
    args = [f"run_dir={run_dir}", *PRETRAIN]
    stage("pretrain.py", *args, "pretrain_dir=pretrain_uninterrupted")
    killed = stage("pretrain.py", *args, "pretrain_dir=pretrain_killed", runner=(str(RUNNER),
                   "--kill-at-file", "CURRENT", "3"), check=False)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert not (Path(run_dir) / "pretrain_killed" / "learner.pt").exists()
    changed = stage("pretrain.py", *args, "pretrain_dir=pretrain_killed", "pretrain.sarsa_lr=1e-3", check=False)
    assert changed.returncode != 0, changed.stderr[-2000:]  # another pretraining's steps are not resumed
    assert "written with pretrain.sarsa_lr=3e-05, this run has pretrain.sarsa_lr=0.001" in changed.stderr, changed.stderr[-2000:]
    resumed = stage("pretrain.py", *args, "pretrain_dir=pretrain_killed")
    assert "pretraining resumed at step 10 of 20" in resumed.stdout, resumed.stdout[-2000:]
    load = lambda name: dict(flat(torch.load(Path(run_dir) / name / "learner.pt", weights_only=True)))  # noqa: E731
    mine, ref = load("pretrain_killed"), load("pretrain_uninterrupted")
    assert mine.keys() == ref.keys()
    differ = [k for k in ref if not (torch.equal(mine[k], ref[k]) if isinstance(ref[k], torch.Tensor)
                                     else mine[k] == ref[k])]
    assert not differ, f"the resumed pretraining differs from the uninterrupted one in {differ[:8]}"
    assert not (Path(run_dir) / "pretrain_killed" / "checkpoint").exists()  # done: only learner.pt is kept


def test_a_collection_killed_inside_a_write_resumes_without_splitting_an_episode(tmp_path):
    args = [f"run_dir={tmp_path}", "collect.num_trajectories=2", "collect.max_attempts=4", "mpc.horizon=2",
            "mpc.num_samples=4", "mpc.num_elites=2"]
    # Each attempt commits the buffer and the progress in one generation (chunk, manifest, CURRENT):
    # write 5 is the second attempt's manifest.
    proc = stage("collect_mpc_data.py", *args, check=False, runner=(str(RUNNER), "--kill-at-write", "5"))
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    stage("collect_mpc_data.py", *args)
    rows = ReplayBuffer(storage=LazyTensorStorage(10_000))
    progress = load_buffer(rows, tmp_path / "mpc_data" / "dataset")["progress"]
    ids = rows[: len(rows)]["episode_id"]
    kept = [a for a in progress["attempts"] if a["success"]]
    assert progress["kept"] == len(kept) == 2 and ids.unique().tolist() == [0, 1]
    assert [int((ids == k).sum()) for k in (0, 1)] == [a["steps"] for a in kept]  # no episode split or doubled
    assert json.loads((tmp_path / "mpc_data" / "summary.json").read_text())["transitions"] == len(rows)


def test_a_damaged_current_generation_falls_back_to_the_previous_one(run_dir):
    train(run_dir, "damaged", total=60)
    store = Path(run_dir) / "online" / "damaged" / "checkpoint"
    current = json.loads((store / "CURRENT").read_text())["generation"]
    learner = store / current / "learner.pt"
    learner.write_bytes(learner.read_bytes()[:1000])  # truncated on disk
    proc = resume_until_done(run_dir, "damaged")
    assert "using the previous generation" in proc.stderr and "does not match its manifest" in proc.stderr
    assert_same_run(run_dir, "damaged")


ASYNC = [a for a in TINY if not a.startswith(("checkpoint_every_steps", "eval.every_steps"))] + [
    "checkpoint_every_steps=40", "eval.every_steps=200", "env.clock=wall", "env.time_scale=10",
    "async_learning.frames_per_batch=10", "async_learning.publish_every_updates=2"]


def _committed_steps(out: Path) -> int:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return CheckpointStore(out / "checkpoint").load().meta["counters"]["online_steps"]
    except (FileNotFoundError, CheckpointError, KeyError):
        return 0  # none yet, or one being written


@pytest.mark.parametrize("signal_to, name", [pytest.param("process", "SIGINT", marks=pytest.mark.slow),
                                             ("group", "SIGINT"), ("process", "SIGTERM"),
                                             pytest.param("group", "SIGTERM", marks=pytest.mark.slow)])
def test_ctrl_c_or_sigterm_stops_the_async_runner_which_commits_and_exits(run_dir, signal_to, name):
    signum = getattr(signal, name)
    # "group": what a terminal's Ctrl-C does (SIGINT to the runner and its plant workers at once). SIGTERM to the
    # runner: `kill`; to the group: systemd's default stop (every process of the unit).
    name = f"stop_{signal_to}_{signum.name}"
    out = Path(run_dir) / "online" / name
    proc = subprocess.Popen([sys.executable, str(EXAMPLES / "train_async.py"), f"run_dir={run_dir}",
                             f"run_name={name}", "online.total_steps=100000", *ASYNC], cwd=EXAMPLES,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            preexec_fn=restore_default_sigint)
    try:
        deadline = time.time() + 180
        while _committed_steps(out) == 0 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.2)  # a checkpoint past step 0: the plants stream and the learner learns
        time.sleep(1.0)
        assert proc.poll() is None, proc.communicate()[0][-3000:]
        (os.killpg(proc.pid, signum) if signal_to == "group" else proc.send_signal(signum))
        output, _ = proc.communicate(timeout=120)  # it exits: no hang in the weight-sync scheme's __del__
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            raise AssertionError(f"train_async.py did not exit within 120 s of {signum.name} ({signal_to})")
    assert proc.returncode != 0, output[-3000:]  # interrupted: not a success
    stopped = "KeyboardInterrupt" if signum == signal.SIGINT else "StopRequested: SIGTERM received"
    assert f"stopping the plants after {stopped}" in output and "checkpoint committed" in output, output[-3000:]
    generation = CheckpointStore(out / "checkpoint").load()
    assert generation.meta["replay"]["length"] == generation.meta["counters"]["online_steps"] > 0
    with RunLock(out):  # released
        pass
    deadline = time.time() + 20  # the plant workers (and multiprocessing's resource tracker) go too
    while (leftover := subprocess.run(["pgrep", "-a", "-s", str(proc.pid)], capture_output=True, text=True).stdout
           .strip()) and time.time() < deadline:
        time.sleep(0.5)
    assert not leftover, f"processes of the run's session still alive 20 s after it exited: {leftover}"


# -- damaged and crafted files ------------------------------------------------------------------
class Payload:
    """A pickle that runs a shell command when unpickled by plain ``pickle.load`` / ``torch.load``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def crafted_bytes(marker, valid=None):
    buf = io.BytesIO()
    torch.save({"payload": Payload(marker), **(valid or {})}, buf)
    return buf.getvalue()


def forge(store: Path, name: str, data: bytes) -> None:
    """Replace a generation file and update its manifest and CURRENT consistently (a careful attacker)."""
    gen = store / json.loads((store / "CURRENT").read_text())["generation"]
    (gen / name).write_bytes(data)
    manifest = json.loads((gen / "manifest.json").read_text())
    manifest["files"][name] = dict(bytes=len(data), sha256=_sha256(data))
    raw = json.dumps(manifest).encode()
    (gen / "manifest.json").write_bytes(raw)
    (store / "CURRENT").write_text(json.dumps(dict(generation=gen.name, manifest_sha256=_sha256(raw))))


def _buffer(n=10):
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(TensorDict({"obs": torch.arange(float(n)), "next": {"r": torch.ones(n)}}, [n]))
    return rb


def printed_chain(err: BaseException) -> str:
    """Every message a traceback of ``err`` prints: its own and its causes' and contexts'."""
    messages = []
    while err is not None:
        messages.append(str(err))
        err = err.__cause__ or (None if err.__suppress_context__ else err.__context__)
    return "\n".join(messages)


def test_crafted_payloads_are_refused_and_run_nothing(tmp_path):
    marker = tmp_path / "pwned"
    # a single learner file (pretrained learner, snapshot, PPO checkpoint)
    (tmp_path / "learner.pt").write_bytes(crafted_bytes(marker))
    with pytest.raises(CheckpointError, match="learner.pt"):
        load_learner_file(tmp_path / "learner.pt")
    # a checkpoint generation's learner and a replay / dataset chunk, with consistent hashes
    save_buffer(_buffer(), tmp_path / "dataset")
    forge(tmp_path / "dataset", "buffer/chunk-00000.pt", crafted_bytes(marker, {"obs": torch.zeros(10)}))
    with pytest.raises(CheckpointError, match="chunk-00000.pt"):
        load_buffer(ReplayBuffer(storage=LazyTensorStorage(100)), tmp_path / "dataset")
    store = CheckpointStore(tmp_path / "ckpt")
    store.save({"learner.pt": {"w": torch.ones(2)}})
    forge(store.root, "learner.pt", crafted_bytes(marker))
    with pytest.raises(CheckpointError, match="learner.pt") as refused:
        load_learner_file(store.root)
    assert not marker.exists()
    # Our refusal, naming the file and the global; not torch's advice to retry with weights_only=False
    # (which would run the payload), neither in the message nor in a chained cause printed with it.
    printed = printed_chain(refused.value)
    assert "refused, because it would need unpickling" in printed and "posix.system" in printed
    assert "will likely succeed" not in printed and "Weights only load failed" not in printed
    with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / "learner.pt"))) as refused:
        load_learner_file(tmp_path / "learner.pt")
    assert "will likely succeed" not in printed_chain(refused.value)
    # the same payload does run under plain unpickling: the check above is not vacuous
    pickle.loads(pickle.dumps(Payload(marker)))
    assert marker.exists()


def test_a_crafted_mpc_dataset_stops_training_before_it_runs_anything(run_dir, tmp_path):
    shutil.copytree(Path(run_dir) / "mpc_data", tmp_path / "mpc_data")
    marker = tmp_path / "pwned"
    dataset = tmp_path / "mpc_data" / "dataset"
    forge(dataset, "buffer/chunk-00000.pt", crafted_bytes(marker))
    current = json.loads((dataset / "CURRENT").read_text())["generation"]
    for older in CheckpointStore(dataset).generations():  # one shipped generation: nothing to fall back to
        if older != current:
            shutil.rmtree(dataset / older)
    proc = train(tmp_path, "crafted", "ablation=no_pretrain", check=False)
    assert proc.returncode != 0 and "cannot load" in proc.stderr and "chunk-00000.pt" in proc.stderr
    assert not marker.exists()


def test_an_older_pickled_dataset_is_refused_with_what_to_do(tmp_path):
    (tmp_path / "mpc_data" / "buffer").mkdir(parents=True)
    (tmp_path / "mpc_data" / "buffer" / "prefetch.pkl").write_bytes(pickle.dumps(0))
    proc = train(tmp_path, "legacy", "ablation=no_pretrain", check=False)
    assert proc.returncode != 0 and "older torchrl_mpc" in proc.stderr and "Collect the dataset again" in proc.stderr


@pytest.mark.parametrize("damage", ["truncate", "empty", "garble"])
def test_a_damaged_learner_file_names_the_file(run_dir, tmp_path, damage):
    shutil.copytree(Path(run_dir) / "mpc_data", tmp_path / "mpc_data")
    shutil.copytree(Path(run_dir) / "pretrain", tmp_path / "pretrain")
    learner = tmp_path / "pretrain" / "learner.pt"
    data = learner.read_bytes()
    learner.write_bytes({"truncate": data[: len(data) // 3], "empty": b"", "garble": b"\x00" * 200}[damage])
    with pytest.raises(CheckpointError, match=re.escape(str(learner))):
        load_learner_file(learner)


def test_garbled_json_names_the_file(tmp_path):
    (tmp_path / "summary.json").write_text('{"bc_steps": 1')
    with pytest.raises(CheckpointError, match="summary.json"):
        read_json(tmp_path / "summary.json")


def test_a_nan_never_overwrites_a_good_checkpoint_and_a_nan_on_disk_falls_back(tmp_path):
    store = CheckpointStore(tmp_path / "ckpt")
    store.save({"learner.pt": {"critic": torch.ones(3)}}, meta={"step": 1})
    with pytest.raises(NonFiniteError, match="critic"):
        store.save({"learner.pt": {"critic": torch.tensor([1.0, float("nan"), 2.0])}}, meta={"step": 2})
    assert store.load().meta["step"] == 1 and store.generations() == ["gen-00000001"]
    store.save({"learner.pt": {"critic": torch.full((3,), 2.0)}}, meta={"step": 2})
    nan = io.BytesIO()
    torch.save({"critic": torch.tensor([float("nan")] * 3)}, nan)
    forge(store.root, "learner.pt", nan.getvalue())  # consistent hashes: only the finite check can catch it
    with pytest.warns(RuntimeWarning, match="NaN"):
        gen = store.load()
    assert gen.meta["step"] == 1


def test_generation_pointer_and_leftovers(tmp_path):
    store = CheckpointStore(tmp_path / "ckpt")
    for step in range(1, 4):
        store.save({"a.pt": {"x": torch.full((2,), float(step))}, "b.pt": {"fixed": torch.ones(4)}}, meta={"step": step})
    assert store.generations() == ["gen-00000002", "gen-00000003"]  # the previous one is kept
    # leftovers of a killed write: a temp dir and a generation renamed into place but never committed
    (store.root / ".tmp-gen-00000004-1-x").mkdir()
    shutil.copytree(store.root / "gen-00000003", store.root / "gen-00000004")
    assert store.load().name == "gen-00000003"  # CURRENT decides, not the newest directory
    assert sorted(store.clean()) == [".tmp-gen-00000004-1-x", "gen-00000004"]
    (store.root / "CURRENT").write_text("{garbage")
    with pytest.warns(RuntimeWarning, match="CURRENT"):
        assert store.load().meta["step"] == 3
    (store.root / "gen-00000003" / "manifest.json").write_text("{")
    (store.root / "CURRENT").unlink()
    with pytest.warns(RuntimeWarning, match="not valid JSON"):
        assert store.load().meta["step"] == 2


def _flip_in_place(path: Path, offset: int = 100) -> None:
    """One byte changed inside the file's own inode (a bad sector, a stray write), not a new file."""
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0xFF]))


def test_a_byte_flipped_in_the_newest_generation_leaves_the_previous_one_loadable(tmp_path):
    # Full replay chunks do not change between checkpoints; each generation must still hold its own copy.
    rb = ReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(TensorDict({"obs": torch.arange(10.0), "next": {"r": torch.ones(10)}}, [10]))
    store = CheckpointStore(tmp_path / "ckpt")

    def commit(step):
        files, meta = buffer_payload(rb, "replay", chunk_rows=4)
        return store.save({**files, "learner.pt": {"w": torch.full((2,), float(step))}}, meta=dict(replay=meta))

    commit(1)
    rb.extend(TensorDict({"obs": torch.arange(10.0, 12.0), "next": {"r": torch.ones(2)}}, [2]))
    newest = commit(2)
    full_chunk = "replay/chunk-00000.pt"  # the same bytes in both generations
    assert (store.root / "gen-00000001" / full_chunk).read_bytes() == (newest.path / full_chunk).read_bytes()
    _flip_in_place(newest.path / full_chunk)
    with pytest.warns(RuntimeWarning, match="chunk-00000.pt does not match its manifest"):
        gen = CheckpointStore(store.root).load()
    assert gen.name == "gen-00000001" and gen.load("learner.pt")["w"].tolist() == [1.0, 1.0]
    rows = restore_buffer(ReplayBuffer(storage=LazyTensorStorage(100)), gen, "replay", gen.meta["replay"])
    assert rows[:10]["obs"].tolist() == list(range(10))
    assert not os.path.samefile(store.root / "gen-00000001" / full_chunk, newest.path / full_chunk)


def test_pruning_after_a_fallback_keeps_the_last_verified_generation(tmp_path):
    def save(store, step):
        return store.save({"learner.pt": {"w": torch.full((64,), float(step))}}, meta={"step": step})

    store = CheckpointStore(tmp_path / "ckpt")
    save(store, 1)
    save(store, 2)
    _flip_in_place(store.root / "gen-00000002" / "learner.pt")
    resumed = CheckpointStore(store.root)  # a resumed run: gen-2 is damaged, gen-1 loads
    with pytest.warns(RuntimeWarning, match="using the previous generation gen-00000001"):
        assert resumed.load().meta["step"] == 1
    save(resumed, 3)
    # gen-1, the last generation that verifies, stays as gen-3's fallback; the damaged gen-2 goes
    assert resumed.generations() == ["gen-00000001", "gen-00000003"]
    _flip_in_place(store.root / "gen-00000003" / "learner.pt")
    with pytest.warns(RuntimeWarning, match="using the previous generation gen-00000001"):
        assert CheckpointStore(store.root).load().meta["step"] == 1


def test_a_current_rewound_without_its_hash_is_not_followed(tmp_path):
    store = CheckpointStore(tmp_path / "ckpt")
    for step in (1, 2):
        store.save({"learner.pt": {"w": torch.full((2,), float(step))}}, meta={"step": step})
    (store.root / "CURRENT").write_text(json.dumps({"generation": "gen-00000001"}))  # rewound by hand
    with pytest.warns(RuntimeWarning, match="names gen-00000001 without the sha256 of its manifest"):
        assert store.load().meta["step"] == 2
    assert store.clean() == [] and store.generations() == ["gen-00000001", "gen-00000002"]  # nothing deleted


@pytest.mark.parametrize("files", [{"learner.pt": "x"}, {"../../outside.pt": {"bytes": 1, "sha256": "0" * 64}}, []])
def test_a_forged_manifest_is_a_checkpoint_error_naming_it(tmp_path, files):
    store = CheckpointStore(tmp_path / "ckpt")
    store.save({"learner.pt": {"w": torch.ones(2)}}, meta={"step": 1})
    manifest_path = store.root / "gen-00000001" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["files"] = files
    raw = json.dumps(manifest).encode()
    manifest_path.write_bytes(raw)
    (store.root / "CURRENT").write_text(json.dumps(dict(generation="gen-00000001", manifest_sha256=_sha256(raw))))
    with pytest.raises(CheckpointError, match="manifest.json does not list its files"):
        store.load()


def test_the_first_checkpoint_on_a_full_disk_says_there_is_none_and_the_margin_scales(tmp_path, monkeypatch):
    store = CheckpointStore(tmp_path / "ckpt")
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=1024))
    with pytest.raises(InsufficientDiskSpace, match="no checkpoint exists yet") as full:
        store.save({"a.pt": {"x": torch.ones(2)}}, meta={"step": 1})
    assert "intact" not in str(full.value) and "as it was" not in str(full.value)
    # A 20 MiB disk holds a small checkpoint; the margin grows with the checkpoint's size
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=20 * 2**20))
    store.save({"a.pt": {"x": torch.ones(1000)}}, meta={"step": 1})
    assert store.disk_margin(1000) == 8 * 2**20 and store.disk_margin(4 * 10**9) == 10**9
    with pytest.raises(InsufficientDiskSpace, match="as it was"):
        store.save({"a.pt": {"x": torch.ones(4 * 2**20)}}, meta={"step": 2})  # 16 MiB + a 8 MiB margin
    assert store.load().meta["step"] == 1


def test_a_full_disk_is_a_clear_error_and_the_old_checkpoint_stays(tmp_path, monkeypatch):
    store = CheckpointStore(tmp_path / "ckpt")
    store.save({"a.pt": {"x": torch.ones(2)}}, meta={"step": 1})
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=1024))
    with pytest.raises(InsufficientDiskSpace, match="nothing was written"):
        store.save({"a.pt": {"x": torch.zeros(2)}}, meta={"step": 2})
    assert store.load().meta["step"] == 1 and sorted(p.name for p in store.root.iterdir()) == ["CURRENT", "gen-00000001"]


@pytest.mark.parametrize("fail_at", [2, 3])  # 2: the manifest (after the file), 3: the CURRENT pointer
def test_a_disk_that_fills_inside_a_write_leaves_the_old_checkpoint_and_no_leftovers(tmp_path, monkeypatch, fail_at):
    # The free-space check passed, then another process filled the disk: a write fails with ENOSPC.
    import errno

    import torchrl_mpc.persistence.generations as generations

    store = CheckpointStore(tmp_path / "ckpt")
    store.save({"a.pt": {"x": torch.ones(2)}}, meta={"step": 1})
    real, calls = generations._write_file, []

    def write(path, data):
        calls.append(path)
        if len(calls) == fail_at:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, data)

    monkeypatch.setattr(generations, "_write_file", write)
    with pytest.raises(OSError, match="No space left"):
        store.save({"a.pt": {"x": torch.zeros(2)}}, meta={"step": 2})
    monkeypatch.setattr(generations, "_write_file", real)
    assert sorted(p.name for p in store.root.iterdir()) == ["CURRENT", "gen-00000001"]  # nothing half-written left
    assert CheckpointStore(store.root).load().meta["step"] == 1
    assert store.save({"a.pt": {"x": torch.zeros(2)}}, meta={"step": 2}).meta["step"] == 2  # space freed: goes on


@pytest.fixture
def small_tmpfs(tmp_path):
    """A real 1 MiB tmpfs (needs mount rights: root in a container that allows it; skipped elsewhere)."""
    where = tmp_path / "tmpfs"
    where.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(where)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode(errors='replace').strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_a_real_full_tmpfs_inside_a_write_leaves_the_old_checkpoint(small_tmpfs):
    # No margin, and a payload that fits the free space by less than a page: the kernel's ENOSPC comes
    # inside the generation's writes (the manifest's page), past the free-space check.
    store = CheckpointStore(small_tmpfs / "ckpt", disk_margin_bytes=0)
    store.save({"a.pt": {"x": torch.ones(2)}}, meta={"step": 1})
    free = shutil.disk_usage(small_tmpfs).free
    with pytest.raises(OSError) as full:
        store.save({"blob.bin": b"\x01" * (free - 16)}, meta={"step": 2})
    assert full.value.errno == 28  # ENOSPC from the kernel, not our InsufficientDiskSpace
    assert not isinstance(full.value, InsufficientDiskSpace)
    assert sorted(p.name for p in store.root.iterdir()) == ["CURRENT", "gen-00000001"]
    assert CheckpointStore(store.root).load().meta["step"] == 1
    store.save({"a.pt": {"x": torch.zeros(2)}}, meta={"step": 2})  # the space came back: the next one commits
    assert CheckpointStore(store.root).load().meta["step"] == 2


@pytest.mark.parametrize("value", [float("inf"), float("-inf")])
def test_an_inf_on_disk_with_a_rehashed_manifest_falls_back(tmp_path, value):
    store = CheckpointStore(tmp_path / "ckpt")
    for step in (1, 2):
        store.save({"learner.pt": {"critic": torch.full((3,), float(step))}}, meta={"step": step})
    bad = io.BytesIO()
    torch.save({"critic": torch.tensor([1.0, value, 1.0])}, bad)
    forge(store.root, "learner.pt", bad.getvalue())
    with pytest.warns(RuntimeWarning, match="critic holds 1 NaN/inf"):
        assert store.load().meta["step"] == 1


def test_a_lock_left_by_a_kill_9_is_taken_over(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time
        from torchrl_mpc.persistence import RunLock
        RunLock({str(tmp_path)!r}).acquire()
        print("held", flush=True)
        time.sleep(600)
    """)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(RuntimeError, match=f"held by pid {holder.pid} "):
            RunLock(tmp_path).acquire()
    finally:
        holder.kill()  # SIGKILL: no release, no cleanup; the run.lock file stays, naming the dead pid
        holder.wait()
    assert f"pid {holder.pid} " in (tmp_path / "run.lock").read_text()
    with RunLock(tmp_path):  # the kernel dropped the flock with the process: the next run takes it
        assert (tmp_path / "run.lock").read_text().startswith(f"pid {os.getpid()} ")


# -- memory: a checkpoint holds one replay chunk's copy at a time ----------------------------------------
def test_deferred_payloads_are_made_one_at_a_time_and_counted_in_the_disk_check(tmp_path, monkeypatch):
    import weakref

    made = []

    def make(i):
        assert all(ref() is None for ref in made), "an earlier chunk's copy is still alive"  # written and dropped
        chunk = torch.full((1000,), float(i))
        made.append(weakref.ref(chunk))
        return {"x": chunk}

    store = CheckpointStore(tmp_path / "ckpt")
    files = {f"replay/chunk-{i:05d}.pt": DeferredPayload(functools.partial(make, i), nbytes=4000) for i in range(3)}
    gen = store.save({**files, "learner.pt": {"w": torch.ones(2)}}, meta={"step": 1})
    assert len(made) == 3 and [gen.load(f"replay/chunk-{i:05d}.pt")["x"][0].item() for i in range(3)] == [0, 1, 2]
    # the free-space check counts a deferred payload's announced size before anything is made or written
    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=20 * 2**20))
    with pytest.raises(InsufficientDiskSpace, match="as it was"):
        store.save({"big.pt": DeferredPayload(lambda: pytest.fail("made before the disk check"), nbytes=16 * 2**20)})
    # a NaN in a deferred payload is refused when it is made; the previous generation stays current
    monkeypatch.undo()
    with pytest.raises(NonFiniteError, match="chunk.pt"):
        store.save({"chunk.pt": DeferredPayload(lambda: {"x": torch.tensor([float("nan")])}, nbytes=4)})
    assert CheckpointStore(store.root).load().meta["step"] == 1 and not list(store.root.glob(".tmp-*"))


def test_a_replay_checkpoint_makes_its_chunks_only_when_it_writes_them(tmp_path):
    rb = _buffer(10)
    files, meta = buffer_payload(rb, "replay", chunk_rows=4)
    assert all(isinstance(f, DeferredPayload) for f in files.values()) and len(files) == 3
    assert [f.nbytes for f in files.values()] == [4 * 8, 4 * 8, 2 * 8]  # obs and next.r: float32, 8 bytes a row
    gen = CheckpointStore(tmp_path / "ckpt").save(files, meta=dict(replay=meta))
    rows = restore_buffer(ReplayBuffer(storage=LazyTensorStorage(100)), gen, "replay", gen.meta["replay"])
    assert rows[:10]["obs"].tolist() == list(range(10))


def test_the_async_runners_per_step_samples_are_bounded(monkeypatch):
    from torchrl_mpc.trainers.asynchronous import PlantStats

    monkeypatch.setattr(PlantStats, "SAMPLES", 8)
    stats = PlantStats(plants=1)
    for k in range(3):
        batch = TensorDict({"controller": torch.ones(4, dtype=torch.int64), "is_init": torch.zeros(4, 1, dtype=torch.bool),
                            "mpc_plan_ms": torch.arange(4.0) + 10 * k, "weights_version": torch.zeros(4, dtype=torch.int64),
                            "next": {"dropped": torch.zeros(4, 1, dtype=torch.bool)}}, [4])
        stats.add(batch, updates_now=k)
    assert list(stats.plan_ms) == [10.0, 11.0, 12.0, 13.0, 20.0, 21.0, 22.0, 23.0]  # the most recent 8, not all 12
    assert stats.rows[0]["steps"] == 12  # the counts are not samples: they cover every step


# -- curve and drop rows committed with the checkpoint ------------------------------------------------
def _fsynced_paths(monkeypatch):
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return synced


def test_curve_rows_are_fsynced_and_a_short_or_missing_file_is_refused_or_restored(tmp_path, monkeypatch):
    path = tmp_path / "evaluations.csv"
    table = MetricsTable(path)
    for step in (0, 40, 80):
        table.append(dict(online_steps=step, success_rate=step / 80))
    synced = _fsynced_paths(monkeypatch)
    table.sync()  # what the runner calls right before committing a checkpoint that counts 3 rows
    assert str(path) in synced and len(table) == 3
    saved = table.snapshot()
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")  # the last row never reached the disk
    with pytest.raises(CheckpointError, match="evaluations.csv holds 2 rows, but the checkpoint .* counted 3"):
        MetricsTable(path, resume=True, keep_rows=3)
    path.unlink()
    with pytest.raises(CheckpointError, match="evaluations.csv is missing, but the checkpoint .* counted 3"):
        MetricsTable(path, resume=True, keep_rows=3)
    restored = MetricsTable(path, resume=True, keep_rows=3, saved=saved)  # rows held in the generation
    assert path.read_bytes() == saved and len(restored) == 3
    restored.append(dict(online_steps=120, success_rate=1.0))
    assert [r["online_steps"] for r in csv.DictReader(path.open())] == ["0", "40", "80", "120"]
    assert len(MetricsTable(path, resume=True, keep_rows=3)) == 3  # rows past the checkpoint still go


def test_drop_rows_are_fsynced_and_a_short_file_is_refused_or_restored(tmp_path, monkeypatch):
    path = tmp_path / "drops.csv"
    log = DropLog(path)
    batch = TensorDict({"next": {"dropped": torch.tensor([True, False, True])}}, [3])
    assert log.add(batch, first_online_step=10) == 2 and len(log) == 2
    synced = _fsynced_paths(monkeypatch)
    log.sync()
    assert str(path) in synced
    saved = log.snapshot()
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(CheckpointError, match="drops.csv holds 1 rows, but the checkpoint .* counted 2"):
        DropLog(path, resume=True, keep_until=12, keep_rows=2)
    restored = DropLog(path, resume=True, keep_until=12, keep_rows=2, saved=saved)
    assert [r["online_step"] for r in restored.rows()] == ["10", "12"] and len(restored) == 2


# -- no silent restart, one process per run, the fingerprint --------------------------------------
def test_outputs_without_a_checkpoint_are_never_silently_restarted(run_dir):
    train(run_dir, "restart", total=40)
    out = Path(run_dir) / "online" / "restart"
    shutil.rmtree(out / "checkpoint")
    proc = train(run_dir, "restart", check=False)
    assert proc.returncode != 0 and "refusing to start over silently" in proc.stderr and "resume=false" in proc.stderr
    assert len((out / "evaluations.csv").read_text().splitlines()) == 3  # steps 0 and 40 + header: untouched
    train(run_dir, "restart", "resume=false", total=20)
    aside = [p for p in out.parent.iterdir() if p.name.startswith("restart.old-")]
    assert len(aside) == 1 and (aside[0] / "evaluations.csv").exists()
    assert json.loads((out / "summary.json").read_text())["online_steps"] == 20


def test_a_second_process_on_a_run_fails_naming_the_holder(run_dir):
    with RunLock(Path(run_dir) / "online" / "locked"):
        proc = train(run_dir, "locked", check=False)
    assert proc.returncode != 0 and f"held by pid {os.getpid()}" in proc.stderr
    assert not (Path(run_dir) / "online" / "locked" / "checkpoint").exists()


def test_another_seed_does_not_resume_this_seeds_checkpoint(run_dir):
    proc = train(run_dir, "reference", "seed=1", total=120, check=False)
    assert proc.returncode != 0 and "was written with seed=0, this run has seed=1" in proc.stderr
