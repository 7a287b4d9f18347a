#!/usr/bin/env bash
# Redraws the state-mode figures of docs/results.md from the runs under $OUT (default
# runs/states, as written by states.sh and dormant.sh) and prints their tables.
#   scripts/experiments/figures.sh [FIGDIR=docs/figures]
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
OUT=${OUT:-runs/states}
FIGDIR=${1:-docs/figures}
CURVES=target/release/cp3er-curves
[ -x "$CURVES" ] || cargo build --release -p cp3er-experiments || exit 1
runs() { ls -d "$OUT/$1"/"$2"-s* 2>/dev/null | paste -sd,; }
for task in reacher_easy cartpole_swingup cheetah_run; do
  [ -n "$(runs "$task" ppe)" ] || continue
  "$CURVES" --title "dmc/$task from states: CP3ER eval return" --group "CP3ER=$(runs "$task" ppe)" \
    --out "$FIGDIR/states_$task.png" --table
done
task=${DORMANT_TASK:-cartpole_swingup}
if [ -n "$(runs "$task" none)" ]; then
  "$CURVES" --title "dmc/$task from states: policy dormant ratio (tau 0.025) and eval return" \
    --group "CP3ER=$(runs "$task" ppe)" --group "Consistency-AC=$(runs "$task" none)" \
    --panel train:dormant_ratio --panel eval:episode_return --panel train:actor_q \
    --out "$FIGDIR/dormant_$task.png" --table
fi
