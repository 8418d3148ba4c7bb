"""docs/benchmarks.md is what benchmarks/summary.py writes from the committed benchmarks/results/*.json."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "summary.py"
COMMITTED = ROOT / "docs" / "benchmarks.md"


def summarise(results: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--results", str(results), "--out", str(out)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)


def test_committed_summary_is_current(tmp_path):
    out = tmp_path / "benchmarks.md"
    run = summarise(ROOT / "benchmarks" / "results", out)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == str(out)
    assert out.read_text() == COMMITTED.read_text(), "docs/benchmarks.md is stale: rerun python benchmarks/summary.py"


def test_changed_result_changes_summary(tmp_path):
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    learner = json.loads((results / "learner.json").read_text())
    learner["update_ms"] = learner["update_ms"] + 1.25
    (results / "learner.json").write_text(json.dumps(learner))
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    assert out.read_text() != COMMITTED.read_text()
    assert f"{learner['update_ms']:.1f} ms vs" in out.read_text()


def test_result_without_a_rule_is_refused(tmp_path):
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    (results / "new_benchmark.json").write_text("{}")
    run = summarise(results, tmp_path / "benchmarks.md")
    assert run.returncode != 0
    assert "new_benchmark.json: no row rule" in run.stderr



def test_the_load_table_puts_the_idle_and_the_loaded_run_side_by_side(tmp_path):
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    loaded = json.loads((results / "realtime.json").read_text())
    loaded.update(load_processes=1, raw_mujoco_realtime_factor=54.3, load_average_before=[1.5, 1.0, 0.5],
                  deadline_miss_pct=0.731, misses_policy=0, utd_warnings=3, mpc_deadline_ms=70.0)
    (results / "realtime_load1.json").write_text(json.dumps(loaded))
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    text = out.read_text()
    assert "`realtime.py --load 1`" in text  # its row in the main table
    table = text.split("## Real time, idle and under load")[1].split("\n\n")[2].splitlines()
    assert [row.split(" | ")[0] for row in table[2:]] == ["| [`realtime.json`](../benchmarks/results/realtime.json)",
                                                          "| [`realtime_load1.json`](../benchmarks/results/realtime_load1.json)"]
    assert "| 1 | 54.3x | 1.5 | 70 ms | 0.731 % | 0 |" in table[3] and table[3].split(" | ")[-2] == "3"


def test_a_shielded_real_time_run_gets_its_row_outside_the_load_table(tmp_path):
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    (results / "realtime_shield.json").write_text((results / "realtime.json").read_text())
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    text = out.read_text()
    main, load = text.split("## Real time, idle and under load")
    assert "`realtime.py --override shield.enabled=true`" in main and "realtime_shield.json" not in load


def test_a_soak_result_gets_its_row(tmp_path):
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    soak = dict(seconds=7200.0, time_scale=10.0, replay_capacity=20000, bound_mib=64.0, rss_growth_steady_mib=3.25,
                steady_from_s=1800.0, total_rss_slope_mib_per_h=0.5, replay_bytes_steady=dict(min=2**23, max=2**23),
                final_row=dict(online_steps=500000, updates=400000, misses_policy=3, misses_mpc=40),
                exit_after_sigint_s=6.5, exited_after_sigint=True, processes_left=[], cpu_count=2)
    (results / "soak.json").write_text(json.dumps(soak))
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| [`soak.json`]"))
    assert "for 2 h, then Ctrl-C" in row and "+3.2 MiB over the steady phase (from 1800 s" in row
    assert "3 policy and 40 MPC misses in 500000 steps" in row and "exit 6.5 s after Ctrl-C" in row
    assert "RSS growth <= 64 MiB" in row


def test_a_gpu_learner_result_gets_its_row(tmp_path):
    """learner_cuda.json (benchmarks/learner.py --device cuda, written by scripts/gpu_check.sh) has a row rule."""
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    gpu = dict(what="updates per second of a full online update", batch_size=256, gpu="A GPU", update_ms=2.5,
               cudagraphs_update_ms=0.75, compiled_update_ms=0.5, fastest="compiled_cudagraphs", updates_per_s=2000.0,
               speedup_over_eager=5.0, speedup_over_stock=8.0, stock_ms=4.0, cpu_update_ms=60.0, cpu_threads=2,
               speedup_over_cpu_eager=120.0, realtime_updates_per_s=80.0,
               learner_updates_per_s=dict(eager=500.0, cudagraphs=1500.0), torch="2.13.0", cpu_count=16)
    (results / "learner_cuda.json").write_text(json.dumps(gpu))
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    row = next(line for line in out.read_text().splitlines() if line.startswith("| [`learner_cuda.json`]"))
    assert "on A GPU" in row and "compiled + CUDA graphs 0.500 ms" in row and "2000 updates/s, 5.00x eager" in row
    assert "8.00x stock `REDQLoss` (4.000 ms)" in row and "the learner's update eager 500/s, cudagraphs 1500/s" in row
    assert ">= 5x the eager CPU update rate; >= 80 updates/s" in row
    gpu.update(compiled_update_ms=None, errors={"compiled_cudagraphs": "RuntimeError: captured while compiling"})
    (results / "learner_cuda.json").write_text(json.dumps(gpu))
    assert summarise(results, out).returncode == 0
    assert "CUDA graphs 0.750 ms, compiled + CUDA graphs failed (RuntimeError)" in out.read_text()


def test_fresh_clone_rows_taken_on_different_machines_each_name_theirs(tmp_path):
    # fresh_clone.py --only reruns one row and keeps the other: each row then carries the machine it ran on.
    results = shutil.copytree(ROOT / "benchmarks" / "results", tmp_path / "results")
    fresh = json.loads((results / "fresh_clone.json").read_text())
    for name, raw, load in (("main_job", 110.9, 0.3), ("tests", 54.0, 2.5)):
        fresh["commands"][name].update(raw_mujoco_realtime_factor=raw, load_average_before=[load, load, load])
    (results / "fresh_clone.json").write_text(json.dumps(fresh))
    out = tmp_path / "benchmarks.md"
    assert summarise(results, out).returncode == 0
    row = next(line for line in out.read_text().splitlines() if "fresh_clone.json" in line)
    assert "(raw MuJoCo 110.9x real time, load average 0.3 before)" in row
    assert "(raw MuJoCo 54x real time, load average 2.5 before)" in row
