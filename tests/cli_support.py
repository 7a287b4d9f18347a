"""Helpers of the cross-language tests (not named conftest: env-server/tests imports its own)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

from cp3er_env_server.launch import LocalServer

ROOT = Path(__file__).resolve().parents[1]
BINARY = ROOT / "target" / "release" / "cp3er"
SERVER = ROOT / ".venv" / "bin" / "cp3er-env-server"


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



def train_evals(cmd: list[str], config: dict[str, str], out: Path, timeout: float) -> tuple[list[tuple[int, float]], float]:
    """Runs `cp3er train` (`cmd`, plus `--set k=v` for each of `config`) writing to `out`; returns
    the eval rows as (frame, mean return) and the wall time. The run must exit 0."""
    for k, v in config.items():
        cmd = [*cmd, "--set", f"{k}={v}"]
    started = time.time()
    p = run(cmd, timeout=timeout)
    wall = time.time() - started
    assert p.returncode == 0, p.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line]
    return [(r["frame"], r["episode_return"]) for r in rows if r.get("kind") == "eval"], wall
