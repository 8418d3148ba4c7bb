#!/usr/bin/env bash
# Issue 28, deliverable 3's reorientation: examples/reorientation's pipeline (MPC data for about 7 simulated
# minutes, the paper's BC + Soft-SARSA pretraining, 45 online minutes with guidance, evaluation until 100
# successes) on the calibrated plant, with the MPC paced as for rotation and the UTD this 2-core machine allows.
# Resumable: rerun the same line after a stop (collection and training resume, pretraining resumes or is skipped).
#   W_OVERSPEED=1 RUN_DIR=/work/runs/fidelity_reorientation bash experiments/plant_fidelity/paper_settings/reorientation.sh
# Results: <RUN_DIR>/online/full_seed<SEED>/{evaluations.csv,final.json}; copy_results.py copies them here.
set -euo pipefail
cd "$(dirname "$0")/../../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
GAP=${GAP:-hardware-v2}
W=${W_OVERSPEED:?set W_OVERSPEED (the MPC pace chosen on calibration seeds, as for chain.sh)}
UTD=${UTD:-1}
SEED=${SEED:-0}
export MUJOCO_GL=egl OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
every=()
for stage in collect pretrain train evaluate; do every+=("$stage:env.gap=$GAP" "$stage:mpc.w_overspeed=$W"); done
echo "== reorientation on $GAP, seed $SEED $(date)"
.venv/bin/python examples/reorientation/run_reorientation.py --run-dir "$RUN_DIR" --seed "$SEED" "${every[@]}" \
  train:online.utd="$UTD" train:online.actor_every="$UTD"
echo "== done $(date)"
