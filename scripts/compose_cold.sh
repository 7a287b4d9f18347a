#!/usr/bin/env bash
# Runs tests/test_compose.py cold: on empty, throwaway container storage (podman's
# CONTAINERS_STORAGE_CONF) and a fresh work folder for ../shared/tools/container-base.sh, so the
# base stand-in is made and the env-server image built from nothing, as on a fresh machine. The
# figures land in .cache/artifacts/reliability/compose.json as the "cold" row; the machine's own
# container storage and images are not touched. Extra arguments go to pytest.
#   bash scripts/compose_cold.sh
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
.venv/bin/python -m pytest -q -rs tests/test_compose.py "$@"
