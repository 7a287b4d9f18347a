# Shared by the experiment scripts (source it): one run per folder, skipped when it is done,
# several at once.

# run_in DIR LOG CMD...: runs CMD (stdout and stderr to LOG) in a fresh DIR, unless DIR/.done
# says an earlier call finished it; marks DIR/.done when CMD exits 0 without saying that it was
# interrupted (`cp3er train` after SIGTERM: a checkpoint, exit 0). With RUN_KEEP=1 it keeps
# DIR and appends to LOG (a resumed run).
run_in() {
  local dir=$1 log=$2
  shift 2
  if [ -f "$dir/.done" ]; then echo "skip $dir (done)"; return 0; fi
  local start=0
  if [ "${RUN_KEEP:-0}" = 1 ]; then
    echo "$(date -u +%H:%M:%S) resume $dir"
    [ -f "$log" ] && start=$(wc -c < "$log")
    "$@" >> "$log" 2>&1
  else
    rm -rf "$dir"; mkdir -p "$dir"
    echo "$(date -u +%H:%M:%S) start $dir"
    "$@" > "$log" 2>&1
  fi
  local rc=$?
  # `cp3er train` stopped by SIGTERM or Ctrl-C exits 0 after its checkpoint: not done.
  if [ $rc = 0 ] && tail -c +$((start + 1)) "$log" | tail -n 3 | grep -q "^interrupted, checkpoint written"; then
    echo "$(date -u +%H:%M:%S) stopped $dir (interrupted; the same command resumes it)"
    return 0
  fi
  [ $rc = 0 ] && touch "$dir/.done"
  echo "$(date -u +%H:%M:%S) done  $dir (rc $rc)"
}

# wait_slot N: waits while N or more background jobs of this shell run.
wait_slot() {
  while [ "$(jobs -rp | wc -l)" -ge "$1" ]; do sleep 2; done
}

# train_in DIR ARGS...: `$CP3ER train ARGS --out DIR --log warn` through run_in (log DIR.log),
# one torch thread, at niceness ${NICE:-0}. A run that was stopped before it finished (no
# DIR/.done, a checkpoint in DIR) goes on from its latest checkpoint with `train --resume`, its
# own config and its saved replay where it has one; RESUME=0 starts it afresh instead.
train_in() {
  local dir=$1
  shift
  if [ "${RESUME:-1}" = 1 ] && [ ! -f "$dir/.done" ] && [ -f "$dir/checkpoints/latest.safetensors" ]; then
    RUN_KEEP=1 run_in "$dir" "$dir.log" nice -n "${NICE:-0}" env OMP_NUM_THREADS=1 "$CP3ER" train \
      --resume "$dir" --log warn
  else
    run_in "$dir" "$dir.log" nice -n "${NICE:-0}" env OMP_NUM_THREADS=1 "$CP3ER" train "$@" \
      --out "$dir" --log warn
  fi
}

# for_each_run FN: `FN task algo seed` for each of $SEEDS x $TASKS x $ALGOS, $PARALLEL at once;
# returns when all have ended.
for_each_run() {
  local fn=$1 seed task algo
  for seed in $SEEDS; do
    for task in $TASKS; do
      for algo in $ALGOS; do
        wait_slot "$PARALLEL"
        "$fn" "$task" "$algo" "$seed" &
      done
    done
  done
  wait
}
