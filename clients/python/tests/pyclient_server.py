"""Starts one real cp3er env server on a free loopback port for the whole test run.

The server is ``$CP3ER_ENV_SERVER`` if set, else ``<repo>/.venv/bin/cp3er-env-server``, else the
``cp3er-env-server`` on PATH. The server package's launcher
(``cp3er_env_server.launch.LocalServer``) starts it and reads its port from ``--port-file``.

Test modules import the fixtures from here (``from pyclient_server import address``) instead of
a conftest.py: a second top-level ``conftest`` module would shadow env-server/tests/conftest.py
(whose tests import from it) when both run in one pytest process. One server is shared by all
modules and stopped when the interpreter exits.
"""

from __future__ import annotations

import atexit
import os
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from cp3er_env_server.launch import PYTHON_COMMAND, LocalServer

REPO = Path(__file__).resolve().parents[3]
STARTUP_TIMEOUT_S = 120.0
# The server flags that add the tasks that fail on purpose (test/faulty, ...) and the integer
# action Gymnasium ids: env-server's tests' tasks module.
TEST_TASKS = ("--tasks-module", str(REPO / "env-server" / "tests" / "fixtures" / "test_tasks.py"))


def server_command() -> list[str]:
    override = os.environ.get("CP3ER_ENV_SERVER")
    if override:
        return [override]
    venv = REPO / ".venv" / "bin" / "cp3er-env-server"
    if venv.exists():
        return [str(venv)]
    found = shutil.which("cp3er-env-server")
    if found:
        return [found]
    return list(PYTHON_COMMAND)


class Server(LocalServer):
    """A server subprocess (the server package's launcher) with FAST frames unless a test
    chooses; ``address`` is ``127.0.0.1:PORT``, ``output`` what it has logged."""

    def __init__(
        self,
        *extra_args: str,
        env: dict[str, str] | None = None,
        command: list[str] | None = None,
        cwd: str | os.PathLike[str] | None = None,
        base_env: dict[str, str] | None = None,
    ) -> None:
        """``command`` replaces :func:`server_command`; ``base_env`` replaces ``os.environ``
        (``env`` is added on top of it); ``cwd`` is the server's working folder."""
        # FAST frames unless a test chooses (env-server/tests/envserver_testlib.py says why)
        quality = [] if "--render-quality" in extra_args else ["--render-quality", "fast"]
        super().__init__(*extra_args, *quality, command=command or server_command(), env=env,
                         base_env=base_env, cwd=cwd, startup_timeout=STARTUP_TIMEOUT_S)
        self.process = self.proc


_shared: list[Server] = []


def shared_server() -> Server:
    """The one server all test modules use, started on first use."""
    if not _shared or _shared[0].process.poll() is not None:
        _shared[:] = [Server()]
        atexit.register(_shared[0].stop)
    return _shared[0]


@pytest.fixture
def address() -> str:
    return shared_server().address


@pytest.fixture
def make_server() -> Iterator[Callable[..., Server]]:
    """Starts extra servers with other flags (stopped after the test)."""
    started: list[Server] = []

    def make(*args: str, env: dict[str, str] | None = None, **kwargs: Any) -> Server:
        started.append(Server(*args, env=env, **kwargs))
        return started[-1]

    yield make
    for srv in started:
        srv.stop()
