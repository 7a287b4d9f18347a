"""Fixtures for the cross-language tests: the `cp3er` binary against real env servers."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from cli_support import BINARY, Server

# Every test gets this many seconds unless it sets its own @pytest.mark.timeout (pytest-timeout,
# pinned in env-server/requirements.txt): a hang becomes a failure, not a stuck CI job.
DEFAULT_TIMEOUT_S = 900


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("timeout"):
        return
    for item in items:
        if item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(DEFAULT_TIMEOUT_S))


@pytest.fixture(scope="session")
def cp3er() -> Path:
    if not BINARY.exists():
        pytest.fail(f"{BINARY} is missing: run scripts/setup.sh")
    return BINARY


@pytest.fixture()
def start_server(tmp_path: Path) -> Iterator[Callable[..., Server]]:
    """Starts servers on demand (extra server flags as arguments); all are killed at the end."""
    started: list[Server] = []

    def start(*args: str) -> Server:
        s = Server(tmp_path, f"server{len(started)}", *args)
        started.append(s)
        return s

    yield start
    for s in started:
        s.kill()
