#!/usr/bin/env bash
# The testbed's base run (critic_conservatism/run.sh VARIANT=base: the main job's small scale on hardware-like over
# 10 online minutes) again, with the learner kept at every periodic evaluation (train:snapshot_steps, every 600
# steps), so that each evaluated learner can take the 1000-rotation test afterwards (long_alone.py --checkpoint).
# The testbed is deterministic: its evaluations.csv must match the base run's (../critic_conservatism/results);
# learner.threads=null keeps the one torch thread of OMP_NUM_THREADS=1, as those runs had (before learner.threads=auto).
#   SEED=71000 RUN_DIR=/work/runs/long/snap_seed71000 bash experiments/long_run_drops/snapshots.sh
# Copy a finished run's mpc_data/ into RUN_DIR first to skip the MPC's collection (it is deterministic per seed).
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
SEED=${SEED:?set SEED}
PY=${PY:-.venv/bin/python}
OUT=experiments/long_run_drops/results/snapshots_seed$SEED
mkdir -p "$RUN_DIR" "$OUT"
OMP_NUM_THREADS=1 MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$SEED" --run-dir "$RUN_DIR" \
  env.gap=hardware-like mpc.w_overspeed=1 train:online.total_steps=6000 train:shield.risk_critic=true \
  evaluate:evaluate.video=null train:learner.threads=null \
  "train:snapshot_steps=[600,1200,1800,2400,3000,3600,4200,4800,5400,6000]"
for f in evaluations.csv summary.json final.json best.json; do
  cp "$RUN_DIR/online/full_seed$SEED/$f" "$OUT/"
done
