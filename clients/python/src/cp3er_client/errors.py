"""Exceptions for failed calls: each carries the server's gRPC status code and message."""

from __future__ import annotations

import grpc


class RemoteError(RuntimeError):
    """A call to the environment server failed.

    Attributes:
        code: the gRPC status code the server (or the channel) returned.
        message: the server's message, unchanged.
        method: the RPC that failed, e.g. ``"Step"``.
    """

    def __init__(self, code: grpc.StatusCode, message: str, method: str = "") -> None:
        self.code = code
        self.message = message
        self.method = method
        where = f"{method}: " if method else ""
        super().__init__(f"{where}{code.name}: {message}")


class NotFoundError(RemoteError, LookupError):
    """NOT_FOUND: an unknown task (the message names the closest ones) or session."""


class InvalidArgumentError(RemoteError, ValueError):
    """INVALID_ARGUMENT: an option out of range, a bad env id, or an action of the wrong
    shape or outside the action bounds (the message says which)."""


class FailedPreconditionError(RemoteError):
    """FAILED_PRECONDITION: e.g. stepping an env that has not been reset."""


class ResourceExhaustedError(RemoteError):
    """RESOURCE_EXHAUSTED: too many sessions, or a message over the size limit."""


class DeadlineExceededError(RemoteError, TimeoutError):
    """DEADLINE_EXCEEDED: the call took longer than its timeout."""


class UnavailableError(RemoteError, ConnectionError):
    """UNAVAILABLE: no server answers at the address (not started, or gone)."""


class ProtocolError(RuntimeError):
    """The server's answer breaks the contract (wrong sizes, missing timesteps)."""


_BY_CODE: dict[grpc.StatusCode, type[RemoteError]] = {
    grpc.StatusCode.NOT_FOUND: NotFoundError,
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPreconditionError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceededError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
}


def from_rpc_error(error: grpc.RpcError, method: str) -> RemoteError:
    """The exception for a failed call: the class of its status code, its code and message."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    message = error.details() if hasattr(error, "details") else str(error)
    cls = _BY_CODE.get(code, RemoteError)
    return cls(code, message or "", method)
