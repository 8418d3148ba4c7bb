#!/usr/bin/env bash
# The GPU path of the learner, checked in one go on a machine with CUDA (issue 31): nothing in it is verified
# until this has run there. Stages, in order, each with a time limit inside one overall budget:
#   1. the environment: the GPU, torch and its CUDA build;
#   2. the CUDA tests (tests/test_gpu_learner.py, `-k cuda`): the update without host syncs, the CUDA-graph and the
#      compiled update against the eager one, the replay on the device, checkpoints across devices, the benchmark;
#   3. benchmarks/learner.py --device cuda: updates per second eager, CUDA graphs, compiled + CUDA graphs, stock
#      REDQLoss, the learner's own update, this host's CPU update (learner_cuda.json);
#   4. optional, when runs/demo holds the main job's data (mpc_data/, pretrain/): a short real-time run's achieved
#      UTD with the learner on CUDA (benchmarks/realtime.py, realtime_cuda.json);
#   5. optional (GPU_CHECK_EXAMPLES=1): the examples' CUDA tests (each builds a tiny pipeline first: minutes).
# Results go under $OUT when it is set (the device tool copies $OUT back), else benchmarks/results; logs and a
# per-stage status file under $OUT/logs/gpu_check (else logs/gpu_check). Exit status: 0 when every stage that ran
# passed.
#
#   bash scripts/gpu_check.sh
#   GPU_CHECK_COMPILE=0 bash scripts/gpu_check.sh      # skip torch.compile (the benchmark's compiled variants)
#   GPU_CHECK_REALTIME=0 bash scripts/gpu_check.sh     # skip the real-time run
#   GPU_CHECK_BUDGET_S=480 (default) bounds the whole; PYTHON=... picks the interpreter
#
# Python: $PYTHON, else .venv/bin/python, else python3, the first whose torch sees a CUDA device; with none and no
# .venv, scripts/install.sh makes one (it needs the package index). Nothing else is installed.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT="$(pwd)"
RESULTS="${OUT:-$ROOT/benchmarks/results}"
LOGS="${OUT:-$ROOT}/logs/gpu_check"
BUDGET_S="${GPU_CHECK_BUDGET_S:-480}"
mkdir -p "$RESULTS" "$LOGS"
START=$(date +%s)
STATUS="$LOGS/status.txt"
: >"$STATUS"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export RL_WARNINGS=False

has_cuda() { "$1" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" >/dev/null 2>&1; }

PY=""
for candidate in "${PYTHON:-}" "$ROOT/.venv/bin/python" "$(command -v python3 || true)"; do
  if [ -n "$candidate" ] && [ -x "$candidate" ] && has_cuda "$candidate"; then PY="$candidate"; break; fi
done
if [ -z "$PY" ] && [ ! -x "$ROOT/.venv/bin/python" ]; then
  echo "gpu_check: no Python here has torch with CUDA and there is no .venv: running scripts/install.sh"
  bash scripts/install.sh && has_cuda "$ROOT/.venv/bin/python" && PY="$ROOT/.venv/bin/python"
fi
if [ -z "$PY" ]; then
  echo "gpu_check: no Python with a CUDA build of torch that sees a GPU (tried \$PYTHON, .venv/bin/python, python3):" \
       "this script needs a machine with CUDA" >&2
  echo "environment 1 no-cuda" >>"$STATUS"
  exit 2
fi

# run NAME LIMIT_S CMD...: one stage under `timeout`, within what is left of the budget; its rc and time to $STATUS.
FAILED=0
run() {
  local name="$1" limit="$2"; shift 2
  local left=$(( BUDGET_S - ($(date +%s) - START) ))
  if [ "$left" -lt 30 ]; then
    echo "gpu_check: $name skipped: ${left}s left of the ${BUDGET_S}s budget"
    echo "$name skipped budget" >>"$STATUS"
    return 0
  fi
  [ "$limit" -gt "$left" ] && limit="$left"
  echo "gpu_check: $name (at most ${limit}s) ..."
  local t0=$(date +%s) rc=0
  timeout --kill-after=10 "$limit" "$@" >"$LOGS/$name.log" 2>&1 || rc=$?
  local took=$(( $(date +%s) - t0 ))
  echo "$name $rc ${took}s" >>"$STATUS"
  tail -n 3 "$LOGS/$name.log"
  if [ "$rc" -ne 0 ]; then
    FAILED=1
    echo "gpu_check: $name FAILED (rc $rc; 124: past its time limit): $LOGS/$name.log"
  fi
}

command -v nvidia-smi >/dev/null && nvidia-smi >"$LOGS/nvidia-smi.txt" 2>&1
run environment 60 "$PY" -c "import sys, torch, torchrl, tensordict, torchrl_mpc
print(sys.version)
print('torch', torch.__version__, 'cuda', torch.version.cuda, 'gpu', torch.cuda.get_device_name())
print('torchrl', torchrl.__version__, 'tensordict', tensordict.__version__, 'torchrl_mpc', torchrl_mpc.__file__)"

run tests 240 "$PY" -m pytest tests/test_gpu_learner.py -m "not slow" -k cuda -n 0 -q -rs \
  --junitxml="$LOGS/tests.xml"

BENCH=(benchmarks/learner.py --device cuda --out "$RESULTS/learner_cuda.json")
[ "${GPU_CHECK_COMPILE:-1}" = "0" ] && BENCH+=(--no-compile)
run learner_benchmark 300 "$PY" "${BENCH[@]}"

if [ "${GPU_CHECK_REALTIME:-1}" != "0" ]; then
  if [ -f runs/demo/pretrain/learner.pt ] && [ -d runs/demo/mpc_data/dataset ]; then
    # Two online minutes on the wall clock, the learner on CUDA with its update as CUDA graphs (compiling would
    # take a good part of so short a run).
    run realtime 200 "$PY" benchmarks/realtime.py --minutes 2 --out "$RESULTS/realtime_cuda.json" \
      --override learner.device=cuda --override learner.cudagraphs=true
  else
    echo "gpu_check: realtime skipped: runs/demo lacks mpc_data/dataset or pretrain/learner.pt (the README's main job" \
         "makes them; the device tool can carry runs/demo/mpc_data and runs/demo/pretrain)"
    echo "realtime skipped no-runs-demo" >>"$STATUS"
  fi
fi

if [ "${GPU_CHECK_EXAMPLES:-0}" = "1" ]; then
  run example_tests 400 "$PY" -m pytest tests/test_examples.py tests/test_examples_async.py -m "not slow" -k cuda \
    -n 0 -q -rs
fi

echo "gpu_check: done in $(( $(date +%s) - START ))s; status per stage (name rc seconds):"
cat "$STATUS"
echo "gpu_check: results in $RESULTS (learner_cuda.json, realtime_cuda.json), logs in $LOGS"
exit "$FAILED"
