#!/usr/bin/env bash
# Runs tests/test_compose.py cold: on empty, throwaway container storage (podman's
# CONTAINERS_STORAGE_CONF) and a fresh work folder for ../shared/tools/container-base.sh, so the
# base stand-in is made and the env-server image built from nothing, as on a fresh machine. The
# figures land in .cache/artifacts/reliability/compose.json as the "cold" row; the machine's own
# container storage and images are not touched. It runs both tests that use the env-server image
# (tests/test_compose.py, which builds it, then test_docker.py's container test, which finds it:
# one build, as in scripts/test.sh). --warm-too runs them a second time on the same storage (the
# warm time). Extra arguments go to pytest (e.g. --durations=0 for each test's time).
#   bash scripts/compose_cold.sh [--warm-too] [PYTEST ARGS...]
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
command -v podman >/dev/null || { echo "compose_cold: podman is not on PATH" >&2; exit 2; }
tmp=$(mktemp -d "${TMPDIR:-/tmp}/cp3er-compose-cold.XXXXXX")
cleanup() {
  # Images only live in this storage; remove them through podman (it unmounts its layers).
  CONTAINERS_STORAGE_CONF="$tmp/storage.conf" timeout 300 podman rmi -a -f >/dev/null 2>&1 || true
  # podman may leave its overlay folder bind-mounted onto itself.
  if mountpoint -q "$tmp/storage/overlay" 2>/dev/null; then umount "$tmp/storage/overlay" || true; fi
  rm -rf "$tmp"
}
trap cleanup EXIT
cat > "$tmp/storage.conf" <<CONF
[storage]
driver = "overlay"
graphroot = "$tmp/storage"
runroot = "$tmp/run"
CONF
export CONTAINERS_STORAGE_CONF="$tmp/storage.conf" CONTAINER_BASE_DIR="$tmp/base"
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
warm=0
if [ "${1:-}" = "--warm-too" ]; then warm=1; shift; fi
tests=(tests/test_compose.py tests/test_docker.py::test_env_server_image_builds_and_serves_unprivileged)
echo "compose_cold: cold run (empty container storage)"
.venv/bin/python -m pytest -q -rs "${tests[@]}" "$@"
if [ "$warm" = 1 ]; then
  echo "compose_cold: warm run (same storage: base and image present)"
  .venv/bin/python -m pytest -q -rs "${tests[@]}" "$@"
fi
