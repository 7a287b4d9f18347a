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
step cargo-test cargo test --release --workspace
step pytest python -m pytest -q env-server/tests $( [ -d clients/python/tests ] && echo clients/python/tests ) tests

if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi

