"""Server errors arrive as exceptions with the server's status code and message."""

from __future__ import annotations

import socket
import time

import grpc
import numpy as np
import pytest
from pyclient_server import address, make_server  # noqa: F401 (pytest fixtures)

from cp3er_client import (
    DeadlineExceededError,
    EnvClient,
    FailedPreconditionError,
    InvalidArgumentError,
    NotFoundError,
    RemoteEnv,
    RemoteError,
    UnavailableError,
)


def test_unknown_task_names_the_closest(address: str) -> None:
    with pytest.raises(NotFoundError) as caught:
        RemoteEnv(address, "dmc/cheetah_rn")
    error = caught.value
    assert error.code == grpc.StatusCode.NOT_FOUND
    assert error.method == "OpenSession"
    assert "dmc/cheetah_run" in error.message  # the server's suggestion, passed through
    assert isinstance(error, LookupError) and isinstance(error, RemoteError)


def test_option_out_of_range(address: str) -> None:
    with pytest.raises(InvalidArgumentError) as caught:
        RemoteEnv(address, "dmc/cheetah_run", image_size=8)
    assert caught.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "image_size" in caught.value.message
    assert isinstance(caught.value, ValueError)


def test_bad_actions(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", observations="state") as env:
        env.reset(seed=0)
        with pytest.raises(InvalidArgumentError) as caught:
            env.step(np.full(6, 2.0, np.float32))
        assert caught.value.method == "Step"
        assert "2" in caught.value.message  # names the value (and the bounds)
        with pytest.raises(InvalidArgumentError) as caught:
            env.step(np.zeros(5, np.float32))
        assert "6" in caught.value.message  # names the expected shape
        with pytest.raises(InvalidArgumentError):
            env.step(np.array([np.nan, 0, 0, 0, 0, 0], np.float32))
        # A rejected request leaves the session usable.
        _, _, terminated, truncated, _ = env.step(np.zeros(6, np.float32))
        assert not terminated and not truncated


def test_step_before_reset(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", observations="state") as env:
        with pytest.raises(FailedPreconditionError) as caught:
            env.step(np.zeros(6, np.float32))
        assert caught.value.code == grpc.StatusCode.FAILED_PRECONDITION


def test_closed_session_is_not_found(address: str) -> None:
    with EnvClient(address) as client:
        session = client.open_session("dmc/cheetah_run", observations="state")
        session.close()
        session.close()  # twice is fine
        with pytest.raises(NotFoundError):
            client.call("Reset", client_reset_request(session.id))


def client_reset_request(session_id: str) -> object:
    from cp3er_client.client import pb

    return pb.ResetRequest(session_id=session_id)


def test_deadline() -> None:
    """A peer that accepts TCP connections but never answers: the call ends at its timeout."""
    with socket.socket() as silent:
        silent.bind(("127.0.0.1", 0))
        silent.listen(8)
        port = silent.getsockname()[1]
        with EnvClient(f"127.0.0.1:{port}", timeout=0.5) as client:
            started = time.monotonic()
            with pytest.raises(DeadlineExceededError) as caught:
                client.list_tasks()
            assert time.monotonic() - started < 10
    assert caught.value.code == grpc.StatusCode.DEADLINE_EXCEEDED
    assert isinstance(caught.value, TimeoutError)


def test_no_server() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # free once closed: nobody listens there
    with EnvClient(f"127.0.0.1:{port}", timeout=5) as client, pytest.raises(UnavailableError):
        client.list_tasks()


def test_list_tasks(address: str) -> None:
    with EnvClient(address) as client:
        tasks = client.list_tasks("dmc/cheetah")
        assert [t.name for t in tasks] == ["dmc/cheetah_run"]
        assert tasks[0].suite == "dmc" and tasks[0].max_episode_env_steps == 1000
        assert client.list_tasks("nope/") == []


def test_token(tmp_path, make_server) -> None:
    token_file = tmp_path / "token"
    token_file.write_text("s3cret\n")
    srv = make_server("--token-file", str(token_file))
    with EnvClient(srv.address, token="wrong") as client, pytest.raises(RemoteError) as caught:
        client.list_tasks("dmc/cheetah")
    assert caught.value.code == grpc.StatusCode.UNAUTHENTICATED
    with EnvClient(srv.address, token="s3cret") as client:
        assert [t.name for t in client.list_tasks("dmc/cheetah")] == ["dmc/cheetah_run"]
