#!/usr/bin/env bash
# Issue 29, item 3: the full method behind the shield with both safety signals on (refused actions stored as
# failures, a risk critic trained beside SAC), on the calibrated plant, beside the same run without the shield
# (plant_fidelity/paper_settings/chain.sh's full_seed<k>: the same MPC data, pretraining, seed and UTD). Resumable.
#   W_OVERSPEED=1 RUN_DIR=/work/runs/fidelity SEED=0 ONLINE_STEPS=12000 bash experiments/safety_learning/shield_learning.sh
# Then the risk critic's warning on plant steps it never learned from: thresholds read on calibration plant seeds
# (71000 on), reported on held-out ones (50000 on), each 20,000 steps of the run's deterministic actor. The logs are
# kept in RUN_DIR, so that other thresholds can be read from them (measure_risk_warning.py --log ... --thresholds ...).
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (the one chain.sh used: it holds mpc_data/ and pretrain/)}")
GAP=${GAP:-hardware-v2}
W=${W_OVERSPEED:?set W_OVERSPEED (as for chain.sh)}
SEED=${SEED:-0}
UTD=${UTD:-1}
ONLINE_STEPS=${ONLINE_STEPS:-12000}
PY=".venv/bin/python"
HERE=experiments/safety_learning
name=shield_learn_seed$SEED
[ -f "$RUN_DIR/pretrain/learner.pt" ] || { echo "no $RUN_DIR/pretrain/learner.pt: run chain.sh first"; exit 1; }
echo "== online $name $(date)"
OMP_NUM_THREADS=1 $PY examples/rotation/train_online.py env.gap="$GAP" mpc.w_overspeed="$W" run_dir="$RUN_DIR" \
  run_name=$name seed="$SEED" online.utd="$UTD" online.actor_every="$UTD" online.total_steps="$ONLINE_STEPS" \
  shield.enabled=true shield.learn_from_refusals=true shield.refusal_reward=null shield.risk_critic=true
for split in calibration:71000 heldout:50000; do
  label=${split%%:*}; seed=${split##*:}
  out=$HERE/results/${GAP}_${name}_$label.json
  [ -f "$out" ] && continue
  echo "== risk warning on $label seeds ($seed on) $(date)"
  OMP_NUM_THREADS=1 $PY $HERE/measure_risk_warning.py --checkpoint "$RUN_DIR/online/$name/checkpoint" \
    --collect-steps 20000 --gap "$GAP" --seed "$seed" --out "$out" --save-log "$RUN_DIR/risk_${name}_$label.pt"
done
echo "== done $(date)"
