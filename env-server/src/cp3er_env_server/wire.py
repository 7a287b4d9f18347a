"""The service on the wire: how requests are read and responses written, and who may call.

`service_handler` registers the EnvService's methods with request parsing of our own, so that
bytes that do not decode are answered INVALID_ARGUMENT (`Malformed`; the generated code's
parsing failure would be INTERNAL), and a serializer that lets the merged replies of a session's
env worker processes through as the bytes they already are. `auth_interceptor` checks the
shared token.
"""

from __future__ import annotations

import hmac
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .service import Servicer

SERVICE = "cp3er.env.v1.EnvService"
HEALTH_PREFIX = "/grpc.health.v1.Health/"


class Malformed:
    """What the request deserializer returns for bytes that are not the request message."""

    def __init__(self, kind: str, error: Exception) -> None:
        self.message = f"request: not a valid {kind} ({type(error).__name__}: {error})"


def parser(cls):
    """The request deserializer of message class `cls`: the message, or a Malformed."""

    def parse(data: bytes):
        try:
            return cls.FromString(data)
        except Exception as e:
            return Malformed(cls.DESCRIPTOR.full_name, e)

    return parse


def serialize(message) -> bytes:
    """A response message's bytes; bytes pass through as they are (the merged, already
    serialized replies of a session's env worker processes, pool.py)."""
    return message if type(message) is bytes else message.SerializeToString()


def service_handler(servicer: Servicer, pb2):
    """The EnvService handlers with our own request parsing, so that bytes that do not decode
    get INVALID_ARGUMENT (the generated code's parsing failure would be INTERNAL)."""
    import grpc

    def unary(fn):
        def call(request, context):
            if isinstance(request, Malformed):
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)
            return fn(request, context)

        return call

    methods = {
        "ListTasks": (pb2.ListTasksRequest, pb2.ListTasksResponse),
        "OpenSession": (pb2.OpenSessionRequest, pb2.OpenSessionResponse),
        "CloseSession": (pb2.CloseSessionRequest, pb2.CloseSessionResponse),
        "Reset": (pb2.ResetRequest, pb2.ResetResponse),
        "Step": (pb2.StepRequest, pb2.StepResponse),
        "GetServerInfo": (pb2.GetServerInfoRequest, pb2.GetServerInfoResponse),
    }
    handlers = {
        name: grpc.unary_unary_rpc_method_handler(
            unary(getattr(servicer, name)),
            request_deserializer=parser(req),
            response_serializer=serialize if name in ("Step", "Reset") else resp.SerializeToString,
        )
        for name, (req, resp) in methods.items()
    }
    handlers["StepStream"] = grpc.stream_stream_rpc_method_handler(
        servicer.StepStream,  # checks for Malformed requests itself (stream.py)
        request_deserializer=parser(pb2.StepRequest),
        response_serializer=serialize,
    )
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


def auth_interceptor(token: str):
    """The interceptor that refuses (UNAUTHENTICATED) every call without metadata
    'authorization: Bearer <token>', except the health checks."""
    import grpc

    expected = f"Bearer {token}".encode()

    def deny(request, context):
        context.abort(
            grpc.StatusCode.UNAUTHENTICATED,
            "authorization: missing or wrong token; send metadata 'authorization: Bearer <token>'",
        )

    def deny_stream(request_iterator, context):
        deny(None, context)
        yield  # pragma: no cover

    class Interceptor(grpc.ServerInterceptor):
        def intercept_service(self, continuation, details):
            if details.method.startswith(HEALTH_PREFIX):
                return continuation(details)  # probes carry no credentials (see env.proto)
            got = ""
            for k, v in details.invocation_metadata or ():
                if k == "authorization":
                    got = v if isinstance(v, str) else v.decode(errors="replace")
            if hmac.compare_digest(got.encode(), expected):
                return continuation(details)
            handler = continuation(details)
            if handler is None:
                return grpc.unary_unary_rpc_method_handler(deny)
            if handler.request_streaming and handler.response_streaming:
                return grpc.stream_stream_rpc_method_handler(deny_stream)
            if handler.request_streaming:
                return grpc.stream_unary_rpc_method_handler(lambda it, c: deny(None, c))
            if handler.response_streaming:
                return grpc.unary_stream_rpc_method_handler(deny_stream)
            return grpc.unary_unary_rpc_method_handler(deny)

    return Interceptor()
