"""`cp3er train` as a farm citizen: SIGTERM inside a burst of slow owed updates still stops the run,
checkpointed, within Docker's 10 s grace.

The burst: 32 envs on one server and one update per stored transition owe 32 updates per loop
iteration; hidden 1024 and batch 512 make each one take a large fraction of a second on one
thread, so a burst lasts far longer than the grace. The loop checks the stop flag before every
update (agent/cli/src/train.rs, `Learner::update`).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

GRACE_S = 10.0


def test_sigterm_in_a_burst_of_updates_exits_checkpointed_within_the_grace(
    cp3er: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    cmd = [
        str(cp3er), "train", "--task", "dmc/cartpole_swingup", "--obs", "state",
        "--preset", "tiny", "--envs-per-server", "32", "--frames", "1000000", "--out", str(out),
        "--set", "hidden_dim=1024", "--set", "batch_size=512", "--set", "update_every_steps=1",
        "--set", "seed_frames=64", "--set", "exploration_frames=64",
        "--set", "eval_episodes=0", "--set", "checkpoint_every_frames=1000000",
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        # Wait until the updates run (the loop logs its first one), then into the burst.
        deadline = time.time() + 300
        log = ""
        while "first update" not in log:
            assert p.poll() is None and time.time() < deadline, log
            log += p.stderr.readline()
        time.sleep(1.0)
        assert p.poll() is None
        t0 = time.time()
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=60)
        took = time.time() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    assert p.returncode == 0, stderr[-3000:]
    assert "interrupted, checkpoint written" in stdout, stdout
    assert took < GRACE_S, f"{took:.1f} s from SIGTERM to exit (grace {GRACE_S} s)"
    ckpt = out / "checkpoints" / "latest.safetensors"
    assert ckpt.is_file()
    header = json.loads(ckpt.read_bytes()[8 : 8 + int.from_bytes(ckpt.read_bytes()[:8], "little")])
    counters = json.loads(header["__metadata__"]["extra"])["counters"]
    assert counters["updates"] > 0, counters  # it was updating when the signal came
