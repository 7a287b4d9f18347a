#!/usr/bin/env bash
# GPU check (issues 6 and 16): on a machine with CUDA, checks that the agent trains on the GPU,
# times the paper-config update, runs the update against PyTorch at the same shapes
# (scripts/bench_update.py: ours / PyTorch per case, and host syncs per update of each), and
# trains CP3ER and then the DrQ-v2 baseline from pixels on one DMC task, each for a fixed budget
# that fits in about 9 minutes, printing frames per second and the eval returns of each. Between
# the two, scripts/bench_train.py prints frames/s and the env-wait share with 1 and 2 servers.
#
#   scripts/gpu_check.sh            # full check (needs CUDA; about 15 minutes with the build done)
#   scripts/gpu_check.sh --quick    # shortened (tiny nets; one comparison case)
#
# Without CUDA it always runs the shortened version (so it cannot rot) and says so.
# Knobs: TASK [dmc/cartpole_swingup]  FRAMES [60000, the full budget]  OUT [runs/gpu_check]
#        ALGOS ["cp3er drqv2": one pixel run each, in $OUT/<algo>]
#        TRAIN_TIMEOUT [540 s, the hard cap of the pixel run]  SKIP_BENCH [0: 1 skips both
#        update benchmarks]  SKIP_TRAIN [0: 1 skips the pixel run]  SKIP_E2E [0: 1 skips the
#        end-to-end frames/s and env-wait share with 1 and 2 servers; E2E_FRAMES 4000]
#        COMPARE_ARGS [bench_update.py's arguments; full: all 8 cases, 3 rounds of 3 updates;
#        quick: trunk-online-32, 1 round of 1 update, 1 thread each]
#        BUILD [1: 0 runs target/release/cp3er and target/release/examples/bench as they are,
#        for a caller that built them already, as scripts/test.sh does]
# Its cargo commands build the workspace's feature set (no -p: a single package resolves its
# dependencies' features apart from the workspace and rebuilds tch and the agent).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
source scripts/env.sh
QUICK=0
for arg in "$@"; do
  case $arg in
    --quick) QUICK=1 ;;
    -h|--help) sed -n '2,23p' "$0"; exit 0 ;;
    *) echo "unknown argument $arg" >&2; exit 2 ;;
  esac
done
TASK=${TASK:-dmc/cartpole_swingup}
OUT=${OUT:-runs/gpu_check}
TRAIN_TIMEOUT=${TRAIN_TIMEOUT:-540}

CP3ER=target/release/cp3er
BENCH=target/release/examples/bench
if [ "${BUILD:-1}" = 1 ]; then
  echo "=== build"
  cargo build --release --workspace --quiet
  [ -f agent/core/examples/bench.rs ] && cargo build --release --quiet --example bench
else
  for bin in "$CP3ER" "$BENCH"; do
    [ -x "$bin" ] || { echo "BUILD=0 but $bin is not built (cargo test --release --workspace --no-run builds both)" >&2; exit 1; }
  done
fi

echo "=== device"
$CP3ER info --device auto | tee /tmp/cp3er_gpu_check_info.txt
if grep -q '^device: cuda' /tmp/cp3er_gpu_check_info.txt; then
  DEVICE=cuda
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
else
  DEVICE=cpu
  # One torch thread per process: on shared cores libtorch's default threads oversubscribe
  # (measured here: 1.7 s against 0.08 s per tiny pixel update at a load average of 20).
  export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
  if [ $QUICK = 0 ]; then
    echo "no CUDA device: running the shortened check on the CPU (the numbers are not the GPU's)"
    QUICK=1
  fi
fi

echo "=== paper-config update time ($DEVICE)"
if [ "${SKIP_BENCH:-0}" = 1 ]; then
  echo "SKIP_BENCH=1: skipping the update benchmark"
elif [ -f agent/core/examples/bench.rs ]; then
  BENCH_ARGS=(--device "$DEVICE" --no-write)
  [ $QUICK = 1 ] && BENCH_ARGS+=(--quick)
  "$BENCH" "${BENCH_ARGS[@]}"
else
  echo "agent/core/examples/bench.rs not found: skipping the update benchmark"
fi

echo "=== update against PyTorch at the same shapes ($DEVICE)"
if [ "${SKIP_BENCH:-0}" = 1 ]; then
  echo "SKIP_BENCH=1: skipping the comparison with PyTorch"
