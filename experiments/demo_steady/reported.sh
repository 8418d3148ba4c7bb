#!/usr/bin/env bash
# The choice made on the calibration seeds (calibrate.sh + select_best.py: the main job as it was, deploying its best
# evaluation's learner, eval.keep_best) on the reported seeds 0 and 3-5, which no choice of this round saw: the README's
# main job as it is now (config/scales.yaml's small), two side by side, one torch thread each, no video. Then
# select_best.py evaluates each run's last learner on the same plant episodes, for the table's comparison.
#   RUN_ROOT=/work/runs/demo_steady_reported bash experiments/demo_steady/reported.sh
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_ROOT=$(realpath -m "${RUN_ROOT:?set RUN_ROOT (outside the repository)}")
mkdir -p "$RUN_ROOT"
for pair in "0 3" "4 5"; do
  for seed in $pair; do
    OMP_NUM_THREADS=1 MUJOCO_GL=egl nice -n 5 .venv/bin/python examples/rotation/run_all.py --scale small \
      --seed "$seed" --run-dir "$RUN_ROOT/main/seed$seed" evaluate:evaluate.video=null > "$RUN_ROOT/seed$seed.log" 2>&1 &
  done
  wait
done
OMP_NUM_THREADS=2 MUJOCO_GL=egl .venv/bin/python experiments/demo_steady/select_best.py "$RUN_ROOT"/main/seed{0,3,4,5} \
  --out experiments/demo_steady/reported --title "The main job deploying its best evaluation's learner, on the reported seeds" \
  --note "Made by reported.sh: two runs side by side, one torch thread each (the README's job runs alone on two threads, which rounds differently: the fresh-clone row of docs/benchmarks.md is that run)."
