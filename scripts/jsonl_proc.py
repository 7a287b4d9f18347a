"""A benchmark side: a child process that answers one JSON object per line on stdin with one
JSON object per line on stdout (scripts/bench_update.py and scripts/bench_envs.py use it)."""

from __future__ import annotations

import json
import selectors
import subprocess
from pathlib import Path


class JsonLinesProcess:
    """`argv` started in `cwd` with `env`; `ask` sends a command and waits `timeout` seconds for
    the reply line; `close` sends `quit` (the protocol's stop message) and waits for the exit."""

    def __init__(self, name: str, argv: list[str], cwd: Path, env: dict[str, str] | None,
                 timeout: float, quit: dict) -> None:
        self.name, self.timeout, self.quit = name, timeout, quit
        self.p = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True, bufsize=1)
        self.sel = selectors.DefaultSelector()
        assert self.p.stdout is not None
        self.sel.register(self.p.stdout, selectors.EVENT_READ)

    def ask(self, cmd: dict) -> dict:
        assert self.p.stdin is not None and self.p.stdout is not None
        self.p.stdin.write(json.dumps(cmd) + "\n")
        self.p.stdin.flush()
        if not self.sel.select(self.timeout):
            self.close()
            raise SystemExit(f"{self.name}: no reply to {cmd} within {self.timeout:.0f} s")
        line = self.p.stdout.readline()
        if not line:
            raise SystemExit(f"{self.name} exited (status {self.p.wait()}) on {cmd}")
        return json.loads(line)

    def close(self) -> None:
        if self.p.poll() is None:
            try:
                assert self.p.stdin is not None
                self.p.stdin.write(json.dumps(self.quit) + "\n")
                self.p.stdin.flush()
                self.p.wait(timeout=30)
            except (OSError, subprocess.TimeoutExpired):
                self.p.kill()
                self.p.wait()
