#!/usr/bin/env bash
# Sets up (scripts/setup.sh), then runs every check and test: rustfmt, clippy, ruff, the Rust
# tests, the Node client's tests and the Python tests (env server, clients, cross-language).
# Exits non-zero if any of them failed; the last lines are cargo's and pytest's summaries.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
bash scripts/setup.sh || exit 1
source scripts/env.sh
failed=()
step() { local name=$1; shift; echo "=== $name: $*"; "$@" || failed+=("$name"); }

step rustfmt cargo fmt --all --check
step clippy cargo clippy --release --workspace --all-targets --quiet -- -D warnings
step ruff ruff check env-server clients tests proto/python scripts
if [ -f clients/node/package.json ]; then
  step node-tests bash -c 'cd clients/node && npm test --silent'
fi
# The two learning tests (about 3 and 11 minutes of one core each, one torch thread) run in a
# second pytest process beside the Rust tests and the other Python tests, which leave the second
# core mostly idle (they wait on servers and sockets): about 10 minutes less on 2 cores.
LEARNING=(tests/test_learning.py tests/test_pixel_learning.py)
learning_log=$(mktemp)
echo "=== pytest-learning (in the background): python -m pytest -q ${LEARNING[*]}"
python -m pytest -q -p no:cacheprovider "${LEARNING[@]}" >"$learning_log" 2>&1 &
learning_pid=$!
step cargo-test cargo test --release --workspace
step pytest python -m pytest -q --durations=15 env-server/tests $( [ -d clients/python/tests ] && echo clients/python/tests ) tests \
  "${LEARNING[@]/#/--ignore=}"
wait "$learning_pid"
learning_rc=$?
echo "=== pytest-learning: ${LEARNING[*]}"
cat "$learning_log"
rm -f "$learning_log"
[ "$learning_rc" -eq 0 ] || failed+=(pytest-learning)

if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi

