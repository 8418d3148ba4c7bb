#!/usr/bin/env bash
# One variant of the demo's online stage, for choosing the demo's scale by measurement: the small scale's
# online settings as they were before the collapse experiments (2400 steps at UTD 4, ramp 1200, the pretrained
# std 0.3; the small scale now runs 3600 steps at std 0.05) plus the given overrides, so that the commands in
# experiments/{demo_scale,actor_delay,collapse} reproduce their runs; from the shipped learner and the demo's MPC data (made by the
# README's main job in runs/demo), then the demo's final evaluation (5 policy-only episodes; the MPC is left out: the main job measures it).
# One torch thread, so another run or the test suite can share the machine.
#   bash experiments/demo_scale/demo_variant.sh ramp2400 0 schedule.ramp_steps=2400
# Results: runs/demo_variants/online/<name>_seed<seed>/ (evaluations.csv, evaluation.json) and <name>_seed<seed>.log
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
name=$1 seed=$2; shift 2
RUN_DIR=$(realpath -m "${RUN_DIR:-runs/demo_variants}")
SRC=${SRC:-runs/demo}
mkdir -p "$RUN_DIR"
[ -d "$RUN_DIR/mpc_data" ] || cp -r "$SRC/mpc_data" "$RUN_DIR/"
[ -d "$RUN_DIR/pretrain" ] || cp -r "$SRC/pretrain" "$RUN_DIR/"
PY="$PWD/.venv/bin/python"
SMALL=(online.total_steps=2400 online.utd=4 online.actor_every=4 eval.every_steps=600 eval.episodes=3
       schedule.ramp_steps=1200 checkpoint_every_steps=600)
run="${name}_seed${seed}"
(cd examples/rotation && OMP_NUM_THREADS=1 MUJOCO_GL=egl $PY train_online.py run_dir="$RUN_DIR" seed="$seed" \
   run_name="$run" "${SMALL[@]}" "$@" \
 && OMP_NUM_THREADS=1 MUJOCO_GL=egl $PY evaluate.py run_dir="$RUN_DIR" seed="$seed" run_name="$run" \
   evaluate.episodes=5 evaluate.mpc_episodes=0) > "$RUN_DIR/$run.log" 2>&1
