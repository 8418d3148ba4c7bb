#!/usr/bin/env bash
# After chain.sh has collected and pretrained: more online seeds and the ablations on the calibrated plant (issue 28,
# deliverable 3), each resumable (rerun the same line after a stop: finished runs are skipped, stopped ones resume).
#   W_OVERSPEED=1 RUN_DIR=/work/runs/fidelity SEEDS="1 2" ABLATIONS="no_pretrain no_guidance" \
#     bash experiments/plant_fidelity/paper_settings/more.sh
# Every online seed starts from chain.sh's pretraining (<run_dir>/pretrain, seed 0); the ablations run on seed 0.
# Then the final evaluation of the runs it names: 20 policy-only rotation episodes and 1000 rotations in a row, capped at LONG_CAP
# steps (EVALUATE=1).
set -euo pipefail
cd "$(dirname "$0")/../../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (the one chain.sh used)}")
GAP=${GAP:-hardware-v2}
W=${W_OVERSPEED:?set W_OVERSPEED (as for chain.sh)}
UTD=${UTD:-1}
ONLINE_STEPS=${ONLINE_STEPS:-27000}
SEEDS=${SEEDS:-}
ABLATIONS=${ABLATIONS:-}
EVALUATE=${EVALUATE:-0}
LONG_CAP=${LONG_CAP:-36000}  # the 1000-rotation test's cap in steps (1 simulated hour: a stalled policy would run for hours)
PY=".venv/bin/python"
common=(env.gap="$GAP" mpc.w_overspeed="$W" run_dir="$RUN_DIR")
# every run but no_pretrain, replay_only and rl_only starts from chain.sh's pretraining
if [ -n "$SEEDS" ] || [ -n "$(echo "$ABLATIONS" | tr ' ' '\n' | grep -vxE 'no_pretrain|replay_only|rl_only|')" ]; then
  [ -f "$RUN_DIR/pretrain/learner.pt" ] || { echo "no $RUN_DIR/pretrain/learner.pt: run chain.sh first"; exit 1; }
fi
online() {  # online <ablation> <seed>
  echo "== online $1 seed $2 $(date)"
  OMP_NUM_THREADS=1 $PY examples/rotation/train_online.py "${common[@]}" ablation="$1" seed="$2" \
    online.utd="$UTD" online.actor_every="$UTD" online.total_steps="$ONLINE_STEPS"
}
evaluate() {  # evaluate <ablation> <seed>: once, after its training finished (the shield runs evaluate elsewhere)
  local run="$RUN_DIR/online/$1_seed$2"
  [ -f "$run/summary.json" ] && [ ! -f "$run/final.json" ] || return 0
  echo "== evaluate $1 seed $2 $(date)"
  OMP_NUM_THREADS=1 $PY examples/rotation/evaluate.py "${common[@]}" ablation="$1" seed="$2" \
    evaluate.episodes=20 evaluate.consecutive_rotations=1000 evaluate.consecutive_max_steps="$LONG_CAP"
}
evaluate_named() {  # the final evaluation of every run this call names (EVALUATE=1)
  [ "$EVALUATE" = 1 ] || return 0
  for seed in $SEEDS; do evaluate full "$seed"; done
  for ablation in $ABLATIONS; do evaluate "$ablation" 0; done
}
evaluate_named  # a finished run's evaluation first: it does not wait for the next training
for seed in $SEEDS; do online full "$seed"; done
for ablation in $ABLATIONS; do online "$ablation" 0; done
evaluate_named
echo "== done $(date)"
