"""Helpers of the cross-language tests (not named conftest: env-server/tests imports its own)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

from cp3er_env_server.launch import LocalServer

ROOT = Path(__file__).resolve().parents[1]
BINARY = ROOT / "target" / "release" / "cp3er"
SERVER = ROOT / ".venv" / "bin" / "cp3er-env-server"


def exit_text(rc: int) -> str:
    """A subprocess's return code as a reader wants it: "exit 1", or "killed by SIGABRT"."""
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit {rc}"


class Server(LocalServer):
    """A cp3er-env-server subprocess on a free loopback port (the server package's launcher),
    logging to `tmp/<name>.log`, with FAST frames unless a test chooses."""

    def __init__(self, tmp: Path, name: str, *args: str) -> None:
        # FAST frames unless a test chooses (env-server/tests/envserver_testlib.py says why)
        if "--render-quality" not in args:
            args = (*args, "--render-quality", "fast")
        super().__init__(*args, command=[str(SERVER)], log_path=tmp / f"{name}.log")
        self.log = self.log_path
        self.addr = self.address


def train_cmd(binary: Path, out: Path, *extra: str, frames: int = 1000, task: str = "dmc/cartpole_swingup") -> list[str]:
    """A tiny, fast state-mode training command."""
    return [
        str(binary), "train", "--task", task, "--obs", "state", "--preset", "tiny",
        "--frames", str(frames), "--seed", "3", "--out", str(out),
        "--set", "eval_every_frames=500", "--set", "checkpoint_every_frames=500",
        *extra,
    ]


def run(cmd: list[str], timeout: float = 600, **kw: object) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, **kw)  # type: ignore[call-overload]



def _evals(out: Path) -> list[tuple[int, float]]:
    path = out / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    rows = []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:  # a row being written
            continue
    return [(r["frame"], r["episode_return"]) for r in rows if r.get("kind") == "eval"]


def train_evals(cmd: list[str], config: dict[str, str], out: Path, timeout: float,
                stop_above: float | None = None) -> tuple[list[tuple[int, float]], float]:
    """Runs `cp3er train` (`cmd`, plus `--set k=v` for each of `config`) writing to `out`; returns
    the eval rows as (frame, mean return) and the wall time. The run must exit 0. With
    `stop_above`, the run is stopped (SIGINT: checkpoint, then exit 0) at the first evaluation
    whose mean return is above it, as a learning test needs no more frames once it has passed."""
    for k, v in config.items():
        cmd = [*cmd, "--set", f"{k}={v}"]
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    started = time.time()
    log = out.parent / f"{out.name}.log"
    out.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, text=True)
        try:
            while proc.poll() is None:
                if time.time() - started > timeout:
                    raise subprocess.TimeoutExpired(cmd, timeout)
                if stop_above is not None and any(r > stop_above for _, r in _evals(out)):
                    proc.send_signal(signal.SIGINT)
                    proc.wait(timeout=120)
                    break
                time.sleep(1.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall = time.time() - started
    assert proc.returncode == 0, f"{exit_text(proc.returncode)}; log tail:\n{log.read_text()[-3000:]}"
    return _evals(out), wall
