#!/usr/bin/env bash
# Does a critic fitted to the run's own plant, or a conservative one, stop the policy's collapse? The testbed is
# collapse_ablation.sh's unshielded run on hardware-like (the main job's small scale over 10 online minutes,
# mpc.w_overspeed=1), where every seed so far stopped rotating from minute 2 to about 6. VARIANT:
#   base      that run as it is: the shipped paper-scale learner, online from it
#   sarsa     the shipped learner first refined on this run's own MPC data by Soft-SARSA alone (STEPS steps): the
#             control for what the refinement itself does
#   (cql<W> and margin<W>, the refinement with a conservative term, ran at commit 6a582b3; the terms left the library
#   with this experiment's negative result: see README.md)
#   ramp<N>   no refinement; the MPC's guidance over N steps (train:schedule.ramp_steps=N; the small scale's 800 ends
#             it at minute 1.3, just before every collapse so far; the paper's is 6000), e.g. ramp6000
#   clr<X>    no refinement; the critics' online learning rate X (train:optim.critic_lr=X; the small scale's is 9e-5,
#             three times the paper's 3e-5), e.g. clr3e-5; clr9.00001e-5 is the control: a change with no
#             intended effect (1.00001 times the small scale's rate; clr8.99999e-5 the same below it), which
#             measures how far a run moves from base by chance
#   aw<N>     no refinement; the actor's learning-rate warm-up over N actor updates (train:optim.actor_warmup_updates=N;
#             the small scale's 88900; the paper's 200000, a learning rate 2.25 times lower at every update), e.g. aw200000
#   (fixedstd, the actor's std head not trained online, and nobackup, the critics' target without SAC's entropy
#   term, ran with online.fixed_std and sac.backup_entropy, which left the library with their negative result:
#   reproduce them at commit 0769361, see README.md)
#   or<X>     no refinement; the MPC buffer's share of each minibatch X (train:online.offline_ratio=X; the paper's 0.3;
#             RLPD's symmetric sampling is 0.5), e.g. or0.5
#   ent<X>    no refinement; SAC's entropy target X (train:sac.target_entropy=X; the small scale starts the online
#             std at 0.05 but keeps the paper's target -16, the entropy of std 0.135, so the temperature rises and
#             widens the noise during the run; -32 is std 0.05's, exploration=low_noise's), e.g. ent-32
#   continuous  no refinement; training episodes go on after each full rotation until a drop or the 90 s cap
#             (train:env.continuous=true), so the learner meets the states after a rotation that the 1000-rotation
#             test meets (issue 29: the long test's drops come from them; see ../long_run_drops)
# STEPS (default 1000) refinement steps at the critics' learning rate LR (default 3e-5, pretraining's).
# Two runs side by side, one torch thread each:
#   VARIANT=sarsa LR=1e-4 SEED=71000 RUN_DIR=/work/runs/cql/sarsa_lr1e-4_seed71000 bash experiments/critic_conservatism/run.sh
# Its small files go to results/<VARIANT>[_steps<STEPS>][_lr<LR>]_seed<SEED>/ (STEPS and LR named where not the defaults).
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
SEED=${SEED:?set SEED}
VARIANT=${VARIANT:?set VARIANT (base, continuous, sarsa, ramp<steps>, clr<rate>, aw<updates>, or<share> or ent<target>)}
STEPS=${STEPS:-1000}
LR=${LR:-3e-5}
PY=${PY:-.venv/bin/python}
refine=("pretrain:pretrain.init_from=$PWD/examples/rotation/pretrained/hex45_seed0.pt"
        pretrain:pretrain.bc_steps=0 "pretrain:pretrain.sarsa_steps=$STEPS" pretrain:pretrain.log_every=100
        "pretrain:pretrain.sarsa_lr=$LR")
flags=(--from-scratch)  # argparse takes the flag only before the overrides
case "$VARIANT" in
  base) overrides=() flags=() ;;
  continuous) overrides=(train:env.continuous=true) flags=() ;;
  sarsa) overrides=("${refine[@]}") ;;
  ramp*) steps=${VARIANT#ramp}
        [[ "$steps" =~ ^[0-9]+$ ]] || { echo "VARIANT ramp<N> needs an integer N, got '$VARIANT'" >&2; exit 2; }
        overrides=("train:schedule.ramp_steps=$steps") flags=() ;;
  clr*) rate=${VARIANT#clr}
        [[ "$rate" =~ ^[0-9.]+(e-?[0-9]+)?$ ]] || { echo "VARIANT clr<X> needs a number X, got '$VARIANT'" >&2; exit 2; }
        overrides=("train:optim.critic_lr=$rate") flags=() ;;
  aw*) updates=${VARIANT#aw}
        [[ "$updates" =~ ^[0-9]+$ ]] || { echo "VARIANT aw<N> needs an integer N, got '$VARIANT'" >&2; exit 2; }
        overrides=("train:optim.actor_warmup_updates=$updates") flags=() ;;
  or*) ratio=${VARIANT#or}
        [[ "$ratio" =~ ^0?\.[0-9]+$ ]] || { echo "VARIANT or<X> needs a share X in (0, 1), got '$VARIANT'" >&2; exit 2; }
        overrides=("train:online.offline_ratio=$ratio") flags=() ;;
  ent*) target=${VARIANT#ent}
        [[ "$target" =~ ^-?[0-9.]+$ ]] || { echo "VARIANT ent<X> needs a number X, got '$VARIANT'" >&2; exit 2; }
        overrides=("train:sac.target_entropy=$target") flags=() ;;
  *) echo "VARIANT must be base, continuous, sarsa, ramp<steps> (e.g. ramp6000), clr<rate> (e.g. clr3e-5), aw<updates> (e.g. aw200000), or<share> (e.g. or0.5) or ent<target> (e.g. ent-32), not '$VARIANT'" >&2
     exit 2 ;;
esac
NAME=$VARIANT
if [ "${#flags[@]}" -gt 0 ]; then  # a refinement: its steps and learning rate where not the defaults
  [ "$STEPS" = 1000 ] || NAME=${NAME}_steps$STEPS
  [ "$LR" = 3e-5 ] || NAME=${NAME}_lr$LR
fi
OUT=experiments/critic_conservatism/results/${NAME}_seed$SEED
mkdir -p "$RUN_DIR" "$OUT"
OMP_NUM_THREADS=1 MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$SEED" --run-dir "$RUN_DIR" "${flags[@]}" \
  env.gap=hardware-like mpc.w_overspeed=1 train:online.total_steps=6000 train:shield.risk_critic=true \
  evaluate:evaluate.video=null "${overrides[@]}"
for f in evaluations.csv summary.json final.json drops.csv best.json; do
  if [ -f "$RUN_DIR/online/full_seed$SEED/$f" ]; then cp "$RUN_DIR/online/full_seed$SEED/$f" "$OUT/"; fi
done
cp "$RUN_DIR/report.md" "$RUN_DIR/curves.png" "$OUT/"
cp "$RUN_DIR/mpc_data/summary.json" "$OUT/mpc_data_summary.json"
if [ -f "$RUN_DIR/pretrain/summary.json" ]; then cp "$RUN_DIR/pretrain/summary.json" "$OUT/pretrain_summary.json"; fi