else
  if [ -n "${COMPARE_ARGS:-}" ]; then
    read -r -a CMP <<<"$COMPARE_ARGS"
  elif [ $QUICK = 1 ]; then
    CMP=(--cases trunk-online-32 --rounds 1 --updates 1 --threads 1)
  else
    CMP=(--rounds 3 --updates 3 --threads 0)
  fi
  # Prints one line per case: both medians, ours/pytorch and host syncs per update (ours are
  # the agent's own device-to-host reads; PyTorch's are counted by torch's sync debug mode on
  # CUDA), then the tables with the time of each phase.
  python scripts/bench_update.py --device "$DEVICE" "${CMP[@]}"
fi

echo "=== end to end: frames/s and the env-wait share with 1 and 2 local servers ($DEVICE)"
if [ "${SKIP_E2E:-0}" = 1 ]; then
  echo "SKIP_E2E=1: skipping the end-to-end run"
elif [ $QUICK = 1 ]; then
  # dmc-medium at 84x84 on a CPU is about 13 frames/s: minutes per run, not a quick check.
  echo "shortened check: skipping the end-to-end run (scripts/bench_train.py; issue 13's goal is the GPU's)"
else
  # Issue 13: does the learner hide the envs? The paper's config, updates from frame 1000,
  # each server one env, stepped over StepStream while the learner updates.
  python scripts/bench_train.py --device "$DEVICE" --frames "${E2E_FRAMES:-4000}" --seed-frames 1000 --no-write
fi

if [ "${SKIP_TRAIN:-0}" = 1 ]; then
  echo "SKIP_TRAIN=1: skipping the pixel run"
  exit 0
fi

if [ $QUICK = 1 ]; then
  # Shortened: the `tiny` preset (hidden 32, batch 8, 4 conv channels) on 32x32 FAST frames
  # (no shadows: cheap in software), 450 updates and two one-episode evaluations; checks the
  # pixel loop on the device, not learning.
  FRAMES=${FRAMES:-2000}
  ARGS=(--preset tiny --image-size 32 --render-quality fast --set eval_every_frames=1000
        --set eval_episodes=1)
else
  # The paper's dmc-medium config (hidden 1024, batch 256, 84x84x9) on a budget that fits in
  # 9 minutes on one recent GPU; evaluation every 10000 frames, 5 episodes.
  FRAMES=${FRAMES:-60000}
  ARGS=(--preset dmc-medium --set eval_every_frames=10000 --set eval_episodes=5)
fi
rm -rf "$OUT"
for ALGO in ${ALGOS:-cp3er drqv2}; do
echo "=== pixel training on $DEVICE: $TASK, $ALGO"
rc=0
timeout --signal=TERM "$TRAIN_TIMEOUT" $CP3ER train --algo "$ALGO" --task "$TASK" --obs pixels \
  --device "$DEVICE" --frames "$FRAMES" --seed 1 "${ARGS[@]}" --out "$OUT/$ALGO" --log warn || rc=$?
if [ $rc = 124 ]; then
  echo "the pixel run hit the ${TRAIN_TIMEOUT}s cap before $FRAMES frames (see the rows below)"
elif [ $rc != 0 ]; then
  echo "cp3er train --algo $ALGO failed with status $rc" >&2
  exit $rc
fi

echo "=== result: $ALGO"
python - "$OUT/$ALGO/metrics.jsonl" "$DEVICE" "$FRAMES" <<'EOF'
import json
import sys

path, device, budget = sys.argv[1], sys.argv[2], int(sys.argv[3])
rows = [json.loads(line) for line in open(path) if line.strip()]
train = [r for r in rows if r.get("kind") == "train"]
evals = [r for r in rows if r.get("kind") == "eval"]
last = train[-1] if train else {}
frames, wall = last.get("frame", 0), last.get("wall_time", 0.0)
print(f"device {device}: {frames} of {budget} frames in {wall:.0f} s = {frames / max(wall, 1e-9):.0f} fps overall")
upd = [r for r in train if r.get("updates_in_row")]
if upd:
    n = sum(r["updates_in_row"] for r in upd)
    t = sum(r["update_s"] for r in upd)
    print(f"updates: {n}, {1000 * t / max(n, 1):.1f} ms per update (inside the loop)")
for r in evals:
    print(f"eval at frame {r['frame']}: return {r['episode_return']:.1f} ± {r.get('episode_return_std', 0):.1f} ({r.get('episodes')} episodes)")
if not evals:
    sys.exit("no eval rows: the run did not reach its first evaluation")
EOF
done
