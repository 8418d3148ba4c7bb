#!/usr/bin/env bash
# Issue 29's off-calibration target: the README main job's learned policy (trained on hardware-like) on the stress
# plant, a gap harsher than any preset that no choice of the project saw (torchrl_mpc.envs.reality_gap, "stress"):
# ROTATIONS rotations in a row alone, then behind the shield at its default settings (chosen on calibration seeds:
# experiments/shield_calibration), on the same plant seed. Resumable: a finished stage is skipped.
#   RUN_DIR=/work/runs/stress ROTATIONS=100 bash experiments/safety_learning/stress_plant.sh
# Then: python experiments/safety_learning/stress_report.py RUN_DIR/demo/online/full_seed0/stress.json
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
ROTATIONS=${ROTATIONS:-100}
export MUJOCO_GL=egl OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
echo "== the main job $(date)"
.venv/bin/python examples/rotation/run_all.py --scale small --run-dir "$RUN_DIR/demo"
out="$RUN_DIR/demo/online/full_seed0/stress.json"
if [ ! -f "$out" ]; then
  echo "== the stress plant, alone and behind the shield $(date)"
  .venv/bin/python examples/rotation/evaluate.py run_dir="$RUN_DIR/demo" env.gap=stress shield.enabled=true \
    evaluate.episodes=5 evaluate.consecutive_rotations="$ROTATIONS" evaluate.consecutive_max_steps=36000 \
    evaluate.time_to_fall_episodes=10 evaluate.output=stress.json
fi
echo "== done $(date)"
