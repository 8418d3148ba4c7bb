"""The Examples blocks of the learning components run as written; the learner benchmark runs end to end."""
import doctest
import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import torchrl_mpc

# Every module of the package, found by walking it: a new module is checked without being listed here.
MODULES = sorted(m.name for m in pkgutil.walk_packages(torchrl_mpc.__path__, "torchrl_mpc."))
# Modules with nothing to show in an example: the package indexes (their names are re-exports).
WITHOUT_EXAMPLES = {"torchrl_mpc.collectors", "torchrl_mpc.data", "torchrl_mpc.envs", "torchrl_mpc.evaluation",
                    "torchrl_mpc.modules", "torchrl_mpc.objectives", "torchrl_mpc.persistence", "torchrl_mpc.trainers"}


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert (result.attempted > 0) != (name in WITHOUT_EXAMPLES), f"{name}: {result.attempted} examples"
    assert result.failed == 0


@pytest.mark.slow
def test_learner_benchmark_quick():
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "learner.py"), "--quick"],
                         capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1].startswith("update_ms: ")


def test_threads_benchmark_quick_times_every_count_and_writes_nothing(tmp_path):
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "threads.py"), "--quick", "--out",
                          str(tmp_path / "threads.json")], capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    last = out.stdout.strip().splitlines()[-1].split()
    assert last[0::2] == ["load:", "fastest_threads:", "auto_pick:", "auto_ms:", "default_ms:", "auto_speedup:",
                            "pick_seconds_median:"]
    assert not (tmp_path / "threads.json").exists()  # --quick numbers are not results


def test_shield_benchmark_runs_on_the_evaluation_config(tmp_path):
    """benchmarks/shield.py builds its shield from config/shield as the scripts do (its learner keys excluded)."""
    root = Path(__file__).resolve().parents[1]
    out_file = tmp_path / "shield.json"
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "shield.py"), "--steps", "3", "--out", str(out_file),
                          "--checkpoint", str(root / "examples" / "rotation" / "pretrained" / "hex45_seed0.pt")],
                         capture_output=True, text=True, timeout=600, cwd=root)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1].startswith("decision_ms_p50: ") and out_file.exists()
