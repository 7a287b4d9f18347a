#!/usr/bin/env bash
# The authors' code as a second reference (docs/results.md, "The check against the authors' code"; docs/log/2026-12-21-releases.md): the
# DrQ-v2 release (facebookresearch/drqv2 at c0c650b) or the CP3ER release (jzndd/CP3ER at 1c63a42),
# run on the CPU at `dmc-cpu`'s settings, each seed beside ours on the same task, seeds and frames.
#
#   RELEASE=drqv2 SRC=~/src/drqv2 TASK=cartpole_balance SEEDS="1 2" scripts/experiments/release.sh
#
# SRC is a clone of the release (`git clone https://github.com/facebookresearch/drqv2`, or
# jzndd/CP3ER for RELEASE=cp3er); it is copied to $OUT/src-$RELEASE, checked out at the commit
# above, and patched there with scripts/experiments/release/$RELEASE.patch (this repository is not
# touched). The patch changes only what the CPU sizes and today's packages force; each hunk says
# why:
#   - image size, encoder width and repr_dim: from REL_IMAGE_SIZE / REL_ENCODER_CHANNELS (the
#     release hard-codes 84x84 and 32 * 35 * 35);
#   - REL_FAST_RENDER=1: no multisampling and no shadows, cp3er's `render_quality = "fast"`;
#   - CP3ER only: the MoG critic's init scale from REL_INIT_SCALE (dmc-cpu's 0.1; release 1e-3);
#   - the float32 action spec (the installed dm_control's action_scale gives float64 bounds,
#     which the release's replay asserts against), an int seed for Python 3.11's random.seed,
#     and the imports of torchvision, cv2 and wandb, which the runs do not use.
# Everything else is a Hydra override on the command line below: dmc-cpu's lr 3e-4, batch 128,
# hidden 1024 -> 128, 1000 seed frames, the preset version's uniform exploration (v3: 10000
# frames; v1 and v2: 2000), one replay worker, CPU, one torch thread. `agent.num_expl_steps`
# counts frames in the CP3ER release (its train.py compares it with `global_frame`) and agent
# steps in the DrQ-v2 release (drqv2.py's `act` compares it with `global_step`), so the DrQ-v2
# release gets half the frames. (Before 2026-12-25 both got 2000: the DrQ-v2 release's v1 runs
# took 4000 uniform frames, against our 2000.)
#
# Environment knobs (defaults in brackets): RELEASE [drqv2]  SRC (required)  TASK [cartpole_balance]
#   SEEDS ["1 2"]  FRAMES [100000]  PARALLEL [2]  OUT [runs/release]  EXPORT [1]: import each
#   finished run's eval rows into docs/data/ as algo release-$RELEASE.  IMAGE_SIZE [64, dmc-cpu
#   v2's and v3's; 32 for v1's runs].  PRESET_VERSION [3 at 64x64, 1 at 32x32; 2 for v2's
#   2000 exploration frames].  CP3ER [target/release/cp3er]: gives the version's exploration frames.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$ROOT"
source scripts/env.sh
source scripts/experiments/lib.sh
RELEASE=${RELEASE:-drqv2}
TASK=${TASK:-cartpole_balance}
SEEDS=${SEEDS:-"1 2"}
FRAMES=${FRAMES:-100000}
PARALLEL=${PARALLEL:-2}
OUT=${OUT:-runs/release}
EXPORT=${EXPORT:-1}
case $RELEASE in
  drqv2) COMMIT=c0c650b76c6e5d22a7eb5f2edffd1440fe94f8ef
         TASK_ARGS=("task@_global_=$TASK") ;;
  cp3er) COMMIT=1c63a42c132d82f1cd21fd1053341ebdd8765fee
         # The CP3ER release has no config for some suite tasks (cartpole_balance): it takes any
         # suite task by name, so an easy-group config with the task's name is the same config.
         TASK_ARGS=("task@_global_=finger_spin" "task_name=$TASK" use_wb=false save_snapshot=false
                    save_checkpoint=false) ;;
  *) echo "RELEASE must be drqv2 or cp3er, not '$RELEASE'" >&2; exit 2 ;;
