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
# As `cp3er train` does after SIGTERM: a checkpoint, exit 0.
[ -f "$INTERRUPT" ] && echo "interrupted, checkpoint written: 10 frames" && exit 0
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
        INTERRUPT=str(tmp / "interrupt"),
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
def test_a_run_stopped_by_sigterm_exits_0_but_is_not_done(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "dmc_cartpole_balance" / "cp3er-s1"
    (tmp_path / "interrupt").touch()
    run_published(tmp_path, CHECKPOINT="1")
    assert not (run / ".done").exists()
    (tmp_path / "interrupt").unlink()
    assert run_published(tmp_path, CHECKPOINT="1") == [f"train --resume {run} --log warn"]
    assert (run / ".done").exists()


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


def test_critic_std_averages_the_train_rows_of_each_window(tmp_path: Path) -> None:
    import csv
    import json

    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"task": "dmc/cartpole_balance", "seed": 4}))
    rows = [
        {"kind": "train", "frame": 500, "critic_std": 9.0, "mean_q": 9.0, "critic_loss": 9.0},
        {"kind": "train", "frame": 1500, "critic_std": 0.2, "mean_q": 1.0, "critic_loss": 3.0},
        {"kind": "train", "frame": 2000, "critic_std": 0.4, "mean_q": 2.0, "critic_loss": 1.0},
        {"kind": "eval", "frame": 2000, "episode_return": 321.0},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "std.csv"
    p = subprocess.run(
        ["python3", "scripts/experiments/critic_std.py", "--label", "mog", str(run), "--at", "2000",
         "--window", "1000", "--csv", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )
    assert p.returncode == 0, p.stderr
    lines = [line for line in out.read_text().splitlines() if not line.startswith("#")]
    (got,) = list(csv.DictReader(lines))
    # The rows at 1500 and 2000 (in (1000, 2000]); the one at 500 is outside the window.
    assert (float(got["critic_std"]), float(got["mean_q"]), float(got["critic_loss"])) == (0.3, 1.5, 2.0)
    assert (got["seed"], float(got["eval_return"])) == ("4", 321.0)
    bad = subprocess.run(["python3", "scripts/experiments/critic_std.py", "--label", "mog", str(tmp_path)],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "not a run directory" in bad.stderr
