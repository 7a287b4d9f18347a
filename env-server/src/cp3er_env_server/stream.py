"""Step and StepStream: a StepRequest checked against its session and handed to it, and the
stream that pipelines them.

`check_env_ids` and `check_actions` raise INVALID_ARGUMENT naming the first field of a request
that is wrong; `submit_step` hands a checked step to its session (`session.Handle.step`);
`serve_stream` runs one StepStream call.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent import futures
from typing import Any

import grpc
import numpy as np

from .grpcio_internals import call_state
from .session import Handle, SessionError
from .wire import Malformed

DRAINING = ("server is draining (it got SIGTERM or SIGINT): it takes no new steps on this "
            "stream; open a session on another server")


def check_env_ids(req_ids: Sequence[int], n: int) -> list[int]:
    """The env ids of a Step or Reset: all `n` when none are given, else the given ones, each
    in range and none repeated (INVALID_ARGUMENT names the first that is not)."""
    if not req_ids:
        return list(range(n))
    ids = list(req_ids)
    for i in ids:
        if i >= n:
            raise SessionError(
                "INVALID_ARGUMENT", f"env_ids: {i} out of range; allowed 0..{n - 1}"
            )
    if len(set(ids)) != len(ids):
        raise SessionError("INVALID_ARGUMENT", f"env_ids: repeated id in {ids}")
    return ids


def check_actions(h: Handle, env_ids: list[int], request) -> np.ndarray:
    """The request's actions as [len(env_ids), action_dim]: float32 for a float32 action
    spec, int64 for an int64 one (see StepRequest.actions and int_actions)."""
    if h.spec.integer_actions:
        return _check_int_actions(h, env_ids, request)
    dim = len(h.action_low)
    n = len(env_ids)
    raw = request.actions
    if len(request.int_actions):
        raise SessionError(
            "INVALID_ARGUMENT",
            f"int_actions: task {h.spec.name} has float32 actions (action spec dtype "
            "DTYPE_FLOAT32); send them in `actions`",
        )
    if len(raw) != n * dim:
        raise SessionError(
            "INVALID_ARGUMENT",
            f"actions: got {len(raw)} values, expected shape [{n}, {dim}] "
            f"(len(env_ids)={n} x action_dim={dim} = {n * dim} float32 values)",
        )
    a = np.asarray(raw, dtype=np.float32).reshape(n, dim)
    # One pass for the valid case (NaN fails both comparisons; float32 against the float64
    # bounds compares in float64); the checks below only name what is wrong.
    ok = bool(np.logical_and(a >= h.action_low, a <= h.action_high).all())
    if ok and h.finite_bounds:
        return a
    bad = ~np.isfinite(a)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise SessionError(
            "INVALID_ARGUMENT",
            f"actions: element [{r}, {c}] is {a[r, c]}; actions must be finite",
        )
    a64 = a.astype(np.float64)
    out = (a64 < h.action_low) | (a64 > h.action_high)
    if out.any():
        r, c = np.argwhere(out)[0]
        raise SessionError(
            "INVALID_ARGUMENT",
            f"actions: element [{r}, {c}] = {a[r, c]} is outside the bounds "
            f"[{h.action_low[c]}, {h.action_high[c]}]",
        )
    return a


def _check_int_actions(h: Handle, env_ids: list[int], request) -> np.ndarray:
    """Integer actions from `int_actions`, or from `actions` holding integer values."""
    dim = len(h.action_low)
    n = len(env_ids)
    if len(request.int_actions) and len(request.actions):
        raise SessionError(
            "INVALID_ARGUMENT",
            f"actions: both actions ({len(request.actions)} values) and int_actions "
            f"({len(request.int_actions)} values) are set; task {h.spec.name} has integer "
            "actions (DTYPE_INT64): send them in int_actions only",
        )
    field = "actions" if len(request.actions) else "int_actions"
    multi = bool(h.spec.action_shape_list())

    def where(c: int) -> str:
        # Discrete: a scalar ("action = 2"); MultiDiscrete: the element ("action element 1").
        return f"element {c} " if multi else ""

    raw = request.actions if field == "actions" else request.int_actions
    if len(raw) != n * dim:
        raise SessionError(
            "INVALID_ARGUMENT",
            f"{field}: got {len(raw)} values, expected shape [{n}, {dim}] "
            f"(len(env_ids)={n} x action_dim={dim} = {n * dim} int64 values)",
        )
    if field == "actions":
        f = np.asarray(raw, dtype=np.float64).reshape(n, dim)
        bad = ~np.isfinite(f) | (f != np.round(f))
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise SessionError(
                "INVALID_ARGUMENT",
                f"actions: env {env_ids[r]}: action {where(c)}= {f[r, c]} is not an integer; "
                f"task {h.spec.name} has integer actions (DTYPE_INT64) in "
                f"[{h.action_low_int[c]}, {h.action_high_int[c]}]",
            )
        # Bounds in float64 (exact for these integers), then convert in range.
        vals, out = f, (f < h.action_low) | (f > h.action_high)
    else:
        vals = np.asarray(raw, dtype=np.int64).reshape(n, dim)
        out = (vals < h.action_low_int) | (vals > h.action_high_int)
    if out.any():
        r, c = np.argwhere(out)[0]
        v = int(vals[r, c]) if field == "int_actions" else vals[r, c]
        raise SessionError(
            "INVALID_ARGUMENT",
            f"{field}: env {env_ids[r]}: action {where(c)}= {v} is outside the allowed range "
            f"[{h.action_low_int[c]}, {h.action_high_int[c]}] (integer actions of task "
            f"{h.spec.name})",
        )
    return vals.astype(np.int64)


def submit_step(h: Handle, request, failed: threading.Event | None = None,
                inline: bool = False) -> Any:
    """Checks a StepRequest against its session `h` and submits it (`Handle.step`: `failed`
    and `inline` are its); `.result()` of what it returns answers the request."""
    ids = check_env_ids(request.env_ids, h.opts.num_envs)
    return h.step(ids, check_actions(h, ids, request), failed, inline)


def serve_stream(request_iterator: Iterable, context: grpc.ServicerContext, *,
                 submit: Callable[[Any, threading.Event], tuple[Handle, Any]],
                 answer: Callable[[grpc.ServicerContext, Callable[[], Any]], Any],
                 draining: threading.Event,
                 on_cancel: Callable[[list[str]], None]) -> Iterator:
    """One StepStream call: its responses, in the order of its requests.

    A reader thread takes the requests and submits each at once (`submit(request, failed)`:
    the request's session handle and what `.result()` answers it with), so the steps queue up
    in their sessions while earlier ones run; this thread answers them in order
    (`answer(context, fn)`: fn's result, or the call ended with its error's status). `failed` is
    set by the first step that fails in its session; the steps after it end ABORTED. A request
    that fails before it reaches its session (invalid, or `draining` is set) is answered after
    the earlier ones, and ends the stream. While `draining`, the stream ends UNAVAILABLE once
    every request taken is answered. When the client cancelled the call, `on_cancel(session
    ids)` gets the sessions the stream stepped; it runs on grpcio's callback thread, so it must
    not block."""
    failed = threading.Event()
    pending: queue.Queue = queue.Queue(maxsize=16)
    used: set[str] = set()
    done = {"clean": False, "half_closed": False}
    finished = threading.Event()  # set when the call is over, however it ended

    def put(item) -> bool:
        """Queues for the response loop; gives up once the call is over (no stuck reader)."""
        while not finished.is_set():
            try:
                pending.put(item, timeout=0.5)
                return True
            except queue.Full:
                continue
        return False

    def reader():
        try:
            for req in request_iterator:
                try:
                    if draining.is_set():
                        raise SessionError("UNAVAILABLE", DRAINING)
                    if isinstance(req, Malformed):
                        raise SessionError("INVALID_ARGUMENT", req.message)
                    h, fut = submit(req, failed)
                    used.add(h.id)
                except BaseException as e:
                    # Invalid before reaching the worker: answer the earlier requests, then
                    # this error; read no further. (Only worker-side failures set `failed`,
                    # so that jobs submitted before this one still run.)
                    fut = futures.Future()
                    fut.set_exception(e)
                    put(fut)
                    return
                if not put(fut):
                    return
            # The requests ended: a half-close if the call is still up, else a cancel.
            done["half_closed"] = context.is_active()
        except Exception:
            pass  # the client went away; on_done below handles it
        finally:
            put(None)

    def on_done():
        finished.set()
        # Whether the client cancelled the call (or dropped it), as grpcio recorded it; where
        # grpcio keeps no record, a call that did not end cleanly (with an error status, a
        # drain, or the end of its requests while it was up) counts as cancelled.
        client = call_state(context).client
        cancelled = client == "cancelled" if client is not None else not done["clean"]
        if cancelled:
            on_cancel(list(used))

    context.add_callback(on_done)
    threading.Thread(target=reader, name="stream-reader", daemon=True).start()
    while True:
        try:
            fut = pending.get(timeout=0.1 if draining.is_set() else 0.5)
        except queue.Empty:
            if finished.is_set():  # the call is over (cancelled): free this thread
                return
            if draining.is_set():  # every request taken is answered: end the stream
                done["clean"] = True
                context.abort(grpc.StatusCode.UNAVAILABLE, DRAINING)
            continue
        if fut is None:
            done["clean"] = done["half_closed"]
            return
        try:
            resp = answer(context, fut.result)
        except BaseException:
            done["clean"] = True  # ended by an error status, not by a disconnect
            raise
        yield resp
