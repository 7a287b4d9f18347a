"""Fixtures of the env-server tests (helpers live in envserver_testlib.py)."""

from __future__ import annotations

import pytest
from envserver_testlib import REPORT_ROWS, TEST_TASKS, ServerProcess, write_report

# fixtures/ holds modules the servers load (--tasks-module), not tests.
collect_ignore = ["fixtures"]

# Every test gets this many seconds unless it sets its own @pytest.mark.timeout (pytest-timeout,
# pinned in env-server/requirements.txt): a hang becomes a failure, not a stuck CI job.
DEFAULT_TIMEOUT_S = 300


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("timeout"):
        return
    for item in items:
        if item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(DEFAULT_TIMEOUT_S))


@pytest.fixture(scope="session")
def server():
    """One shared server (test tasks on) for the tests that need no special flags."""
    s = ServerProcess(*TEST_TASKS, "--max-sessions", "64")
    yield s
    assert s.alive(), f"the shared server died:\n{s.log()}"
    assert s.stop() == 0


@pytest.fixture(scope="session")
def stub(server):
    return server.stub()


def pytest_sessionfinish(session, exitstatus):
    # Figures go to .cache/artifacts/reliability/server.json (ignored);
    # scripts/reliability_report.py updates docs/reliability.md from it.
    if exitstatus == 0 and REPORT_ROWS:
        write_report()
