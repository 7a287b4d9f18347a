"""The grpcio internals the server reads (cp3er_env_server.grpcio_internals) are what the
installed grpcio has: these fail when an upgrade changes them, before the server's handling of
cancelled streams or of aborted calls silently does."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent import futures

import grpc
import pytest

from cp3er_env_server.grpcio_internals import CallState, call_state

SERVICE = "test.Internals"
WAIT_S = 10


class Calls:
    """A grpcio server whose handlers record `call_state` of their calls."""

    def __init__(self) -> None:
        self.seen: dict[str, CallState] = {}
        self.ended = threading.Event()
        handlers = {
            "Abort": grpc.unary_unary_rpc_method_handler(self.abort),
            "Echo": grpc.stream_stream_rpc_method_handler(self.echo),
        }
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
        self.server.add_generic_rpc_handlers(
            (grpc.method_handlers_generic_handler(SERVICE, handlers),))
        port = self.server.add_insecure_port("127.0.0.1:0")
        self.server.start()
        self.address = f"127.0.0.1:{port}"

    def abort(self, request: bytes, context: grpc.ServicerContext) -> bytes:
        self.seen["before"] = call_state(context)
        try:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "aborted by the handler")
        except Exception:
            self.seen["raised"] = call_state(context)
            raise
        return b""  # pragma: no cover (abort raises)

    def echo(self, requests: Iterator[bytes], context: grpc.ServicerContext) -> Iterator[bytes]:
        def on_done() -> None:
            self.seen["ended"] = call_state(context)
            self.ended.set()

        context.add_callback(on_done)
        self.seen["during"] = call_state(context)
        yield from requests


@pytest.fixture
def calls() -> Iterator[Calls]:
    c = Calls()
    yield c
    c.server.stop(None)


def test_an_abort_is_told_by_the_aborted_flag(calls: Calls) -> None:
    with grpc.insecure_channel(calls.address) as channel, pytest.raises(grpc.RpcError) as info:
        channel.unary_unary(f"/{SERVICE}/Abort")(b"", timeout=WAIT_S)
    assert info.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert calls.seen["before"].aborted is False
    assert calls.seen["raised"].aborted is True


def test_a_half_closed_stream_is_not_cancelled(calls: Calls) -> None:
    with grpc.insecure_channel(calls.address) as channel:
        echo = channel.stream_stream(f"/{SERVICE}/Echo")
        assert list(echo(iter([b"a", b"b"]), timeout=WAIT_S)) == [b"a", b"b"]
        assert calls.ended.wait(WAIT_S)
    assert calls.seen["during"].client == "open"
    ended = calls.seen["ended"].client
    assert isinstance(ended, str) and ended != "cancelled"


@pytest.mark.parametrize("how", ["cancel", "drop the connection"])
def test_a_stream_the_client_gives_up_is_cancelled(calls: Calls, how: str) -> None:
    release = threading.Event()

    def requests() -> Iterator[bytes]:
        yield b"a"
        release.wait(WAIT_S)  # no half-close: the call is still open when the client goes

    channel = grpc.insecure_channel(calls.address)
    try:
        call = channel.stream_stream(f"/{SERVICE}/Echo")(requests(), timeout=WAIT_S)
        assert next(call) == b"a"
        if how == "cancel":
            call.cancel()
        else:
            channel.close()
        assert calls.ended.wait(WAIT_S)
    finally:
        release.set()
        channel.close()
    assert calls.seen["ended"].client == "cancelled"


def test_a_context_without_grpcio_state_reads_as_unknown() -> None:
    assert call_state(object()) == CallState(client=None, aborted=False)
    assert call_state(None) == CallState(client=None, aborted=False)
