"""Soak of the asynchronous runner (``-m slow``): memory flat, checkpoints flat, a clean exit after Ctrl-C.

Runs ``experiments/reliability/soak.py`` for ``TORCHRL_MPC_SOAK_SECONDS`` wall seconds (default 7200: two
hours; e.g. ``TORCHRL_MPC_SOAK_SECONDS=120`` for a quick check, with a replay that fills in time for it):

    TORCHRL_MPC_SOAK_SECONDS=7200 .venv/bin/python -m pytest tests/test_soak.py -m slow -q -s

The bound: the learner's and the plants' resident memory together grow by at most ``TORCHRL_MPC_SOAK_BOUND_MIB``
(default 64) MiB from the end of the warm-up (a quarter of the run) to the end, with the
the steady phase starting there or once a checkpoint holds a full online replay, whichever is later; the
replay's bytes in the checkpoints of the steady phase are flat.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOAK = ROOT / "experiments" / "reliability" / "soak.py"


@pytest.mark.slow
def test_the_async_runner_soaks_flat_and_exits_on_ctrl_c(tmp_path):
    seconds = float(os.environ.get("TORCHRL_MPC_SOAK_SECONDS", 7200))
    bound = float(os.environ.get("TORCHRL_MPC_SOAK_BOUND_MIB", 64))
    # The replay fills at 10 steps per second per unit of time scale at most: 20,000 rows in under 200 s
    # at time scale 10; a short check takes a smaller one, full within its warm-up.
    long = seconds >= 1800
    capacity, every, warmup = (20_000, 6000, seconds / 4) if long else (600, 300, seconds / 4)
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, str(SOAK), "--seconds", str(seconds), "--bound-mib", str(bound),
                           "--replay-capacity", str(capacity), "--checkpoint-every", str(every),
                           "--eval-every", str(every), "--warmup-seconds", str(warmup), "--out", str(out)],
                          capture_output=True, text=True, timeout=seconds + 900, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    assert not result["died_before_the_end"], result["log_tail"]
    assert result["exited_after_sigint"] and not result["processes_left"], result["log_tail"]
    assert result["committed_on_sigint"], result["log_tail"]  # Ctrl-C commits before the exit
    assert result["steady_from_s"] is not None, "the replay was never full in a checkpoint: no steady phase"
    assert result["memory_flat"], (f"RSS grew {result['rss_growth_steady_mib']:.1f} MiB in the steady phase "
                                   f"(bound {bound} MiB; slope {result['total_rss_slope_mib_per_h']} MiB/h)")
    final = result["final_checkpoint"]
    assert final["checkpoint_step"] and final["checkpoint_step"] > capacity  # the replay was full in the checkpoint
    # A full replay: its chunks in every generation of the steady phase the same size (the curve and drop rows
    # beside them grow with the run, as they should)
    sizes = result["replay_bytes_steady"]
    assert sizes and sizes["max"] - sizes["min"] <= 0.01 * sizes["max"], sizes
