#!/usr/bin/env bash
# Sets up everything cp3er needs on Debian 12, idempotently: system packages, the Python venv
# (.venv, pinned by env-server/requirements.txt), the Python packages in editable mode, the Node
# client's packages, and the Rust workspace in release mode. A second run with nothing changed
# downloads and rebuilds nothing (stamps under .cache/setup record what was installed).
#
#   scripts/setup.sh [all|python|rust|rust-deps]
# `python` does steps 1-3 (what the Python and Node tests need), `rust` step 4 (after `python`:
# torch-sys links the venv's torch); `all`, the default, both. `rust-deps` builds what step 4
# can build before torch is installed (every crate that does not link libtorch); `all` runs it
# beside steps 1-3, so that the Rust dependencies compile while pip unpacks torch.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
stage=${1:-all}
case "$stage" in
  all|python|rust|rust-deps) ;;
  *) echo "usage: scripts/setup.sh [all|python|rust|rust-deps] (not '$stage')" >&2; exit 2 ;;
esac
stamps=.cache/setup
mkdir -p "$stamps"
say() { printf '[setup] %s\n' "$*"; }
fingerprint() { cat "$@" 2>/dev/null | sha256sum | cut -d' ' -f1; }

# 0. The Rust crates that do not link libtorch (about 500 of the workspace build's 750
# CPU-seconds on a fresh clone, 2-core AMD EPYC), built while the venv is not ready yet: torch-sys'
# build script is pointed at a folder that does not exist, so it fails at once, and cargo's
# --keep-going builds everything that does not depend on it (with the whole workspace's features,
# so that step 4 reuses it). Step 4 then builds torch-sys, tch and our crates. Its output goes to
# .cache/setup/rust-deps.log: the failure there is expected; a real error shows again in step 4.
# Skipped where torch-sys was built before: its build script would only rerun for nothing.
if [ "$stage" = rust-deps ]; then
  if compgen -G "${CARGO_TARGET_DIR:-target}/release/build/torch-sys-*/output" >/dev/null; then
    exit 0
  fi
  env -u LIBTORCH_USE_PYTORCH LIBTORCH=/nonexistent/torch-is-not-installed-yet \
    cargo build --release --workspace --keep-going >"$stamps/rust-deps.log" 2>&1 || true
  say "built the Rust crates that do not link libtorch ($(grep -c '^ *Compiling' "$stamps/rust-deps.log") compiled)"
  exit 0
fi
deps_pid=""
if [ "$stage" = all ]; then
  bash "$ROOT/scripts/setup.sh" rust-deps &
  deps_pid=$!
fi

if [ "$stage" != rust ]; then
# 1. System packages (Mesa EGL/OSMesa for headless MuJoCo rendering, fonts for plots).
mapfile -t wanted < <(grep -v -E '^\s*(#|$)' scripts/apt-packages.txt)
missing=()
for p in "${wanted[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
  say "installing system packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# 2. Python venv with pinned dependencies, and our packages in editable mode.
if [ ! -x .venv/bin/python ]; then
  say "creating .venv"
  python3 -m venv .venv
fi
pyprojects=(env-server/pyproject.toml env-server/setup.py)
[ -f clients/python/pyproject.toml ] && pyprojects+=(clients/python/pyproject.toml clients/python/setup.py)
want=$(fingerprint env-server/requirements.txt "${pyprojects[@]}")
if [ "$(cat "$stamps/python" 2>/dev/null)" != "$want" ]; then
  say "installing Python packages (torch is ~4.7 GB the first time; pip caches it)"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -r env-server/requirements.txt
  editable=(-e env-server)
  [ -f clients/python/pyproject.toml ] && editable+=(-e clients/python)
  .venv/bin/python -m pip install -q --no-deps --no-build-isolation "${editable[@]}"
  echo "$want" > "$stamps/python"
fi
# The gRPC code of both packages is generated from proto/ when they are built (here: by the
# editable installs above) and git-ignored; regenerate it when env.proto changed since (writes
# nothing when it is fresh).
.venv/bin/python proto/python/cp3er_protogen.py
# Our packages' bytecode, once: where PYTHONDONTWRITEBYTECODE is set, every process (each env
# server and worker) would otherwise compile them again (about 70 ms of CPU a server start).
.venv/bin/python -m compileall -q env-server/src clients/python/src proto/python >/dev/null

# 3. Node client (npm ci only when the lock file changed).
if [ -f clients/node/package-lock.json ]; then
  want=$(fingerprint clients/node/package-lock.json)
  if [ ! -d clients/node/node_modules ] || [ "$(cat "$stamps/node" 2>/dev/null)" != "$want" ]; then
    say "installing Node packages"
    (cd clients/node && npm ci --silent --no-audit --no-fund)
    echo "$want" > "$stamps/node"
  fi
fi

fi
[ "$stage" = python ] && exit 0

# 4. Rust workspace, release mode; torch-sys links the venv's torch.
[ -z "$deps_pid" ] || wait "$deps_pid"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
cargo build --release --workspace --quiet
say "ready: target/release/cp3er ($(target/release/cp3er --version))"
