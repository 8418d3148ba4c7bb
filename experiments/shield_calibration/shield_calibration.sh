#!/usr/bin/env bash
# Choosing the safety shield's settings on a calibration plant, not on the evaluation plant: the consecutive-
# rotation test, capped at STEPS steps (5 simulated minutes), with and without the shield, for each setting
# (lookahead:chunk_length[:edge]), on plant seeds set apart from the evaluation's (evaluate.seed_offset=777).
# The learner: the 45-minute asynchronous run of runs/paper (train_async.py; see docs/results.md).
#   bash experiments/shield_calibration/shield_calibration.sh 5:10 10:10 15:10 10:10:edge
# Results: experiments/shield_calibration/<setting>.json and results.md (the table; the logs beside them are not committed).
set -euo pipefail
cd "$(dirname "$0")/../.."  # the repository root
RUN_DIR=$(realpath -m "${RUN_DIR:-runs/paper}")
RUN_NAME=${RUN_NAME:-async_full_seed0}
STEPS=${STEPS:-3000}
OUT=experiments/shield_calibration
mkdir -p "$OUT"
PY="$PWD/.venv/bin/python"
EDGE='{object_friction:0.3,fingertip_friction:0.5,object_mass:0.2,gain_scale:0.6}'
for spec in "$@"; do
  IFS=: read -r look chunk edge <<< "$spec"
  name="lookahead${look}_chunk${chunk}${edge:+_edge}"
  extra=(); [ -n "${edge:-}" ] && extra=("shield.edge_twin=$EDGE")
  (cd examples/rotation && OMP_NUM_THREADS=1 $PY evaluate.py run_dir="$RUN_DIR" run_name="$RUN_NAME" \
     evaluate.episodes=1 evaluate.seed_offset=777 evaluate.consecutive_rotations=1000 \
     evaluate.consecutive_max_steps="$STEPS" shield.enabled=true shield.lookahead="$look" \
     shield.chunk_length="$chunk" "${extra[@]}" evaluate.output="calibration_$name.json") > "$OUT/$name.log" 2>&1
  cp "$RUN_DIR/online/$RUN_NAME/calibration_$name.json" "$OUT/$name.json"
done
$PY - "$OUT" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
rows = ["# Safety-shield calibration", "",
        "Made by `experiments/shield_calibration/shield_calibration.sh` (calibration plant seeds, evaluate.seed_offset=777; the evaluation "
        "in docs/results.md uses other seeds). Each test: consecutive rotations, capped at its step count.", "",
        "| setting | steps | without the shield: rotations, drops, deg/s | with it: rotations, drops, deg/s | "
        "interventions (share of checks) | MPC share of steps | decision p50 / p95 (ms) |", "|---|---|---|---|---|---|---|"]
for f in sorted(out.glob("*.json")):
    r = json.loads(f.read_text())
    a, b = r["consecutive"], r["consecutive_shield"]
    speed = lambda c: 360.0 * c["rotations"] / (c["steps"] / 10.0)
    rows.append(f"| {f.stem} | {b['steps']} | {a['rotations']}, {a['drops']}, {speed(a):.1f} | {b['rotations']}, "
                f"{b['drops']}, {speed(b):.1f} | {b['interventions']} ({100 * b['intervention_rate']:.1f} %) | "
                f"{100 * b['mpc_share']:.1f} % | {b['decision_ms_p50']:.1f} / {b['decision_ms_p95']:.1f} |")
(out / "results.md").write_text("\n".join(rows) + "\n")
print("\n".join(rows))
PY
