#!/usr/bin/env bash
# The dormant ratio (issue 6, part 2; paper sections 3.3 and 6.1): Consistency-AC (proxy none,
# eta = 0) and CP3ER (proxy ppe) on one state-based DMC task with the same seeds, then the
# policy MLP's dormant ratio (tau = 0.025) and the eval return against agent steps.
#
#   scripts/experiments/dormant.sh                       # paper nets, 100k agent steps
#   FRAMES=40000 HIDDEN=256 EVAL_EVERY=5000 EVAL_EPISODES=5 PARALLEL=2 scripts/experiments/dormant.sh
#
# Knobs: TASK [cartpole_swingup], and those of states.sh (SEEDS, FRAMES, HIDDEN, OUT, ...). Runs
# already finished under $OUT (e.g. by states.sh) are reused, not rerun.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
TASK=${TASK:-cartpole_swingup}
OUT=${OUT:-runs/states}
FIG=${FIG:-$OUT/$TASK/dormant.png}
export OUT
for proxy in ppe none; do
  PROXY=$proxy TASKS=$TASK bash scripts/experiments/states.sh || exit 1
done
[ -x target/release/cp3er-curves ] || cargo build --release -p cp3er-experiments || exit 1
target/release/cp3er-curves --title "dmc/$TASK (states): dormant ratio of the policy MLP and return" \
  --group "CP3ER=$(ls -d "$OUT/$TASK"/ppe-s* | paste -sd,)" \
  --group "Consistency-AC=$(ls -d "$OUT/$TASK"/none-s* | paste -sd,)" \
  --panel train:dormant_ratio --panel eval:episode_return --smooth 3 --out "$FIG" --table
