"""Start a `cp3er-env-server` child process on a free loopback port, from Python.

The one launcher of the Python side: the env-server's tests, the clients' tests, the
cross-language tests and the benchmarks all start their servers with it.

    from cp3er_env_server.launch import LocalServer

    with LocalServer("--workers", "2") as server:
        client = cp3er_client.EnvClient(server.address)
        ...

The server listens on 127.0.0.1 (unless the arguments say `--listen`) on the port the OS picks
(`--port 0`); it writes that port to a `--port-file`, which is how the launcher knows it is ready.
Its stdout and stderr go to a log file (`log_path`, `output`). `stop()` sends SIGTERM, which
drains the server, and SIGKILL after `timeout` seconds.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import TracebackType

#: The command that runs the server in this interpreter.
PYTHON_COMMAND = (sys.executable, "-m", "cp3er_env_server.server")


class LocalServer:
    """A server child process on a loopback port; `address` is `127.0.0.1:PORT` once ready."""

    def __init__(self, *args: str, command: list[str] | tuple[str, ...] | None = None,
                 env: dict[str, str] | None = None, base_env: dict[str, str] | None = None,
                 cwd: str | os.PathLike[str] | None = None, log_path: Path | None = None,
                 wait: bool = True, startup_timeout: float = 120.0) -> None:
        """`args` are the server's flags; `command` replaces `python -m cp3er_env_server.server`;
        `base_env` replaces os.environ and `env` is added on top; `log_path` keeps the log there
        (else in a temporary folder removed by `stop`); `wait` waits until the port is known."""
        self._tmp = tempfile.TemporaryDirectory(prefix="cp3er-env-server-")
        self.port_file = Path(self._tmp.name) / "port"
        tmp = Path(self._tmp.name)
        self.log_path = Path(log_path) if log_path is not None else tmp / "server.log"
        listen = [] if "--listen" in args else ["--listen", "127.0.0.1"]
        self.args = [*(command or PYTHON_COMMAND), *listen, "--port", "0",
                     "--port-file", str(self.port_file), *args]
        full_env = {**(os.environ if base_env is None else base_env), **(env or {})}
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed by stop()
        self.proc = subprocess.Popen(self.args, stdout=self._log, stderr=subprocess.STDOUT,
                                     env=full_env, cwd=cwd)
        self.port = 0
        if wait:
            self.wait_ready(startup_timeout)

    def wait_ready(self, timeout: float = 120.0) -> None:
        """Waits until the server has written its port; RuntimeError (with the log) if it exits
        first, TimeoutError after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            text = self.port_file.read_text().strip() if self.port_file.is_file() else ""
            if text:
                self.port = int(text)
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"the env server exited with {self.proc.returncode} before "
                                   f"listening ({' '.join(self.args)}):\n{self.output}")
            time.sleep(0.05)
        raise TimeoutError(f"the env server did not listen within {timeout} s:\n{self.output}")

    @property
    def address(self) -> str:
        """`127.0.0.1:PORT` (the port is 0 until `wait_ready` returned)."""
        return f"127.0.0.1:{self.port}"

    @property
    def output(self) -> str:
        """What the server has logged so far (stdout and stderr)."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text() if self.log_path.exists() else ""

    def alive(self) -> bool:
        """Whether the process still runs."""
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL, as a crash would."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM (the server drains), SIGKILL after `timeout` s; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        with contextlib.suppress(OSError):
            self._tmp.cleanup()
        return self.proc.returncode

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()
