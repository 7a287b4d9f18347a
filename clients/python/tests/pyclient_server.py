"""Starts one real cp3er env server on a free loopback port for the whole test run.

The server is ``$CP3ER_ENV_SERVER`` if set, else ``<repo>/.venv/bin/cp3er-env-server``, else the
``cp3er-env-server`` on PATH. Its address is read from the ``listening on HOST:PORT`` line it logs.

Test modules import the fixtures from here (``from pyclient_server import address``) instead of
a conftest.py: a second top-level ``conftest`` module would shadow env-server/tests/conftest.py
(whose tests import from it) when both run in one pytest process. One server is shared by all
modules and stopped when the interpreter exits.
"""

from __future__ import annotations

import atexit
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[3]
STARTUP_TIMEOUT_S = 120.0
_LISTENING = re.compile(r"listening on (\S+:\d+)")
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
    return [sys.executable, "-m", "cp3er_env_server"]


class Server:
    """A server subprocess; ``address`` is ``127.0.0.1:PORT``; ``output`` what it has logged."""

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
        env = {**(os.environ if base_env is None else base_env), **(env or {})}
        env["PYTHONUNBUFFERED"] = "1"
        # FAST frames unless a test chooses (env-server/tests/envserver_testlib.py says why)
        quality = [] if "--render-quality" in extra_args else ["--render-quality", "fast"]
        self.command = [
            *(command or server_command()), "--listen", "127.0.0.1", "--port", "0", *extra_args,
            *quality,
        ]
        self.process = subprocess.Popen(
            self.command,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
            cwd=cwd,
        )
        self.lines: list[str] = []
        self._found = threading.Event()
        self.address = ""
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not self._found.wait(0.1):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(
                    f"the env server did not start ({' '.join(self.command)}):\n{self.output}"
                )

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line)
            match = _LISTENING.search(line)
            if match and not self._found.is_set():
                self.address = match.group(1)
                self._found.set()

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        if self.process.stdout is not None:
            self.process.stdout.close()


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
