#!/usr/bin/env bash
# Sets up (scripts/setup.sh), then runs every check and test: rustfmt, clippy, ruff, the Rust
# tests, the Node client's tests and the Python tests (env server, clients, cross-language).
# Exits non-zero if any of them failed; each group's log ends with cargo's or pytest's summary,
# and the last line lists every step's time.
#
# Three groups share the 2 cores, each started as soon as what it needs is built:
# - python: the tests that need no Rust build (the Node client, env-server/tests,
#   clients/python/tests), from the moment the venv is ready, beside the Rust build; many of
#   them wait on servers and sockets more than they compute.
# - long: the tests that run training and time nothing (the two learning tests, two CLI runs,
#   the Rust bandit and consistency-loss runs) and the Rust fleet's tests against real servers,
#   from the moment the Rust build is done.
# - main: the Rust build, then rustfmt, ruff, the Rust test build, the other Rust tests and
#   tests/.
# Clippy lints the Rust build itself: cargo runs with clippy-driver as the workspace's compiler
# wrapper (RUSTC_WORKSPACE_WRAPPER, what `cargo clippy` sets), so every target of the workspace
# (libraries, binaries, tests, examples) is linted as it is compiled, with -D warnings, and no
# second, check-mode build of every dependency is made for clippy. Only the workspace's own
# crates go through clippy-driver; the dependencies are rustc's. The build step (setup.sh rust)
# runs under the same wrapper, so the binaries the tests run are clippy-driver's and the test
# build reuses the workspace's libraries instead of compiling them a second time (70 s wall,
# 136 CPU-seconds alone); a 2000-frame `--preset tiny` run took 10.3 s with it against 11.1 s
# with rustc's (medians of 3, one core, 2-core AMD EPYC, 2026-12-21). The crates that do not
# link libtorch compile beside the Python setup (setup.sh rust-deps), with the same wrapper.
# The long group's cargo command takes the same --workspace features and wrapper as the main
# one, so neither rebuilds what the other built.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
started=$SECONDS
linted() { # runs a command whose cargo compiles the workspace's crates with clippy-driver, warnings denied
  RUSTC_WORKSPACE_WRAPPER="$CLIPPY_DRIVER" CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__" \
    "$@"
}
lint_cargo() { linted cargo "$@"; }
CLIPPY_DRIVER=$(command -v clippy-driver) || { echo "clippy-driver not found: rustup component add clippy" >&2; exit 1; }
# The Rust crates that do not link libtorch compile while pip installs torch (setup.sh rust-deps).
linted bash scripts/setup.sh rust-deps &
deps_pid=$!
bash scripts/setup.sh python || exit 1
echo "=== setup python: $((SECONDS - started)) s"
source scripts/env.sh
# One torch (OpenMP) thread per process: the three groups keep both cores busy, and OpenMP's
# idle threads spin on a core another process needs. A 2000-frame `--preset tiny` run beside two
# busy processes took 119 s and 114 CPU-seconds with libtorch's default of 2 threads, 22 s and
# 15 CPU-seconds with 1 (2-core AMD EPYC, 2026-12-20). A test that wants more sets its own.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
failed=()
times=()
step() {
  local name=$1 t0=$SECONDS; shift
  echo "=== $name: $*"
  "$@" || failed+=("$name")
  times+=("$name $((SECONDS - t0)) s")
}
logs=$(mktemp -d)
group() { # name command...: runs in the background, its output to $logs/name, its time after it
  local name=$1; shift
  ( t0=$SECONDS; rc=0; "$@" || rc=1; echo "=== $name took $((SECONDS - t0)) s (rc $rc)"; exit $rc ) \
    >"$logs/$name" 2>&1 &
  eval "pid_$name=$!"
}
finish() { # name: waits for the group, prints its log, records its result
  local name=$1 pid_var="pid_$1"
  wait "${!pid_var}" || failed+=("$name")
  echo "=== group $name"
  cat "$logs/$name"
  times+=("$name $(grep -o 'took [0-9]* s' "$logs/$name" | tail -1 | cut -d' ' -f2) s")
}

LONG=(tests/test_learning.py tests/test_pixel_learning.py)
LONG_CLI=(test_eval_command_and_plot test_pixel_run_leaves_every_file)  # of tests/test_cli.py
# The Rust tests of the long group: the bandit and consistency-loss runs, and the fleet's tests
# against real servers, which mostly wait on them (--skip'ped by name in the main group: a new
# test in those files runs in both until it is listed here).
LONG_RUST_FILES=(bandit consistency_learns connection failover stream)
LONG_RUST=(short_bandit_run_shows_the_full_runs_ordering
           consistency_loss_alone_learns_a_bimodal_distribution
           sessions_are_drawn_with_the_render_quality_they_ask_for
           newest_frame_sessions_give_the_stacks_of_whole_stack_sessions
           packed_sessions_give_the_timesteps_of_unpacked_sessions
           a_name_whose_addresses_change_moves_the_fleet_to_the_new_servers
           a_stalled_stream_is_a_down_server_within_the_call_timeout
           a_draining_server_is_down_at_once_with_no_step_in_flight
           a_stream_the_server_ends_while_idle_is_a_down_server
           a_server_that_refuses_the_stream_is_stepped_with_unary_step
           a_reconnect_closes_the_session_it_left_behind
           the_stream_path_gives_whole_stacks_of_newest_frame_sessions
           steps_are_pipelined_on_the_stream_through_a_slow_link)

python_group() {
  local rc=0
  if [ -f clients/node/package.json ]; then
    (cd clients/node && npm test --silent) || rc=1
  fi
  python -m pytest -q -p no:cacheprovider --durations=10 env-server/tests \
    $( [ -d clients/python/tests ] && echo clients/python/tests ) || rc=1
  return $rc
}
long_group() {
  local rc=0
  python -m pytest -q -p no:cacheprovider --durations=10 "${LONG[@]}" \
    "${LONG_CLI[@]/#/tests/test_cli.py::}" || rc=1
  lint_cargo test --release --workspace --no-fail-fast "${LONG_RUST_FILES[@]/#/--test=}" || rc=1
  return $rc
}

group python python_group
wait "$deps_pid"
step build linted bash scripts/setup.sh rust
if [[ " ${failed[*]} " == *" build "* ]]; then
  finish python
  echo "FAILED: ${failed[*]}"
  exit 1
fi
group long long_group
step rustfmt cargo fmt --all --check
step ruff ruff check env-server clients tests proto/python scripts
step clippy-test-build lint_cargo test --release --workspace --no-run --quiet
skips=()
for t in "${LONG_RUST[@]}"; do skips+=(--skip "$t"); done
not_cli="not ${LONG_CLI[0]}"
for t in "${LONG_CLI[@]:1}"; do not_cli+=" and not $t"; done
step cargo-test lint_cargo test --release --workspace --no-fail-fast -- "${skips[@]}"
# tests/test_gpu_check.py runs the test build's examples/bench (BUILD=0), built by now.
step pytest python -m pytest -q -p no:cacheprovider --durations=15 tests \
  "${LONG[@]/#/--ignore=}" -k "$not_cli"
finish python
finish long
rm -rf "$logs"

echo "=== times: ${times[*]/%/;} all: $((SECONDS - started)) s with setup"
if [ ${#failed[@]} -gt 0 ]; then
  echo "FAILED: ${failed[*]}"
  exit 1
fi
