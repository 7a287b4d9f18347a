"""One token variable: CP3ER_ENV_TOKEN is what the server checks and what the CLI, the probe, the
Python client and the Node client send, so a user who sets it once is seen by every side. The
CLI's old name, CP3ER_TOKEN, is no longer read.

Each client calls a recording gRPC server (it answers UNIMPLEMENTED to everything and keeps the
`authorization` metadata of each call); the server is checked against calls with and without
the token."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from concurrent import futures
from pathlib import Path

import grpc
import pytest
from cli_support import ROOT

TOKEN_VAR = "CP3ER_ENV_TOKEN"
pytestmark = pytest.mark.timeout(180)


class Recorder(grpc.GenericRpcHandler):
    """Keeps (method, authorization) of every call; answers none of them (UNIMPLEMENTED)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str | None]] = []

    def service(self, handler_call_details):  # noqa: ANN001 - grpc's own type
        metadata = dict(handler_call_details.invocation_metadata)
        self.calls.append((handler_call_details.method, metadata.get("authorization")))
        return None


@pytest.fixture
def recorder() -> Iterator[tuple[Recorder, str]]:
    rec = Recorder()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), handlers=[rec])
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield rec, f"127.0.0.1:{port}"
    server.stop(0)


def env_with(**kv: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in (TOKEN_VAR, "CP3ER_TOKEN")}
    env.update(kv)
    return env


def sent(rec: Recorder) -> set[str | None]:
    return {auth for _, auth in rec.calls}


def test_the_probe_sends_the_env_token(recorder: tuple[Recorder, str]) -> None:
    rec, addr = recorder
    p = subprocess.run([sys.executable, "-m", "cp3er_env_server.probe", "--address", addr],
                       env=env_with(**{TOKEN_VAR: "tok-probe"}), capture_output=True, text=True,
                       timeout=60)
    assert p.returncode != 0  # UNIMPLEMENTED
    assert sent(rec) == {"Bearer tok-probe"}


def test_the_python_client_sends_the_env_token(recorder: tuple[Recorder, str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    from cp3er_client import EnvClient

    rec, addr = recorder
    monkeypatch.setenv(TOKEN_VAR, "tok-python")
    client = EnvClient(addr, timeout=10)
    with pytest.raises(Exception):
        client.list_tasks()
    assert sent(rec) == {"Bearer tok-python"}


def test_the_node_client_sends_the_env_token(recorder: tuple[Recorder, str]) -> None:
    rec, addr = recorder
    script = (f"const {{ EnvClient }} = require({str(ROOT / 'clients/node/src/index.js')!r});"
              f"new EnvClient({addr!r}).listTasks().then(() => process.exit(0), () => process.exit(3));")
    p = subprocess.run(["node", "-e", script], env=env_with(**{TOKEN_VAR: "tok-node"}),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 3, p.stderr
    assert sent(rec) == {"Bearer tok-node"}


@pytest.mark.parametrize("var", [TOKEN_VAR, "CP3ER_TOKEN"])
def test_the_cli_sends_the_env_token_and_not_the_old_name(
        cp3er: Path, recorder: tuple[Recorder, str], tmp_path: Path, var: str) -> None:
    rec, addr = recorder
    p = subprocess.run([str(cp3er), "train", "--servers", addr, "--task", "dmc/cartpole_swingup",
                        "--obs", "state", "--preset", "tiny", "--frames", "100",
                        "--server-timeout", "3", "--out", str(tmp_path / "run")],
                       env=env_with(**{var: "tok-cli"}), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode != 0  # the recorder serves nothing
    assert sent(rec) == ({"Bearer tok-cli"} if var == TOKEN_VAR else {None}), p.stderr


def test_the_server_checks_the_env_token(tmp_path: Path) -> None:
    port_file = tmp_path / "port"
    server = subprocess.Popen(
        [sys.executable, "-m", "cp3er_env_server.server", "--port", "0", "--port-file",
         str(port_file)], env=env_with(**{TOKEN_VAR: "tok-server"}), stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True)
    try:
        import time

        from cp3er_client import EnvClient
        from cp3er_client.errors import RemoteError

        deadline = time.monotonic() + 120
        while not port_file.is_file() or not port_file.read_text().strip():
            assert server.poll() is None and time.monotonic() < deadline, "server did not start"
            time.sleep(0.1)
        addr = f"127.0.0.1:{int(port_file.read_text())}"
        with pytest.raises(RemoteError) as refused:
            EnvClient(addr, token="", timeout=30).list_tasks("dmc/cartpole")
        assert refused.value.code == grpc.StatusCode.UNAUTHENTICATED
        assert EnvClient(addr, token="tok-server", timeout=30).list_tasks("dmc/cartpole")
    finally:
        server.terminate()
        server.wait(timeout=30)
