#!/usr/bin/env bash
# Sets up (scripts/setup.sh), then runs every check and test: rustfmt, clippy, ruff, the Rust
# tests, the Node client's tests and the Python tests (env server, clients, cross-language).
# Exits non-zero if any of them failed; the last lines are cargo's and pytest's summaries.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
setup_started=$SECONDS
bash scripts/setup.sh || exit 1
echo "=== setup: $((SECONDS - setup_started)) s"
source scripts/env.sh
failed=()
started=$SECONDS
times=()
step() {
  local name=$1 t0=$SECONDS; shift
  echo "=== $name: $*"
  "$@" || failed+=("$name")
  times+=("$name $((SECONDS - t0)) s")
}

# The long tests that do not time anything (the two learning tests, about 3 and 10 minutes of
# one core each with one torch thread; the GPU check's CPU path; the wheels' build; two CLI
# runs; the Rust bandit and consistency-loss runs, about 1.5 and 0.7 minutes) run in a second
# group from the start, beside the checks, the Rust tests and the other Python tests, which often
# wait on servers and sockets: on 2 cores the two groups end at about the same time. The group's
# cargo command takes the same --workspace features as the one below, so neither rebuilds what
# the other built.
BACKGROUND=(tests/test_learning.py tests/test_pixel_learning.py tests/test_gpu_check.py
            clients/python/tests/test_pyclient_packaging.py)
BACKGROUND_CLI=(test_eval_command_and_plot test_pixel_run_leaves_every_file)  # of tests/test_cli.py
BACKGROUND_RUST=(short_bandit_run_shows_the_full_runs_ordering
                 consistency_loss_alone_learns_a_bimodal_distribution)
background_log=$(mktemp)
echo "=== pytest-background: python -m pytest -q ${BACKGROUND[*]} ${BACKGROUND_CLI[*]}; cargo test --test bandit --test consistency_learns"
(
  rc=0
  python -m pytest -q -p no:cacheprovider --durations=10 "${BACKGROUND[@]}" \
    "${BACKGROUND_CLI[@]/#/tests/test_cli.py::}" || rc=1
  cargo test --release --workspace --test bandit --test consistency_learns || rc=1
  echo "=== pytest-background took $((SECONDS - started)) s"
  exit $rc
) >"$background_log" 2>&1 &
background_pid=$!
step rustfmt cargo fmt --all --check
step clippy cargo clippy --release --workspace --all-targets --quiet -- -D warnings
step ruff ruff check env-server clients tests proto/python scripts
if [ -f clients/node/package.json ]; then
  step node-tests bash -c 'cd clients/node && npm test --silent'
fi
skips=()
for t in "${BACKGROUND_RUST[@]}"; do skips+=(--skip "$t"); done
not_cli="not ${BACKGROUND_CLI[0]}"
for t in "${BACKGROUND_CLI[@]:1}"; do not_cli+=" and not $t"; done
step cargo-test cargo test --release --workspace -- "${skips[@]}"
step pytest python -m pytest -q --durations=15 env-server/tests $( [ -d clients/python/tests ] && echo clients/python/tests ) tests \
  "${BACKGROUND[@]/#/--ignore=}" -k "$not_cli"
wait "$background_pid"
background_rc=$?
echo "=== pytest-background (ran beside cargo-test and pytest): ${BACKGROUND[*]} ${BACKGROUND_CLI[*]} ${BACKGROUND_RUST[*]}"
cat "$background_log"
rm -f "$background_log"
[ "$background_rc" -eq 0 ] || failed+=(pytest-background)

echo "=== times: ${times[*]/%/;} all: $((SECONDS - started)) s after setup"
if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi

