#!/usr/bin/env bash
# Sets up (scripts/setup.sh), then trains CP3ER on dmc/cheetah_run with an env server that the
# agent starts itself. Extra arguments go to `cp3er train` (see `target/release/cp3er train --help`).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh
source scripts/env.sh
exec target/release/cp3er train --task dmc/cheetah_run "$@"
