#!/usr/bin/env bash
# Hypothesis test for the early drift of the pretrained policy (the demo's collapse): the demo's online
# stage (small scale, from the shipped learner and the demo's MPC data) with critic-only updates for the
# first DELAY online steps, one run per DELAY:SEED, two at a time (experiments/demo_scale/demo_variant.sh, one torch thread
# each); then the demo's final evaluation (5 policy-only episodes). Results: runs/actor_delay/online/delay<D>_seed<S>/.
#   bash experiments/actor_delay/demo_actor_delay.sh 0:2 1200:0 1200:1 1200:2
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
export RUN_DIR=${RUN_DIR:-runs/actor_delay}
specs=("$@")
for ((i = 0; i < ${#specs[@]}; i += 2)); do
  for spec in "${specs[@]:i:2}"; do
    delay=${spec%%:*} seed=${spec##*:}
    bash experiments/demo_scale/demo_variant.sh "delay$delay" "$seed" online.actor_delay_steps="$delay" &
  done
  wait
done
