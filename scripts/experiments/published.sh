#!/usr/bin/env bash
# The runs of docs/results.md's published-record tables: each (task, algorithm, seed) at a preset
# with no other change (the per-task settings of `cp3er config` included), from pixels, one torch
# thread per run; each finished run's eval rows go to docs/data/ (`scripts/results.py export`),
# then `scripts/results.py build` redraws the tables and figures.
#
#   TASKS="dmc/cartpole_balance dmc/walker_walk" SEEDS="1 2 3" scripts/experiments/published.sh
#
# Environment knobs (defaults in brackets):
#   TASKS ["dmc/cartpole_balance"]  ALGOS ["cp3er drqv2"]  SEEDS ["1 2 3"]  PRESET [dmc-cpu]
#   FRAMES [100000]  PARALLEL [2] runs at once  NICE [0]  OUT [runs/published]  EXTRA [""]
#   CP3ER [target/release/cp3er]  EXPORT [1]: export each finished run to docs/data/, then build
#   OBS [pixels]: `state` runs from states (docs/data/dmc_states.csv), e.g. the paper's state table:
#   OBS=state PRESET=dmc-states ALGOS=cp3er FRAMES=500000 TASKS="dmc/hopper_hop ..." scripts/experiments/published.sh
# A run that finished earlier (OUT/.../.done) is skipped; one that was stopped after a checkpoint
# (a crash, a machine's end of session) goes on from it with `train --resume` (RESUME=0: afresh;
# EXTRA="--save-replay" keeps its replay too); EXTRA's --set overrides are recorded as the run's
# deviations by the export.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
source scripts/env.sh
source scripts/experiments/lib.sh
TASKS=${TASKS:-"dmc/cartpole_balance"}
ALGOS=${ALGOS:-"cp3er drqv2"}
SEEDS=${SEEDS:-"1 2 3"}
PRESET=${PRESET:-dmc-cpu}
FRAMES=${FRAMES:-100000}
PARALLEL=${PARALLEL:-2}
NICE=${NICE:-0}
OUT=${OUT:-runs/published}
EXTRA=${EXTRA:-}
OBS=${OBS:-pixels}
EXPORT=${EXPORT:-1}
CP3ER=${CP3ER:-target/release/cp3er}
[ -x "$CP3ER" ] || cargo build --release -p cp3er || exit 1

run_one() { # task algo seed
  local dir="$OUT/${1//\//_}/$2-s$3"
  # shellcheck disable=SC2086
  train_in "$dir" --algo "$2" --task "$1" --obs "$OBS" --preset "$PRESET" --seed "$3" \
    --frames "$FRAMES" $EXTRA
  if [ "$EXPORT" = 1 ] && [ -f "$dir/.done" ]; then
    python scripts/results.py export "$dir" --cp3er "$CP3ER"
  fi
}
for_each_run run_one
# Nothing to redraw when nothing was exported.
if [ "$EXPORT" = 1 ]; then python scripts/results.py build; fi
