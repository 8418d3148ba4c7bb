#!/usr/bin/env bash
# Issue 31: a cheaper online stage for the README's main job, chosen on a calibration seed (70003; the reported
# seeds are 0-5). Each candidate is the main job with stage overrides (every setting that differs from
# config/scales.yaml's small, which is C; the MPC evaluated beside the policy as it was then);
# side by side, one torch thread each:
#   RUN_ROOT=/work/runs/demo_budget bash experiments/demo_budget/calibrate.sh A B
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_ROOT=$(realpath -m "${RUN_ROOT:?set RUN_ROOT (outside the repository)}")
SEED=${SEED:-70003}
# the first round's common settings: 4 online minutes at UTD 2 on the paper's minibatch, evaluated every 400 steps
# and beside 2 MPC episodes as the main job was then
ROUND1="train:online.total_steps=2400 train:online.utd=2 train:online.actor_every=2 train:online.batch_size=256 train:eval.every_steps=400 train:schedule.ramp_steps=800 train:checkpoint_every_steps=400 evaluate:evaluate.mpc_episodes=2"
declare -A CANDIDATE=(
  # UTD 2 (one actor update per step, as in the former job), 4 online minutes, the actor's lr warm-up over the run's actor updates
  [A]="$ROUND1 train:optim.critic_lr=3e-5 train:optim.actor_warmup_updates=2400"
  # the same with the paper's warm-up (200k actor updates: the lr stays near 0 over so short a run)
  [B]="$ROUND1 train:optim.critic_lr=3e-5 train:optim.actor_warmup_updates=200000"
  # B with the former demo's summed step sizes (3600 steps at UTD 4) in a third of its critic updates: Adam's
  # step scales with the lr, so the critic lr x3 (the Polyak factor stays: the shipped learner fixes sac.tau);
  # the actor's warm-up so that its summed lr over 2400 actor updates is that of 3600 under the 200k warm-up
  # (200000 x (2400/3600)^2)
  [C]="$ROUND1 train:optim.critic_lr=9e-5 train:optim.actor_warmup_updates=88900"
  # half-way: the critic lr x2
  [D]="$ROUND1 train:optim.critic_lr=6e-5 train:optim.actor_warmup_updates=88900"
  # the former main job (3600 steps at UTD 4) on the calibration seed: the reference
  [E]="train:online.total_steps=3600 train:online.utd=4 train:online.actor_every=4 train:online.batch_size=256 train:optim.critic_lr=3e-5 train:optim.actor_warmup_updates=200000 train:eval.every_steps=600 train:schedule.ramp_steps=1200 train:checkpoint_every_steps=600 evaluate:evaluate.mpc_episodes=2"
  # C with half its actor updates (one per 4 critic updates), the warm-up scaled as for C (200000 x (1200/3600)^2):
  # the actor costs about a third of an update every other critic update
  [F]="train:online.batch_size=256 train:online.actor_every=4 train:optim.actor_warmup_updates=22200 evaluate:evaluate.mpc_episodes=2"
  # C with half the minibatch (128 rows): about half the cost of every update, noisier gradients
  [G]="train:online.batch_size=128 evaluate:evaluate.mpc_episodes=2"
)
for name in "$@"; do
  [[ -v CANDIDATE[$name] ]] || { echo "unknown candidate $name (known: ${!CANDIDATE[*]})"; exit 2; }
  # shellcheck disable=SC2086
  OMP_NUM_THREADS=1 MUJOCO_GL=egl nice -n 5 .venv/bin/python examples/rotation/run_all.py --scale small --seed "$SEED" \
    --run-dir "$RUN_ROOT/$name" ${CANDIDATE[$name]} > "$RUN_ROOT/$name.log" 2>&1 &
done
wait
