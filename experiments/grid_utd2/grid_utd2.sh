#!/usr/bin/env bash
# The ablation grid of issue 6 at UTD 2 (this 2-core machine cannot run UTD 8 for every 45-minute window):
# each ablation:seed runs in the background with one torch thread. Seeds other than 0 pretrain their own
# learner first (BC + Soft-SARSA on the same MPC data, in <run_dir>/pretrain_seed<k>/). Resumable: rerun
# the same line after a stop. WAIT=1 waits for the runs to end (to queue runs one after another).
# OVERRIDES adds Hydra overrides to every run; SHARED_PRETRAIN=1 starts every seed from <run_dir>/pretrain
# (the online stage's seeds only, without their own 30-minute pretraining).
#   bash experiments/grid_utd2/grid_utd2.sh full:0 no_pretrain:0
#   SHARED_PRETRAIN=1 RUN_DIR=runs/safety OVERRIDES=exploration=low_noise bash experiments/grid_utd2/grid_utd2.sh full:0 full:1 full:2
#   WAIT=1 bash experiments/grid_utd2/grid_utd2.sh replay_only:0 && WAIT=1 bash experiments/grid_utd2/grid_utd2.sh rl_only:0
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:-runs/grid_utd2}")
mkdir -p "$RUN_DIR"
PY=".venv/bin/python"
for spec in "$@"; do
  ablation=${spec%%:*}; seed=${spec##*:}
  pretrain_dir=pretrain; [ "$seed" = 0 ] || [ "${SHARED_PRETRAIN:-0}" = 1 ] || pretrain_dir=pretrain_seed$seed
  log="$RUN_DIR/train_${ablation}_seed${seed}.log"
  (
    if [ "$pretrain_dir" != pretrain ] && grep -q "pretrain: true" "examples/rotation/config/ablation/$ablation.yaml"; then
      # One pretraining per seed, even when two of its ablations start together (the second waits).
      flock "$RUN_DIR/.$pretrain_dir.lock" bash -c "[ -f '$RUN_DIR/$pretrain_dir/learner.pt' ] || OMP_NUM_THREADS=1 \
        $PY examples/rotation/pretrain.py run_dir='$RUN_DIR' seed=$seed pretrain_dir=$pretrain_dir"
    fi
    OMP_NUM_THREADS=1 MUJOCO_GL=egl $PY examples/rotation/train_online.py \
      run_dir="$RUN_DIR" ablation="$ablation" seed="$seed" pretrain_dir="$pretrain_dir" online.utd=2 online.actor_every=2 \
      ${OVERRIDES:-}
  ) > "$log" 2>&1 &
  echo "started $ablation seed $seed (pid $!, log $log)"
done
[ "${WAIT:-0}" = 1 ] && wait
exit 0
