#!/usr/bin/env bash
# Issue 29, item 2: the risk critic's warning with a fixed threshold and with the adaptive rule (shield.risk_quantile),
# from a run whose policy learns to rotate: the README main job's recipe on hardware-v2 with the risk critic on.
# The rule is chosen on calibration plant seeds (71000 on), read on held-out ones (50000 on) and on the stress plant
# (kept out of every choice). Run from the repository root; RUN_DIR holds the run (not committed).
set -euo pipefail
RUN_DIR=${RUN_DIR:-/work/runs/risk_v2}
STEPS=${STEPS:-20000}
PY=${PY:-.venv/bin/python}
OUT=experiments/safety_learning/results
RULES=(--thresholds 0.01,0.02,0.05,0.1,0.3,0.5 --quantiles 0.9,0.95,0.98,0.99,0.995 --window 2000)
if [ ! -d "$RUN_DIR/online/full_seed0/checkpoint" ]; then
  MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --run-dir "$RUN_DIR" env.gap=hardware-v2 mpc.w_overspeed=1 \
    train:shield.risk_critic=true train:online.total_steps=6000
fi
CKPT="$RUN_DIR/online/full_seed0/checkpoint"
for split in calibration:hardware-v2:71000 heldout:hardware-v2:50000 stress:stress:50000; do
  IFS=: read -r name gap seed <<< "$split"
  log="$RUN_DIR/risk_log_${name}.pt"
  source_args=(--collect-steps "$STEPS" --gap "$gap" --seed "$seed" --save-log "$log")
  [ -f "$log" ] && source_args=(--log "$log")
  "$PY" experiments/safety_learning/measure_risk_warning.py --checkpoint "$CKPT" "${source_args[@]}" "${RULES[@]}" \
    --out "$OUT/main_recipe_v2_${name}.json" | tail -n 12
done
"$PY" experiments/safety_learning/risk_table.py "$OUT/main_recipe_v2_calibration.json" "$OUT/main_recipe_v2_heldout.json" \
  --out "$OUT/main_recipe_v2_heldout.md"
"$PY" experiments/safety_learning/risk_table.py "$OUT/main_recipe_v2_calibration.json" "$OUT/main_recipe_v2_stress.json" \
  --out "$OUT/main_recipe_v2_stress.md"
