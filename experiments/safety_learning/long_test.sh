#!/usr/bin/env bash
# Issue 29's 1000-rotation targets on a learner trained by collapse_ablation.sh: ROTATIONS rotations in a row with
# the deployed learner (best.pt, as the run's report) alone, then behind the shield on the same plant seed, with the
# shield's settings of the training run (its defaults, chosen on calibration seeds in experiments/shield_calibration,
# and the 0.99-quantile risk warning on the run's own risk critic), and 10 time-to-fall episodes of 30 s each.
# The plant seeds are evaluate.py's, apart from every training and evaluation seed of the run.
#   RUN_DIR=/work/runs/ablation/mild_refusals_seed3 SEED=3 NAME=mild_refusals_seed3 bash experiments/safety_learning/long_test.sh
# Then (the run's small files and the report go to results/long_test/<NAME>/):
#   python experiments/safety_learning/stress_report.py experiments/safety_learning/results/long_test/<NAME>/long_test.json \
#       --long-test --out experiments/safety_learning/results/long_test/<NAME>/report
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (a collapse_ablation.sh run)}")
SEED=${SEED:?set SEED (that of the run)}
NAME=${NAME:?set NAME (the results folder)}
GAP=${GAP:-hardware-v2}
ROTATIONS=${ROTATIONS:-1000}
PY=${PY:-.venv/bin/python}
RUN=$RUN_DIR/online/full_seed$SEED
[ -f "$RUN/best.pt" ] || { echo "no $RUN/best.pt: train the run with collapse_ablation.sh first" >&2; exit 1; }
OUT=experiments/safety_learning/results/long_test/$NAME
mkdir -p "$OUT"
OMP_NUM_THREADS=1 MUJOCO_GL=egl "$PY" examples/rotation/evaluate.py run_dir="$RUN_DIR" seed="$SEED" ablation=full \
  env.gap="$GAP" mpc.w_overspeed=1 evaluate.checkpoint=best.pt evaluate.episodes=1 evaluate.mpc_episodes=0 \
  evaluate.video=null evaluate.consecutive_rotations="$ROTATIONS" evaluate.time_to_fall_episodes=10 \
  shield.enabled=true shield.risk_critic=true shield.risk_quantile=0.99 evaluate.output=long_test.json
for f in long_test.json long_test.drops.csv long_test.shield.drops.csv long_test.time_to_fall.drops.csv \
         long_test.time_to_fall.shield.drops.csv; do
  if [ -f "$RUN/$f" ]; then cp "$RUN/$f" "$OUT/"; fi
done
"$PY" experiments/safety_learning/stress_report.py "$OUT/long_test.json" --long-test --out "$OUT/report"
