"""What the example smoke tests share: the scripts' folders, tiny settings and a subprocess runner."""
import shutil
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).parents[1] / "examples" / "rotation"
RESULTS = Path(__file__).parents[1] / "examples" / "results"  # the results tooling
RESULTS_CONFIG = Path(__file__).parents[1] / "experiments" / "report" / "results.yaml"  # what docs/results.md reports
TINY_TRAIN = [
    "online.frames_per_batch=20", "online.utd=1", "online.actor_every=1", "online.batch_size=32", "online.learning_starts=20",
    "eval.every_steps=20", "eval.episodes=1", "eval.max_steps=10", "schedule.ramp_steps=30",
    "schedule.chunk_length=5", "checkpoint_every_steps=20", "mpc.horizon=2", "mpc.num_samples=4",
    "mpc.num_elites=2", "network.num_cells=[32,32]",
]
TINY_PPO = ["ppo.num_envs=2", "ppo.rollout_steps=8", "evaluate.until_successes=1", "evaluate.max_trials=2",
            "env.max_steps=10", "network.num_cells=[16,16]", "checkpoint_every_updates=1"]


def run(script, *args, check=True):
    where = RESULTS if script in ("make_results.py", "plots.py", "drop_report.py") else EXAMPLES
    proc = subprocess.run([sys.executable, str(where / script), *args], cwd=where,
                          capture_output=True, text=True, timeout=600)
    if check and proc.returncode != 0:
        raise AssertionError(f"{script} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def with_tiny_inputs(tiny_run, run_dir):
    shutil.copytree(tiny_run / "mpc_data", run_dir / "mpc_data")
    shutil.copytree(tiny_run / "pretrain", run_dir / "pretrain")
    return run_dir
