#!/usr/bin/env bash
# The ablation grid of issue 6 at UTD 2 (this 2-core machine cannot run UTD 8 for every 45-minute window):
# two runs at a time, one torch thread each. Resumable: rerun the same line after a stop.
#   bash scripts/grid_utd2.sh full:0 no_pretrain:0
set -euo pipefail
cd "$(dirname "$0")/.."
RUN_DIR=${RUN_DIR:-runs/grid_utd2}
for spec in "$@"; do
  ablation=${spec%%:*}; seed=${spec##*:}
  OMP_NUM_THREADS=1 MUJOCO_GL=egl nohup .venv/bin/python examples/rotation/train_online.py \
    run_dir="$PWD/$RUN_DIR" ablation="$ablation" seed="$seed" online.utd=2 online.actor_every=2 \
    > "$RUN_DIR/train_${ablation}_seed${seed}.log" 2>&1 &
  echo "started $ablation seed $seed (pid $!)"
done
