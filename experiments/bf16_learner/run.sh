#!/usr/bin/env bash
# The README's main job in float32 and with learner.matmul_dtype=bfloat16, side by side, one seed at a time.
# Both runs of a seed go at once with one torch thread each (learner.threads=1), so their wall times are comparable
# with each other (not with the fresh_clone row of docs/benchmarks.md). Needs a CPU with native bfloat16 matmuls.
#   SEEDS="3 4 5" RUNS=/work/runs/bf16 bash experiments/bf16_learner/run.sh
#   python experiments/demo_seeds/demo_seeds_report.py $RUNS/fp32_seed{3,4,5} --out experiments/bf16_learner/fp32 ...
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
RUNS=${RUNS:?set RUNS to a folder for the run dirs}
for seed in ${SEEDS:?set SEEDS, e.g. \"3 4 5\"}; do
  for dtype in float32 bfloat16; do
    name=$([ "$dtype" = float32 ] && echo fp32 || echo bf16)
    MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$seed" --run-dir "$RUNS/${name}_seed$seed" \
      train:learner.threads=1 "train:learner.matmul_dtype=$dtype" > "$RUNS/${name}_seed$seed.log" 2>&1 &
  done
  wait
done
