#!/usr/bin/env bash
# Sets up (scripts/setup.sh), then trains CP3ER on dmc/cheetah_run with an env server that the
# agent starts itself. Extra arguments go to `cp3er train` (see `target/release/cp3er train --help`).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
source scripts/env.sh
# A run alone has the machine: the learner's torch threads take every core (libtorch's OpenMP
# pool; its threads spin briefly between operations, then sleep, so the local env server's
# steps still get their share). An 8000-frame dmc-cpu v2 run on cartpole_balance, alone on the
# 2-core AMD EPYC: 166 s with one thread, 110 s with two, 220 s with two and
# OMP_WAIT_POLICY=PASSIVE (2026-12-24; docs/benchmarks.md, "Whole runs"). Set OMP_NUM_THREADS to
# share the machine with other work.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(nproc)}
exec target/release/cp3er train --task dmc/cheetah_run "$@"