esac
[ -n "${SRC:-}" ] && git -C "$SRC" cat-file -e "$COMMIT^{commit}" 2>/dev/null || {
  echo "SRC must be a git clone of the $RELEASE release holding commit $COMMIT (see the header of $0)" >&2
  exit 2; }

# A venv on top of the project's (torch, dm_control, mujoco) with what the release adds.
VENV=$OUT/venv
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV" || exit 1
  site=$("$ROOT/.venv/bin/python" -c 'import site; print(site.getsitepackages()[0])')
  "$VENV/bin/python" -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'cp3er-venv.pth').write_text('$site\n')"
  "$VENV/bin/pip" install -q "hydra-core==1.3.8" "hydra-submitit-launcher==1.2.0" "termcolor==3.4.0" || exit 1
fi
WORK=$OUT/src-$RELEASE
if [ ! -f "$WORK/.patched" ]; then
  rm -rf "$WORK"
  git clone -q "$SRC" "$WORK" && git -C "$WORK" checkout -q "$COMMIT" \
    && git -C "$WORK" apply "$ROOT/scripts/experiments/release/$RELEASE.patch" || exit 1
  touch "$WORK/.patched"
fi

# dmc-cpu's image size and frames, passed to the patch and recorded in the run's
# .hydra/config.yaml (the `+cp3er_*` keys, which the release does not read), from where
# `results.py import-release` labels the rows.
IMAGE_SIZE=${IMAGE_SIZE:-64}
# The dmc-cpu version whose settings these are: v3 (or v2) at 64x64, v1 at 32x32.
PRESET_VERSION=${PRESET_VERSION:-$([ "$IMAGE_SIZE" = 32 ] && echo 1 || echo 3)}
# The uniform frames of that version, as `cp3er config` prints them (not a copy of the preset).
CP3ER=${CP3ER:-target/release/cp3er}
[ -x "$CP3ER" ] || cargo build --release -p cp3er || exit 1
EXPL_FRAMES=$("$CP3ER" config --task "dmc/$TASK" --preset "dmc-cpu@$PRESET_VERSION" | sed -n 's/^exploration_frames = //p')
[ -n "$EXPL_FRAMES" ] || { echo "cp3er config printed no exploration_frames for dmc-cpu@$PRESET_VERSION" >&2; exit 1; }
NUM_EXPL_STEPS=$([ "$RELEASE" = drqv2 ] && echo $((EXPL_FRAMES / 2)) || echo "$EXPL_FRAMES")
RENDER_QUALITY=fast
FAST_RENDER=$([ "$RENDER_QUALITY" = fast ] && echo 1 || echo 0)
run_release() { # task algo seed (algo unused: one release per call)
  local dir
  dir=$(realpath -m "$OUT/$1/$RELEASE-s$3")
  run_in "$dir" "$dir.log" env -C "$WORK" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 MUJOCO_GL=egl \
    REL_IMAGE_SIZE=$IMAGE_SIZE REL_ENCODER_CHANNELS=16 REL_FAST_RENDER=$FAST_RENDER REL_INIT_SCALE=0.1 \
    "$(cd "$VENV" && pwd)/bin/python" train.py "${TASK_ARGS[@]}" "seed=$3" device=cpu lr=3e-4 \
    batch_size=128 agent.hidden_dim=128 num_seed_frames=1000 "agent.num_expl_steps=$NUM_EXPL_STEPS" \
    "num_train_frames=$((FRAMES + 10))" save_video=false use_tb=false replay_buffer_num_workers=1 \
    "+cp3er_image_size=$IMAGE_SIZE" +cp3er_preset=dmc-cpu "+cp3er_preset_version=$PRESET_VERSION" "+cp3er_render_quality=$RENDER_QUALITY" \
    "hydra.run.dir=$dir"
  if [ "$EXPORT" = 1 ] && [ -f "$dir/.done" ]; then
    python scripts/results.py import-release "$dir" --release "$RELEASE" --task "dmc/$1"
  fi
}
TASKS=$TASK ALGOS=$RELEASE for_each_run run_release
if [ "$EXPORT" = 1 ]; then python scripts/results.py build; fi
