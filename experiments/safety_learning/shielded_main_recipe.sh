#!/usr/bin/env bash
# Issue 29, item 3: the README main job's recipe on hardware-v2 behind the shield with both safety signals (refused
# actions stored as failures, the risk critic) and the adaptive risk warning chosen on calibration plant seeds
# (shield.risk_quantile=0.99 over 2000 steps: ./README.md, "The adaptive threshold"). Seed 0 sits beside the same
# recipe without the shield (adaptive_threshold.sh's run, results/main_recipe_v2_run: the same seed, plant, MPC and
# data, whose MPC data it reuses); other seeds collect their own.
# Does the share of steps the shield takes over fall over training, and how many training drops are left?
#   RUN_DIR=/work/runs/shield_v2 bash experiments/safety_learning/shielded_main_recipe.sh
#   SEED=1 RUN_DIR=/work/runs/shield_v2_seed1 bash experiments/safety_learning/shielded_main_recipe.sh
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
SEED=${SEED:-0}
UNSHIELDED=${UNSHIELDED:-/work/runs/risk_v2}  # adaptive_threshold.sh's RUN_DIR (seed 0)
PY=${PY:-.venv/bin/python}
OUT=experiments/safety_learning/results
mkdir -p "$RUN_DIR"
if [ "$SEED" = 0 ] && [ ! -d "$RUN_DIR/mpc_data" ] && [ -d "$UNSHIELDED/mpc_data" ]; then cp -r "$UNSHIELDED/mpc_data" "$RUN_DIR/"; fi
MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$SEED" --run-dir "$RUN_DIR" env.gap=hardware-v2 \
  mpc.w_overspeed=1 train:online.total_steps=6000 train:shield.enabled=true train:shield.learn_from_refusals=true \
  train:shield.refusal_reward=null train:shield.risk_critic=true train:shield.risk_quantile=0.99
files="$OUT/shielded_main_recipe_v2_seed$SEED"
mkdir -p "$files"
for f in evaluations.csv summary.json final.json drops.csv best.json; do cp "$RUN_DIR/online/full_seed$SEED/$f" "$files/"; done
cp "$RUN_DIR/report.md" "$RUN_DIR/curves.png" "$files/"
cp "$RUN_DIR/mpc_data/summary.json" "$files/mpc_data_summary.json"
beside=()
[ "$SEED" = 0 ] && beside=(--unshielded "$OUT/main_recipe_v2_run")
"$PY" experiments/safety_learning/shield_share.py "$files" "${beside[@]}" --window 2 --out "$OUT/shield_share_main_recipe_v2_seed$SEED"
