#!/usr/bin/env bash
# Pixels (issue 14): CP3ER and DrQ-v2 from pixels on the same harness (encoder, augmentation,
# frame stack, replay, loop, env server), several seeds each, then one curve plot and a table of
# final eval returns (mean ± std over seeds) per task.
#
#   scripts/experiments/pixels.sh          # synthetic/point_reach at 32x32, the settings of
#                                          # tests/test_pixel_learning.py (docs/log/2026-12-14-pixel-path.md)
#   TASKS="dmc/walker_walk" PRESET=dmc-cpu FRAMES=100000 SMALL=0 \
#     scripts/experiments/pixels.sh        # a DMC task with the CPU preset (half an hour a run)
#
# Environment knobs (defaults in brackets):
#   TASKS ["synthetic/point_reach"]   ALGOS ["cp3er drqv2"]   SEEDS ["1 2 3"]
#   FRAMES [16000]  IMAGE [32]  PRESET [dmc-medium]
#   SMALL [1]       1: the pixel test's settings: the dmc-cpu preset (whatever PRESET says),
#                   eval every 4000 frames x 10, and DrQ-v2's noise linear(1.0,0.1,10000) steps
#                   (its easy-task schedule shortened to these budgets)
#   PARALLEL [2]    runs at once, one torch thread each   OUT [runs/pixels]   EXTRA [""]
#   Without SMALL, a DMC task gets the release's per-task settings of its preset (`cp3er config
#   --task T --preset P` prints them). On walker_walk at 100k frames the short schedule left one
#   DrQ-v2 seed of three stuck (docs/log/2026-12-17-dmc-pixels-first-runs.md). scripts/experiments/published.sh runs the
#   published-record tables' runs (the preset as it is, data exported to docs/data/).
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
source scripts/env.sh
source scripts/experiments/lib.sh
TASKS=${TASKS:-"synthetic/point_reach"}
ALGOS=${ALGOS:-"cp3er drqv2"}
SEEDS=${SEEDS:-"1 2 3"}
FRAMES=${FRAMES:-16000}
IMAGE=${IMAGE:-32}
PRESET=${PRESET:-dmc-medium}
SMALL=${SMALL:-1}
PARALLEL=${PARALLEL:-2}
OUT=${OUT:-runs/pixels}
EXTRA=${EXTRA:-}
CP3ER=target/release/cp3er
[ -x "$CP3ER" ] || cargo build --release -p cp3er || exit 1
small=()
if [ "$SMALL" = 1 ]; then
  PRESET=dmc-cpu
  small=(--set eval_every_frames=4000 --set eval_episodes=10
    --set 'stddev_schedule=linear(1.0,0.1,10000)')
fi

run_one() { # task algo seed
  # shellcheck disable=SC2086
  train_in "$OUT/${1//\//_}/$2-s$3" --algo "$2" --task "$1" --obs pixels --image-size "$IMAGE" \
    --preset "$PRESET" --seed "$3" --frames "$FRAMES" "${small[@]}" $EXTRA
}
for_each_run run_one

for task in $TASKS; do
  t=${task//\//_}
  "$CP3ER" plot "$OUT/$t"/*-s*/ --out "$OUT/$t/curves.png"
  echo "$task: final eval return, mean ± std over seeds"
  for algo in $ALGOS; do
    python3 - "$algo" "$OUT/$t/$algo"-s*/ <<'PY'
import json, statistics, sys
finals = []
for run in sys.argv[2:]:
    rows = [json.loads(l) for l in open(f"{run}/metrics.jsonl") if l.strip()]
    ev = [r for r in rows if r.get("kind") == "eval"]
    if ev:
        finals.append(ev[-1]["episode_return"])
        print(f"  {run.rstrip('/')}: " + ", ".join(f"{r['episode_return']:.1f}@{r['frame']}" for r in ev))
sd = statistics.pstdev(finals) if len(finals) > 1 else 0.0
print(f"{sys.argv[1]}: {statistics.mean(finals):.1f} ± {sd:.1f} over {len(finals)} seeds" if finals else f"{sys.argv[1]}: no runs")
PY
  done
done
