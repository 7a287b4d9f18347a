# Shared by the experiment scripts (source it): one run per folder, skipped when it is done,
# several at once.

# run_in DIR LOG CMD...: runs CMD (stdout and stderr to LOG) in a fresh DIR, unless DIR/.done
# says an earlier call finished it; marks DIR/.done when CMD exits 0.
run_in() {
  local dir=$1 log=$2
  shift 2
  if [ -f "$dir/.done" ]; then echo "skip $dir (done)"; return 0; fi
  rm -rf "$dir"; mkdir -p "$dir"
  echo "$(date -u +%H:%M:%S) start $dir"
  "$@" > "$log" 2>&1
  local rc=$?
  [ $rc = 0 ] && touch "$dir/.done"
  echo "$(date -u +%H:%M:%S) done  $dir (rc $rc)"
}

# wait_slot N: waits while N or more background jobs of this shell run.
wait_slot() {
  while [ "$(jobs -rp | wc -l)" -ge "$1" ]; do sleep 2; done
}
