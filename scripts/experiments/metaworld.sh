#!/usr/bin/env bash
# Meta-World from states (issue 14, item 5): CP3ER with --obs state on Meta-World v3 tasks,
# several seeds, then one success-rate plot per task and a table of eval success rates.
#
#   scripts/experiments/metaworld.sh             # reach-v3, 3 seeds, CPU-sized nets (see SMALL)
#   TASKS="hammer-v3" FRAMES=200000 scripts/experiments/metaworld.sh
#
# Environment knobs (defaults in brackets):
#   TASKS ["reach-v3"]  Meta-World v3 tasks (metaworld/ is prepended)   SEEDS ["1 2 3"]
#   FRAMES [60000]      env frames = agent steps x 2 (action repeat); an episode is 500 frames
#   SMALL [1]           1: hidden 256, batch 128, lr 3e-4 (the state learning test's sizes, so a
#                       run takes minutes on one core); 0: the paper's `metaworld` preset
#   EVAL_EVERY [10000]  EVAL_EPISODES [10]   PARALLEL [1]   OUT [runs/metaworld]   EXTRA [""]
# Random actions for comparison: scripts/experiments/random_returns.py metaworld/<task>.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
source scripts/env.sh
source scripts/experiments/lib.sh
TASKS=${TASKS:-"reach-v3"}
SEEDS=${SEEDS:-"1 2 3"}
FRAMES=${FRAMES:-60000}
SMALL=${SMALL:-1}
EVAL_EVERY=${EVAL_EVERY:-10000}
EVAL_EPISODES=${EVAL_EPISODES:-10}
PARALLEL=${PARALLEL:-1}
OUT=${OUT:-runs/metaworld}
EXTRA=${EXTRA:-}
CP3ER=target/release/cp3er
[ -x "$CP3ER" ] || cargo build --release -p cp3er || exit 1
small=()
if [ "$SMALL" = 1 ]; then
  small=(--set hidden_dim=256 --set batch_size=128 --set lr=3e-4)
fi

run_one() { # task seed
  local dir="$OUT/$1/cp3er-s$2"
  # shellcheck disable=SC2086
  run_in "$dir" "$dir.log" env OMP_NUM_THREADS=1 "$CP3ER" train --task "metaworld/$1" \
    --obs state --preset metaworld --seed "$2" --frames "$FRAMES" "${small[@]}" \
    --set eval_every_frames="$EVAL_EVERY" --set eval_episodes="$EVAL_EPISODES" $EXTRA \
    --out "$dir" --log warn
}

for seed in $SEEDS; do
  for task in $TASKS; do
    wait_slot "$PARALLEL"
    run_one "$task" "$seed" &
  done
done
wait

for task in $TASKS; do
  "$CP3ER" plot --success "$OUT/$task"/cp3er-s*/ --out "$OUT/$task/success.png"
  echo "metaworld/$task: eval success rate per run"
  python3 - "$OUT/$task"/cp3er-s*/ <<'PY'
import json, statistics, sys
finals = []
for run in sys.argv[1:]:
    rows = [json.loads(l) for l in open(f"{run}/metrics.jsonl") if l.strip()]
    ev = [r for r in rows if r.get("kind") == "eval"]
    if ev:
        finals.append(ev[-1]["success_rate"])
        print(f"  {run.rstrip('/')}: " + ", ".join(f"{r['success_rate']:.1f}@{r['frame']}" for r in ev))
if finals:
    sd = statistics.pstdev(finals) if len(finals) > 1 else 0.0
    print(f"final success rate: {statistics.mean(finals):.2f} ± {sd:.2f} over {len(finals)} seeds")
PY
done
