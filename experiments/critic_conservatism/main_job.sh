#!/usr/bin/env bash
# The README's main job (run_all.py --scale small) with the refinement that removed the collapse in run.sh's testbed
# (VARIANT=refined: the shipped learner's critics first fitted to this run's own MPC data, 1000 Soft-SARSA steps at
# lr 1e-4, the actor untouched), or as it is (VARIANT=as_is), on a seed; one torch thread, two runs side by side:
#   VARIANT=refined SEED=70009 RUN_DIR=/work/runs/cql/main_refined_seed70009 bash experiments/critic_conservatism/main_job.sh
# Its small files go to results/main_job/<VARIANT>_seed<SEED>/. No video: it is not a measurement.
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
SEED=${SEED:?set SEED}
VARIANT=${VARIANT:?set VARIANT (as_is or refined)}
PY=${PY:-.venv/bin/python}
case "$VARIANT" in
  as_is) args=() ;;
  refined) args=(--from-scratch "pretrain:pretrain.init_from=$PWD/examples/rotation/pretrained/hex45_seed0.pt"
                 pretrain:pretrain.bc_steps=0 pretrain:pretrain.sarsa_steps=1000 pretrain:pretrain.sarsa_lr=1e-4
                 pretrain:pretrain.log_every=100) ;;
  *) echo "VARIANT must be as_is or refined, not '$VARIANT'" >&2; exit 2 ;;
esac
OUT=experiments/critic_conservatism/results/main_job/${VARIANT}_seed$SEED
mkdir -p "$RUN_DIR" "$OUT"
OMP_NUM_THREADS=1 MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$SEED" --run-dir "$RUN_DIR" \
  "${args[@]}" evaluate:evaluate.video=null
for f in evaluations.csv summary.json final.json drops.csv best.json; do
  if [ -f "$RUN_DIR/online/full_seed$SEED/$f" ]; then cp "$RUN_DIR/online/full_seed$SEED/$f" "$OUT/"; fi
done
cp "$RUN_DIR/report.md" "$RUN_DIR/curves.png" "$OUT/"
cp "$RUN_DIR/mpc_data/summary.json" "$OUT/mpc_data_summary.json"
