"""A server drained mid-run (SIGTERM, as `docker compose stop` or a pod's deletion sends): the
agent reports it down once its stream ends, never has it back, evaluates on the other server
meanwhile and finishes the run there. tests/test_compose.py checks the same with containers; this
one needs no container engine."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

from cli_support import train_cmd

FRAMES = 6000


def rows(out: Path) -> list[dict]:
    path = out / "metrics.jsonl"
    text = path.read_text() if path.is_file() else ""
    return [json.loads(x) for x in text.splitlines() if x.strip().endswith("}")]


def test_a_draining_server_is_dropped_and_evaluation_moves_on(cp3er: Path, tmp_path: Path, start_server) -> None:
    # Server 0 (the one evaluations go to first) drains for 3 s: it refuses new calls at once
    # but still answers its training stream until the grace ends.
    a, b = start_server("--drain-seconds", "3"), start_server()
    out = tmp_path / "run"
    cmd = train_cmd(cp3er, out, "--servers", f"{a.addr},{b.addr}", "--envs-per-server", "2",
                    "--set", "eval_every_frames=1000", frames=FRAMES)
    err_path = tmp_path / "train.err"
    with err_path.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    try:
        deadline = time.monotonic() + 300
        while not any(r.get("kind") == "eval" for r in rows(out)):
            assert proc.poll() is None, err_path.read_text()[-3000:]
            assert time.monotonic() < deadline, "no evaluation within 300 s"
            time.sleep(0.2)
        a.proc.send_signal(signal.SIGTERM)
        assert a.proc.wait(30) == 0, "not a clean drain"
        stdout, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    stderr = err_path.read_text()
    assert proc.returncode == 0, stderr[-3000:]
    assert f"done: {FRAMES} frames" in stdout, stdout[-2000:]
    lines = stderr.splitlines()
    down = [i for i, line in enumerate(lines) if "dropped out" in line]
    assert any(a.addr in lines[i] for i in down), stderr[-3000:]
    assert not any(b.addr in lines[i] for i in down), [lines[i] for i in down]
    last = max(i for i in down if a.addr in lines[i])
    assert not [x for x in lines[last:] if "env server ready" in x and a.addr in x], "it came back"
    # Every evaluation ran (one refused by the draining server went to the other), none skipped.
    evals = [r["frame"] for r in rows(out) if r.get("kind") == "eval"]
    # (An evaluation is due at every 1000 frames; the loop may be a few steps past it.)
    assert [f // 1000 for f in evals] == list(range(1, FRAMES // 1000 + 1)), (evals, stderr[-3000:])
    assert "evaluation failed and is skipped" not in stderr
