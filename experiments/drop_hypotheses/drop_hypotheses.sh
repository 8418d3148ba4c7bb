#!/usr/bin/env bash
# Hypothesis runs for the drop gap: the full method at the grid's UTD 2 over the first MINUTES online minutes,
# from the paper-scale MPC data and pretrained learner of runs/paper (collect_mpc_data.py + pretrain.py with
# their defaults), one run per variant, all in the background with one torch thread each (THREADS=2 for one run alone):
#   baseline   the defaults (the paper's reward and warm-up)
#   speedcap   rotation beyond 60 deg/s earns no reward (the paper's policy turns at 55 deg/s)
#   warmupgrad the actor's warm-up counted in gradient steps (critic updates), not actor updates
#   utd4       UTD 4 instead of 2 (actor every 4 critic updates: the same actor updates per env step)
#   shielded   collection behind the MPC safety shield (shield.enabled=true: its MPC chunks count as the MPC's)
#   std135     online collection starts at std 0.135 instead of the pretrained 0.3 (online.start_std: the std at
#              which the pretrained policy's entropy on the MPC data is SAC's target, -16)
#   std05      online collection starts at std 0.05 (experiments/exploration_noise: the pretrained policy sampled at
#              0.3 drops in 10 of 10 episodes on the plant, at 0.05 in 4 of 10, its mean action in 1 of 10)
#   std05_ent32 as std05, with SAC's target entropy at -32 (the pretrained policy's entropy at std 0.05) instead of
#              -16, so that the temperature does not raise the noise back to the entropy of std 0.135: the
#              exploration=low_noise preset (config/exploration/low_noise.yaml)
#   bash experiments/drop_hypotheses/drop_hypotheses.sh baseline speedcap warmupgrad
# Results: runs/drop_hypotheses/online/<variant>/ (evaluations.csv, drops.csv); WAIT=1 waits for them.
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:-runs/drop_hypotheses}")
SRC=${SRC:-runs/paper}
MINUTES=${MINUTES:-15}
mkdir -p "$RUN_DIR"
[ -d "$RUN_DIR/mpc_data" ] || cp -r "$SRC/mpc_data" "$RUN_DIR/"
[ -d "$RUN_DIR/pretrain" ] || cp -r "$SRC/pretrain" "$RUN_DIR/"
PY="$PWD/.venv/bin/python"
for variant in "$@"; do
  case $variant in
    baseline) extra=() ;;
    speedcap) extra=(env.reward_speed_cap_deg_s=60) ;;
    warmupgrad) extra=(optim.actor_warmup_unit=gradient_steps) ;;
    utd4) extra=(online.utd=4 online.actor_every=4) ;;
    shielded) extra=(shield.enabled=true) ;;
    std135) extra=(online.start_std=0.135) ;;
    std05) extra=(online.start_std=0.05) ;;
    std05_ent32) extra=(exploration=low_noise) ;;  # online.start_std=0.05 sac.target_entropy=-32
    *) echo "unknown variant $variant (baseline | speedcap | warmupgrad | utd4 | shielded | std135 | std05 | std05_ent32)" >&2; exit 2 ;;
  esac
  (cd examples/rotation && OMP_NUM_THREADS=${THREADS:-1} MUJOCO_GL=egl $PY train_online.py run_dir="$RUN_DIR" seed=0 \
     run_name="$variant" online.utd=2 online.actor_every=2 online.total_steps=$((MINUTES * 600)) "snapshot_steps=[]" \
     "${extra[@]}" && $PY ../results/drop_report.py "$RUN_DIR/online/$variant") > "$RUN_DIR/$variant.log" 2>&1 &
  echo "started $variant (pid $!, log $RUN_DIR/$variant.log)"
done
[ "${WAIT:-0}" = 1 ] && wait
exit 0
