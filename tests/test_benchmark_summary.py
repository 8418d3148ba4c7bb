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

