"""The experiment scripts' run bookkeeping (scripts/experiments/lib.sh), driven through
published.sh with a stand-in for the `cp3er` binary that logs its arguments: a finished run is
skipped, a run stopped after a checkpoint goes on with `train --resume`, and a run stopped before
its first checkpoint (or any run with RESUME=0) starts afresh."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# The stand-in: appends its arguments to $CALLS, makes the run directory as `train --out` would,
# writes a checkpoint, and fails (a run cut off) while $FAIL exists.
FAKE = """#!/bin/sh
echo "$*" >> "$CALLS"
out=""
prev=""
for a in "$@"; do
  if [ "$prev" = "--out" ] || [ "$prev" = "--resume" ]; then out=$a; fi
  prev=$a
done
mkdir -p "$out/checkpoints"
[ -n "$CHECKPOINT" ] && touch "$out/checkpoints/latest.safetensors"
[ -f "$FAIL" ] && exit 1
exit 0
"""


def run_published(tmp: Path, **env: str) -> list[str]:
    fake = tmp / "cp3er"
    if not fake.exists():
        fake.write_text(FAKE)
        fake.chmod(0o755)
    calls = tmp / "calls.txt"
    calls.unlink(missing_ok=True)
    full = dict(
        os.environ, CP3ER=str(fake), CALLS=str(calls), FAIL=str(tmp / "fail"),
        TASKS="dmc/cartpole_balance", ALGOS="cp3er", SEEDS="1", FRAMES="1000", EXPORT="0",
        PARALLEL="1", OUT=str(tmp / "runs"), **env,
    )
    subprocess.run(["bash", "scripts/experiments/published.sh"], cwd=REPO, env=full, check=True,
                   timeout=60, capture_output=True)
    return calls.read_text().splitlines() if calls.exists() else []


@pytest.mark.timeout(120)
def test_a_run_cut_off_after_a_checkpoint_resumes_and_a_finished_one_is_skipped(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "dmc_cartpole_balance" / "cp3er-s1"
    (tmp_path / "fail").touch()
    first = run_published(tmp_path, CHECKPOINT="1")
    assert len(first) == 1 and first[0].startswith("train --algo cp3er --task dmc/cartpole_balance")
    assert f"--out {run}" in first[0] and not (run / ".done").exists()
    (run / "marker").touch()  # a file of the cut-off run, which resuming must keep

    (tmp_path / "fail").unlink()
    second = run_published(tmp_path, CHECKPOINT="1")
    assert second == [f"train --resume {run} --log warn"]
    assert (run / "marker").exists() and (run / ".done").exists()

    assert run_published(tmp_path, CHECKPOINT="1") == []  # done: skipped


@pytest.mark.timeout(120)
def test_a_run_without_a_checkpoint_or_with_resume_0_starts_afresh(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "dmc_cartpole_balance" / "cp3er-s1"
    (tmp_path / "fail").touch()
    run_published(tmp_path)  # cut off before its first checkpoint
    (run / "marker").touch()
    again = run_published(tmp_path)
    assert len(again) == 1 and "--resume" not in again[0] and not (run / "marker").exists()

    run_published(tmp_path, CHECKPOINT="1")  # cut off after one
    (run / "marker").touch()
    fresh = run_published(tmp_path, CHECKPOINT="1", RESUME="0")
    assert len(fresh) == 1 and "--resume" not in fresh[0] and not (run / "marker").exists()
