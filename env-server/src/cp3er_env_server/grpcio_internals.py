"""What the server reads of grpcio beyond its public API, behind one function: `call_state`.

grpcio keeps the state of a call on its ServicerContext (`context._state`, the `_RPCState` of
grpc/_server.py). The server reads two fields of it:

* `client`: "cancelled" once the client cancelled the call, dropped the connection or died.
  grpcio sets it before it runs the call's callbacks, and the public API cannot tell a dropped
  connection that looks like a half-close from a real one; the StepStream handler reads it to
  decide whether to close the stream's sessions.
* `aborted`: set by `context.abort`. The sync server's `abort` raises a bare `Exception`, which
  only this flag tells apart from a failure of the handler's own code; the handlers let it pass
  so that the call ends with the status it was aborted with, not INTERNAL.

env-server/tests/test_grpcio_internals.py checks both on a real grpcio server, so that an
upgrade that changes them fails there.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CallState:
    """The two fields of a call's grpcio state that the server reads (see the module doc)."""

    # "open", "closed" (the client half-closed) or "cancelled"; None where the context keeps
    # no such state (a caller then falls back on what it saw itself).
    client: str | None
    aborted: bool


def call_state(context: object) -> CallState:
    """The state grpcio keeps of the call of `context` (a grpc.ServicerContext)."""
    state = getattr(context, "_state", None)
    client = getattr(state, "client", None)
    return CallState(client if isinstance(client, str) else None,
                     bool(getattr(state, "aborted", False)))
