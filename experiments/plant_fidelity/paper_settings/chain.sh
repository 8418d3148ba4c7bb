#!/usr/bin/env bash
# The paper's pipeline on the calibrated plant (issue 28, deliverable 3), one stage after another, resumable: rerun
# the same line after a stop and every finished stage is skipped (each script resumes or skips its own outputs).
#   W_OVERSPEED=3 RUN_DIR=/work/runs_fidelity/hardware_v2_paced bash experiments/plant_fidelity/paper_settings/chain.sh
# Stages: 20 MPC trajectories on the plant (seed 0, the MPC paced by mpc.w_overspeed), BC alone (its actor is the
# pretrained policy: Soft-SARSA trains only the critics) and its policy-only reach (plant seed 100), the full
# pretraining (the paper's 12k BC + 50k Soft-SARSA steps), then the online stage with the paper's exploration at
# the UTD this 2-core machine allows (UTD, ONLINE_STEPS below; the paper's UTD is 8 and its window 27,000 steps).
set -euo pipefail
cd "$(dirname "$0")/../../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
GAP=${GAP:-hardware-v2}
W=${W_OVERSPEED:?set W_OVERSPEED (the MPC pace chosen on calibration seeds)}
UTD=${UTD:-1}
ONLINE_STEPS=${ONLINE_STEPS:-12000}
SEEDS=${SEEDS:-0}
SHARED_PRETRAIN=${SHARED_PRETRAIN:-0}  # 1: every online seed starts from seed 0's pretraining (one pretraining of ~30-60 min)
PY=".venv/bin/python"
CAL=experiments/plant_fidelity/calibration
mkdir -p "$RUN_DIR"
common=(env.gap="$GAP" mpc.w_overspeed="$W" run_dir="$RUN_DIR")
export MUJOCO_GL=egl
echo "== collect $(date)"
$PY examples/rotation/collect_mpc_data.py "${common[@]}" seed=0
echo "== BC alone, then its reach $(date)"
OMP_NUM_THREADS=1 $PY examples/rotation/pretrain.py "${common[@]}" seed=0 pretrain_dir=pretrain_bc pretrain.sarsa_steps=0
name="${GAP}-paced_pretrained_on_${GAP}"
[ -f "$CAL/results/pretrained_reach_$name.json" ] || \
  $PY $CAL/pretrained_reach.py "$RUN_DIR/pretrain_bc/learner.pt" --gap "$GAP" --name "$name"
for seed in $SEEDS; do
  pretrain_dir=pretrain; pretrain_seed=0
  if [ "$seed" != 0 ] && [ "$SHARED_PRETRAIN" != 1 ]; then pretrain_dir=pretrain_seed$seed; pretrain_seed=$seed; fi
  echo "== pretrain seed $pretrain_seed ($pretrain_dir) $(date)"
  OMP_NUM_THREADS=1 $PY examples/rotation/pretrain.py "${common[@]}" seed="$pretrain_seed" pretrain_dir=$pretrain_dir
  echo "== online seed $seed $(date)"
  OMP_NUM_THREADS=1 $PY examples/rotation/train_online.py "${common[@]}" seed="$seed" pretrain_dir=$pretrain_dir \
    online.utd="$UTD" online.actor_every="$UTD" online.total_steps="$ONLINE_STEPS"
done
echo "== done $(date)"
