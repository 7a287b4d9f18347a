"""Fixtures of the env-server tests (helpers live in envserver_testlib.py)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
from envserver_testlib import REPORT_BEGIN, REPORT_END, REPORT_EXPECTED, REPORT_ROWS, ServerProcess


@pytest.fixture(scope="session")
def server():
    """One shared server (test tasks on) for the tests that need no special flags."""
    s = ServerProcess("--test-tasks", "--max-sessions", "64")
    yield s
    assert s.alive(), f"the shared server died:\n{s.log()}"
    assert s.stop() == 0


@pytest.fixture(scope="session")
def stub(server):
    return server.stub()



def pytest_sessionfinish(session, exitstatus):
    if exitstatus != 0 or any(k not in REPORT_ROWS for k in REPORT_EXPECTED):
        return
    root = Path(__file__).resolve().parents[2]
    path = root / "docs" / "reliability.md"
    lines = [
        "## Environment server",
        "",
        "Written by `env-server/tests/test_server_reliability.py` (run: "
        "`.venv/bin/python -m pytest env-server/tests`) from the counts and measurements of its "
        "last passing run.",
        "",
        "| fault or bad input | how many | what happened |",
        "|---|---:|---|",
    ]
    for key in REPORT_EXPECTED:
        fault, count, outcome = REPORT_ROWS[key]
        lines.append(f"| {fault} | {count} | {outcome} |")
    for key, (fault, count, outcome) in sorted(REPORT_ROWS.items()):
        if key not in REPORT_EXPECTED:
            lines.append(f"| {fault} | {count} | {outcome} |")
    block = REPORT_BEGIN + "\n" + "\n".join(lines) + "\n" + REPORT_END
    text = path.read_text() if path.is_file() else "# Reliability\n"
    if REPORT_BEGIN in text and REPORT_END in text:
        head, rest = text.split(REPORT_BEGIN, 1)
        _, tail = rest.split(REPORT_END, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    with contextlib.suppress(OSError):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
