#!/usr/bin/env bash
# Issue 29, item 3: which of the shield's signals makes the policy stop rotating? shielded_main_recipe.sh (every
# signal on) collapsed on seeds 1 and 2; this runs the same recipe with one thing changed (VARIANT):
#   unshielded       no shield (the risk critic still trains, as in adaptive_threshold.sh's seed-0 run): does the
#                    seed collapse without any shield?
#   no_refusals      the shield and its 0.99-quantile risk warning, but refused actions are not stored as failures
#   no_risk_warning  the shield storing refusals as failures, but warning on the twin's look-ahead alone
#   all              every signal on, as shielded_main_recipe.sh (now with the per-signal intervention counts); the
#                    refusals at the full drop penalty (shield.refusal_reward=null), the default before this ablation
#   lookahead_refusals  every signal on, but only the twin's look-ahead refusals are stored as failures
#                    (shield.refusal_causes=[lookahead]): the risk warning's takeovers stay, its refusals are not data
#   mild_refusals    every signal on, each refusal stored with a tenth of the drop penalty (shield.refusal_reward=-5)
#   unseen_refusals  every signal on, each refusal stored with just above the drop penalty (shield.refusal_reward=-49):
#                    the actor's critics see nearly the full penalty, but the risk critic (failures: a terminal
#                    reward at or below the drop penalty) no longer counts refusals as drops; this parts the two
#                    effects mild_refusals mixes
#   penalty_refusals every signal on, each refusal stored as mild_refusals does but not as the end of an episode
#                    (shield.refusal_terminal=false): it bootstraps from the twin's next observation, a penalty on
#                    the refused action alone
# GAP (default hardware-v2) is the plant; a run on another one gets the plant's name in its folder.
# The same threading as the runs it is compared with (one torch thread, two runs side by side):
#   VARIANT=unshielded SEED=1 RUN_DIR=/work/runs/ablation/unshielded_seed1 bash experiments/safety_learning/collapse_ablation.sh
# Its small files go to results/collapse_ablation/<VARIANT>_seed<SEED>/ (with the shield's share per 2-minute window,
# shield_share.md, for the shielded variants); shielded_summary.py sets them side by side.
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:?set RUN_DIR (outside the repository)}")
SEED=${SEED:?set SEED}
VARIANT=${VARIANT:?set VARIANT (unshielded, no_refusals, no_risk_warning, all, lookahead_refusals, mild_refusals, unseen_refusals or penalty_refusals)}
GAP=${GAP:-hardware-v2}
PY=${PY:-.venv/bin/python}
case "$VARIANT" in
  unshielded) overrides=(train:shield.risk_critic=true) ;;
  no_refusals) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=false
                          train:shield.risk_critic=true train:shield.risk_quantile=0.99) ;;
  no_risk_warning) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true
                              train:shield.refusal_reward=null train:shield.risk_critic=true) ;;
  all) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true train:shield.refusal_reward=null
                  train:shield.risk_critic=true train:shield.risk_quantile=0.99) ;;
  lookahead_refusals) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true
                                 train:shield.refusal_reward=null "train:shield.refusal_causes=[lookahead]"
                                 train:shield.risk_critic=true
                                 train:shield.risk_quantile=0.99) ;;
  mild_refusals) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true train:shield.refusal_reward=-5
                            train:shield.risk_critic=true train:shield.risk_quantile=0.99) ;;
  unseen_refusals) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true train:shield.refusal_reward=-49
                              train:shield.risk_critic=true train:shield.risk_quantile=0.99) ;;
  penalty_refusals) overrides=(train:shield.enabled=true train:shield.learn_from_refusals=true
                               train:shield.refusal_reward=-5 train:shield.refusal_terminal=false
                               train:shield.risk_critic=true train:shield.risk_quantile=0.99) ;;
  *) echo "VARIANT must be unshielded, no_refusals, no_risk_warning, all, lookahead_refusals, mild_refusals," \
          "unseen_refusals or penalty_refusals, not '$VARIANT'" >&2
     exit 2 ;;
esac
OUT=experiments/safety_learning/results/collapse_ablation/${VARIANT}_seed$SEED
[ "$GAP" = hardware-v2 ] || OUT=experiments/safety_learning/results/collapse_ablation/${GAP}_${VARIANT}_seed$SEED
mkdir -p "$RUN_DIR" "$OUT"
OMP_NUM_THREADS=1 MUJOCO_GL=egl "$PY" examples/rotation/run_all.py --scale small --seed "$SEED" --run-dir "$RUN_DIR" \
  env.gap="$GAP" mpc.w_overspeed=1 train:online.total_steps=6000 "${overrides[@]}" evaluate:evaluate.video=null
for f in evaluations.csv summary.json final.json drops.csv best.json; do
  if [ -f "$RUN_DIR/online/full_seed$SEED/$f" ]; then cp "$RUN_DIR/online/full_seed$SEED/$f" "$OUT/"; fi
done
cp "$RUN_DIR/report.md" "$RUN_DIR/curves.png" "$OUT/"
cp "$RUN_DIR/mpc_data/summary.json" "$OUT/mpc_data_summary.json"
if [ "$VARIANT" != unshielded ]; then
  "$PY" experiments/safety_learning/shield_share.py "$OUT" --window 2 --out "$OUT/shield_share"
fi
