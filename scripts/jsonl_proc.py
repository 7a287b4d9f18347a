"""A benchmark side: a child process that answers one JSON object per line on stdin with one
JSON object per line on stdout, the writer of a benchmark's marked section of a doc
(scripts/bench_update.py and scripts/bench_envs.py use both), and the CPU's model name."""

from __future__ import annotations

import json
import platform
import selectors
import subprocess
from pathlib import Path


def lscpu_model() -> str:
    """The CPU's model name as lscpu prints it (else Python's guess)."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return platform.processor() or "unknown CPU"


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


def write_doc_section(doc: Path, begin: str, end: str, text: str, after: str) -> None:
    """Replaces the `begin` ... `end` block of `doc` with `text` (markers kept); without such a
    block, inserts it after the `after` marker, or at the end of the file."""
    old = doc.read_text() if doc.is_file() else "# Benchmarks\n"
    block = f"{begin}\n{text}{end}"
    b, e = old.find(begin), old.find(end)
    if b >= 0 and e > b:
        new = old[:b] + block + old[e + len(end):]
    else:
        at = old.find(after)
        new = (old[:at + len(after)] + "\n\n" + block + old[at + len(after):]
               if at >= 0 else old.rstrip() + "\n\n" + block + "\n")
    doc.write_text(new)
