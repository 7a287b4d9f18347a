"""Helpers of the env-server tests: server processes on loopback ports, calls, the report.

Named uniquely (not `conftest`) because one pytest run also collects other folders' conftests.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import grpc

from cp3er_env_server.launch import LocalServer
from cp3er_env_server.proto import load

pb2, pb2_grpc = load()

SMALL = 16  # image size used by most tests (pixels of 3 x 16 x 16 per frame)
# The tasks that fail on purpose (test/faulty, test/hog, ...): a tasks module the servers load.
TEST_TASKS_MODULE = Path(__file__).resolve().parent / "fixtures" / "test_tasks.py"
TEST_TASKS = ("--tasks-module", str(TEST_TASKS_MODULE))


# The tests' servers draw FAST frames (no shadows, no multisampling: 8-18x cheaper with llvmpipe,
# scripts/bench_render.py) unless a test asks for SUITE: what the tests check of sessions and
# their frames does not depend on the quality. test_render_quality.py checks both, and the
# memory tests (test_server_budget.py, test_memory_bound) run SUITE, the servers' default.
TEST_RENDER_QUALITY = ("--render-quality", "fast")


def with_test_render_quality(args) -> list[str]:
    """`args` with --render-quality fast, unless they choose a quality."""
    return list(args) if "--render-quality" in args else [*args, *TEST_RENDER_QUALITY]


class ServerProcess(LocalServer):
    """`python -m cp3er_env_server.server --port 0 ...` (the package's launcher) with FAST
    frames unless `args` choose (see TEST_RENDER_QUALITY), and the tests' calls on it."""

    def __init__(self, *args: str, env: dict[str, str] | None = None, wait: bool = True,
                 cwd: str | os.PathLike[str] | None = None):
        super().__init__(*with_test_render_quality(args), env=env, wait=wait, cwd=cwd)

    def wait_workers(self, timeout: float = 120.0) -> None:
        """Waits until the env worker processes have imported their simulators (the server
        serves before that; a timing taken meanwhile shares the cores with their imports)."""
        deadline = time.monotonic() + timeout
        while not any(m in self.log() for m in ("env worker processes ready",
                                                 "env worker processes: none")):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise TimeoutError(f"env workers not ready after {timeout} s:\n{self.log()}")
            time.sleep(0.05)

    def channel(self, **opts) -> grpc.Channel:
        options = [("grpc.max_receive_message_length", 64 << 20),
                   ("grpc.max_send_message_length", 64 << 20)]
        options += list(opts.items())
        return grpc.insecure_channel(self.address, options=options)

    def stub(self) -> pb2_grpc.EnvServiceStub:
        return pb2_grpc.EnvServiceStub(self.channel())

    def log(self) -> str:
        return self.output


def open_session(stub, task: str, **kw) -> pb2.OpenSessionResponse:
    kw.setdefault("image_size", SMALL)
    return stub.OpenSession(pb2.OpenSessionRequest(task=task, **kw))


def code_of(fn, allow_ok: bool = False) -> tuple[grpc.StatusCode, str]:
    """Calls fn(); returns the status code and details of the RpcError it must raise (or OK
    when it succeeds and `allow_ok`)."""
    try:
        fn()
    except grpc.RpcError as e:
        return e.code(), e.details() or ""
    if allow_ok:
        return grpc.StatusCode.OK, ""
    raise AssertionError("the call succeeded; an error status was expected")


# ----------------------------------------------------------------------------------------------
# Reliability figures: what the reliability tests record is merged into an ignored artifact file
# (.cache/artifacts/reliability/server.json); scripts/reliability_report.py puts it into
# docs/reliability.md when someone means to. Tests never rewrite committed files.

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / ".cache" / "artifacts" / "reliability"
REPORT_ROWS: dict[str, tuple[str, str, str]] = {}
# The rows a complete run records; the script refreshes the doc only from a complete run.
REPORT_EXPECTED = ("fuzz", "sessions", "cancel", "kill", "memory", "loopback", "insecure", "tls",
                   "budget_open", "budget_concurrent", "budget_fuzz", "env_fault_step",
                   "env_fault_render", "env_fault_state", "env_fault_reset", "cancel_slow",
                   "deadline_open", "seeds", "workers_determinism", "worker_kill", "keepalive")


def record(key: str, fault: str, count: str, outcome: str) -> None:
    """Called by a reliability test once its assertions passed."""
    REPORT_ROWS[key] = (fault, count, outcome)


def write_report(path: Path | None = None) -> Path:
    """Merges the recorded rows into the JSON for scripts/reliability_report.py: a row of this
    run replaces the row of the same key, rows this run did not record (a `-k` subset) stay,
    each with the date of the run that recorded it."""
    import json
    import platform

    path = path or ARTIFACTS / "server.json"
    today = time.strftime("%Y-%m-%d", time.gmtime())
    rows: dict[str, dict] = {}
    try:
        rows = {r["key"]: r for r in json.loads(path.read_text())["rows"]}
    except (OSError, ValueError, KeyError, TypeError):
        rows = {}
    for k, (fault, count, outcome) in REPORT_ROWS.items():
        rows[k] = {"key": k, "fault": fault, "count": count, "outcome": outcome, "when": today}
    keys = [k for k in REPORT_EXPECTED if k in rows]
    keys += sorted(k for k in rows if k not in REPORT_EXPECTED)
    dates = sorted({rows[k].get("when", today) for k in keys})
    data = {
        "title": "Environment server",
        "intro": "Recorded by `env-server/tests` (`test_server_reliability.py`, "
                 "`test_server_budget.py`, `test_server_robustness.py`) from the counts and "
                 "measurements of their runs.",
        "command": ".venv/bin/python -m pytest -q env-server/tests",
        "when": dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}",
        "machine": f"{os.cpu_count()} CPUs, {platform.machine()}",
        "expected": list(REPORT_EXPECTED),
        "rows": [rows[k] for k in keys],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)
    return path
