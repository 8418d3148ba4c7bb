#!/usr/bin/env bash
# Issue 31: a steadier end for the README's main job. Its seed 0 ended 2/5, slower than the MPC, after the learner's
# rounding changed (../demo_seeds/sigmoid_tanh): the run ends inside the dip that ../collapse describes. Candidates
# run on calibration seeds (70003-70005; the reported seeds are 0 and 3-5), each the main job with stage overrides,
# two side by side, one torch thread each. Every run keeps a snapshot of its learner at each periodic evaluation, so
# that a deployment rule over the evaluations ("the best one so far") can be judged afterwards on the same runs
# (select.sh) without training again. No video: it is not a measurement.
#   RUN_ROOT=/work/runs/demo_steady bash experiments/demo_steady/calibrate.sh C H
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_ROOT=$(realpath -m "${RUN_ROOT:?set RUN_ROOT (outside the repository)}")
SEEDS=${SEEDS:-70003 70004 70005}
COMMON="train:snapshot_steps=[600,1200,1800,2400] evaluate:evaluate.video=null"
declare -A CANDIDATE=(
  # the main job as it is (config/scales.yaml's small)
  [C]=""
  # the entropy target of exploration=low_noise (-32, the entropy of std 0.05 on the MPC states): the temperature
  # then no longer raises the noise toward SAC's default target (-16, about std 0.135), which at the paper's scale
  # shortened the dip and cut the drops (../collapse, std05_ent32)
  [H]="train:sac.target_entropy=-32"
)
mkdir -p "$RUN_ROOT"
for seed in $SEEDS; do
  for name in "$@"; do
    [[ -v CANDIDATE[$name] ]] || { echo "unknown candidate $name (known: ${!CANDIDATE[*]})"; exit 2; }
    # shellcheck disable=SC2086
    OMP_NUM_THREADS=1 MUJOCO_GL=egl nice -n 5 .venv/bin/python examples/rotation/run_all.py --scale small \
      --seed "$seed" --run-dir "$RUN_ROOT/$name/seed$seed" $COMMON ${CANDIDATE[$name]} \
      > "$RUN_ROOT/$name.seed$seed.log" 2>&1 &
  done
  wait
done
