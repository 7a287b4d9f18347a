#!/usr/bin/env bash
# Control from states (issue 6, part 3): CP3ER with --obs state on DMC tasks, several seeds,
# then one curve plot per task and a table of final eval returns (mean ± std over seeds).
#
#   scripts/experiments/states.sh                 # the issue's budget: 100k agent steps, paper nets
#   FRAMES=200000 HIDDEN=256 EVAL_EVERY=20000 EVAL_EPISODES=5 PARALLEL=2 OUT=runs/states100k \
#     scripts/experiments/states.sh      # what docs/results.md ran on 2 CPU cores (about 2.5 h)
#
# Environment knobs (defaults in brackets):
#   TASKS ["reacher_easy cartpole_swingup cheetah_run"]  DMC tasks (dmc/ is prepended)
#   SEEDS ["1 2 3"]     FRAMES [200000] env frames = agent steps x 2 (action repeat)
#   HIDDEN [1024]       hidden width of the critic and policy MLPs (the paper: 1024)
#   PROXY [ppe]         ppe (CP3ER) or none (Consistency-AC)
#   EVAL_EVERY [10000]  EVAL_EPISODES [10]   DORMANT_EVERY [250] updates
#   PARALLEL [1]        runs at once (each uses THREADS torch threads) THREADS [1]
#   OUT [runs/states]   one folder per task/seed: $OUT/<task>/<proxy>-s<seed>
#   EXTRA [""]          more `cp3er train` arguments, e.g. "--set batch_size=128"
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
source scripts/env.sh
source scripts/experiments/lib.sh
TASKS=${TASKS:-"reacher_easy cartpole_swingup cheetah_run"}
SEEDS=${SEEDS:-"1 2 3"}
FRAMES=${FRAMES:-200000}
HIDDEN=${HIDDEN:-1024}
PROXY=${PROXY:-ppe}
EVAL_EVERY=${EVAL_EVERY:-10000}
EVAL_EPISODES=${EVAL_EPISODES:-10}
DORMANT_EVERY=${DORMANT_EVERY:-250}
PARALLEL=${PARALLEL:-1}
THREADS=${THREADS:-1}
OUT=${OUT:-runs/states}
EXTRA=${EXTRA:-}
CP3ER=target/release/cp3er
CURVES=target/release/cp3er-curves
[ -x "$CP3ER" ] || cargo build --release -p cp3er || exit 1

run_one() { # task seed
  local dir="$OUT/$1/$PROXY-s$2"
  # shellcheck disable=SC2086
  run_in "$dir" "$dir/train.log" env OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS" \
    "$CP3ER" train --task "dmc/$1" --obs state \
    --seed "$2" --frames "$FRAMES" --set hidden_dim="$HIDDEN" --set proxy="$PROXY" \
    --set eval_every_frames="$EVAL_EVERY" --set eval_episodes="$EVAL_EPISODES" \
    --set dormant_every="$DORMANT_EVERY" $EXTRA --out "$dir"
}

# Seed-major order, so that a budget cut short still leaves every task with its first seeds.
for seed in $SEEDS; do
  for task in $TASKS; do
    wait_slot "$PARALLEL"
    run_one "$task" "$seed" &
  done
done
wait

[ -x "$CURVES" ] || cargo build --release -p cp3er-experiments || exit 1
for task in $TASKS; do
  "$CURVES" --title "dmc/$task (states), $PROXY, hidden $HIDDEN" --out "$OUT/$task/curves-$PROXY.png" \
    --group "$PROXY=$(ls -d "$OUT/$task/$PROXY"-s* | paste -sd,)" --table
done
