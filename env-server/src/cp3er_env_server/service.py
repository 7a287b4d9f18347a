"""The EnvService's methods (proto/cp3er/env/v1/env.proto): the session table, and what each
call does with it.

Handler threads validate requests (status codes as the proto lists them) and hand the work to
the session (`session.Handle`): its own worker thread in this process (session.py; a state-only
session's unary Step and Reset run on the handler thread, under the worker's lock), or its
shards in the env worker processes (pool.py). OpenSession goes through admission (admission.py,
with the resource budget of budget.py), Step and StepStream through stream.py. Nothing that
can block runs on grpcio's own threads (its callbacks): closing the sessions of a cancelled
stream is handed to a closer thread.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import secrets
import threading
import time
from typing import Any

import grpc

from .admission import (
    LIMITS,
    BuildSlots,
    caller_gone,
    frame_bytes,
    open_session,
    session_options,
    step_bound,
    wait_s,
)
from .budget import (
    Budget,
    BudgetError,
    default_budget,
    place,
    release_free_memory,
    rss_bytes,
    set_worker_rss,
)
from .grpcio_internals import call_state
from .session import Handle, SessionError, envs_rebuilt, open_response, task_info
from .stream import check_env_ids, serve_stream, submit_step
from .tasks import TaskError
from .wire import SERVICE

# The server's log (server.py's): its lines name the same logger wherever they come from.
log = logging.getLogger("cp3er_env_server")

# The versions GetServerInfo reports (distribution names).
VERSIONED = ("cp3er-env-server", "mujoco", "dm-control", "metaworld", "gymnasium", "numpy",
             "grpcio", "protobuf")


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


class Servicer:
    """Implements cp3er.env.v1.EnvService."""

    def __init__(
        self,
        args: argparse.Namespace,
        pb2,
        registry,
        render_ok: bool,
        budget=None,
        render_backend: str = "",
        gl_renderer: str = "",
        pool=None,
    ) -> None:
        # What _call maps to a status.
        self._mapped = (SessionError, TaskError, BudgetError)
        self.args = args
        self.pb2 = pb2
        self.registry = registry
        self.render_ok = render_ok
        self.render_backend = render_backend if render_ok else ""
        self.gl_renderer = gl_renderer if render_ok else ""
        # The env worker processes (--workers N > 1; pool.py), or None: sessions in-process.
        self.pool = pool
        # Sessions lost with a worker process that died: id -> why (their calls say so).
        self._lost: dict[str, str] = {}
        if pool is not None:
            set_worker_rss(pool.rss)  # the budget's RSS is the server's plus its workers'
        if budget is None:
            b, source, limit_bytes = default_budget()
            if args.memory_budget:
                b, source = args.memory_budget, "--memory-budget"
            budget = Budget(args.max_envs, b or (1 << 62), source, limit_bytes)
        self.budget = budget
        if pool is not None:
            # The workers import their simulators meanwhile (the server serves at once); once
            # they are ready, what they hold counts as resident at start.
            threading.Thread(target=self._count_workers_at_start, name="pool-ready",
                             daemon=True).start()
        self.sessions: dict = {}
        self.reserved = 0
        self.lock = threading.Lock()
        self.stats = {"opened": 0, "closed_idle": 0, "closed_cancel": 0}
        self._stop = threading.Event()
        # Set on SIGTERM/SIGINT: each StepStream answers what it has taken and ends UNAVAILABLE,
        # so a drain lasts one step, not the whole --drain-seconds a long-lived stream would hold.
        self.draining = threading.Event()
        self.builds = BuildSlots()
        # Sessions to close, handed over by grpcio callbacks (which must never block).
        self._to_close: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._closer, name="session-closer", daemon=True).start()
        self.health = None  # (HealthServicer, health_pb2), set by server._serve
        self._ready: bool | None = None
        if args.idle_timeout > 0:
            threading.Thread(target=self._reaper, name="idle-reaper", daemon=True).start()

    def _count_workers_at_start(self) -> None:
        if not self.pool.wait_ready(300):
            log.warning("env worker processes not ready after 300 s")
            return
        log.info("%d env worker processes ready", len(self.pool))
        self.budget.rebase()

    # -- helpers ---------------------------------------------------------------------------

    def _abort(self, context, code: str, message: str):
        context.abort(getattr(grpc.StatusCode, code), message)

    def _call(self, context, fn):
        """Runs fn(): SessionError, TaskError and BudgetError end the call with their status, an
        RpcError or an abort (grpcio_internals) goes on as it is, anything else is INTERNAL."""
        try:
            return fn()
        except self._mapped as e:
            self._abort(context, e.code, e.message)
        except Exception as e:
            if isinstance(e, grpc.RpcError) or call_state(context).aborted:
                raise
            log.exception("internal error")
            self._abort(context, "INTERNAL", f"internal error: {type(e).__name__}: {e}")

    def _handle(self, session_id: str):
        with self.lock:
            h = self.sessions.get(session_id)
        if h is None or h.closed:
            lost = self._lost.get(session_id)
            if lost is not None:
                raise SessionError(
                    "UNAVAILABLE", f"session_id: session {session_id!r} was lost: {lost}; "
                    "open a new session")
            raise SessionError(
                "NOT_FOUND", f"session_id: unknown or closed session {session_id!r}"
            )
        return h

    # -- RPCs ------------------------------------------------------------------------------

    def ListTasks(self, request, context):
        def run():
            names = [n for n in self.registry.names() if n.startswith(request.prefix)]
            return self.pb2.ListTasksResponse(
                tasks=[task_info(self.pb2, self.registry.spec(n)) for n in names]
            )

        return self._call(context, run)

    def OpenSession(self, request, context):
        return self._call(context, lambda: self._open(request, context))

    def _open(self, request, context=None):
        """OpenSession, the request's data going one way through the modules: checked
        (admission.session_options, the Step-size bound) -> planned by the registry (tasks.py,
        one call: the task, the Step-size check, the cost per env) -> placed and admitted by
        the budget (budget.py) -> built (admission.open_session, then pool.py or session.py),
        measuring and recording the task's cost on the way -> held in the session table and
        answered. A failure releases what the open holds here: its reservation, the task's
        measuring."""
        self._wait_for_workers(context)
        opts, kind = session_options(request, self.pb2, self.render_ok, self.args.render_quality)
        bound = step_bound(opts, self.args.max_message_bytes)
        plan = self.registry.plan(request.task, opts, frame_bytes(opts), bound, wait_s(context),
                                  self.builds.slot)
        placement = place(self.pool, plan, opts.pixels)
        sid, admitted = secrets.token_hex(12), False
        try:
            with self._session_slot():
                self.budget.admit(sid, plan)
            admitted = True
            handle = open_session(sid, plan, opts, placement, caller_gone(context), pool=self.pool,
                                  budget=self.budget, registry=self.registry, slots=self.builds,
                                  pb2=self.pb2)
        except BaseException as e:
            if admitted:
                self._unreserve(sid)
            if plan.measuring is not None:  # not measured: the next open of the task will
                plan.measuring.release()
            if isinstance(e, BudgetError) and (admitted or e.on_floor):
                log.warning("refused session of %s x%d: %s", plan.task, plan.envs, e.message)
            raise
        with self.lock:
            self.reserved -= 1
            self.sessions[sid] = handle
            self.stats["opened"] += 1
        self.update_health()
        log.info("opened session %s: %s", sid, handle.describe())
        response = open_response(self.pb2, handle, kind)
        self.registry.remember(handle.spec)  # what the build taught the registry
        return response

    def _wait_for_workers(self, context) -> None:
        """Only right after start: the budget measures a build's memory with the workers' own
        imports done."""
        if self.pool is not None and not self.pool.wait_ready(wait_s(context)):
            raise SessionError("UNAVAILABLE",
                               "env worker processes are still starting; try again")

    @contextlib.contextmanager
    def _session_slot(self):
        """Around the budget's admission of a session, under the lock: refuses it over
        --max-sessions (RESOURCE_EXHAUSTED), and counts an admitted one as reserved until it
        is registered or `_unreserve`d."""
        with self.lock:
            if len(self.sessions) + self.reserved >= self.args.max_sessions:
                raise SessionError(
                    "RESOURCE_EXHAUSTED",
                    f"session: the server already holds {self.args.max_sessions} sessions "
                    "(--max-sessions); close one first",
                )
            yield
            self.reserved += 1
        self.update_health()

    def _unreserve(self, sid: str) -> None:
        """Releases the reservation of an open that failed after its admission."""
        with self.lock:
            self.reserved -= 1
        self.budget.release(sid)
        self.update_health()

    def worker_died(self, worker, why: str) -> None:
        """A worker process died (pool.py calls this before starting it again): its sessions
        are lost; their shards on other workers are closed and their budget released."""
        with self.lock:
            lost = [(sid, h) for sid, h in self.sessions.items() if h.uses(worker)]
            for sid, h in lost:
                del self.sessions[sid]
                h.closed = True
                self._lost[sid] = why
            while len(self._lost) > 4096:  # a bounded memory of them
                self._lost.pop(next(iter(self._lost)))
        for sid, h in lost:
            h.close(wait=False)
            self.budget.release(sid)
            log.error("session %s lost: %s", sid, why)
        self.update_health()

    def close_session(self, sid: str, why: str) -> bool:
        with self.lock:
            h = self.sessions.pop(sid, None)
        if h is None:
            return False
        h.closed = True
        try:
            h.close(timeout=30)
        except Exception as e:
            log.warning("closing session %s: %s", sid, e)
        release_free_memory()
        self.budget.release(sid)
        self.update_health()
        log.info("closed session %s (%s)", sid, why)
        return True

    def _closer(self) -> None:
        """Closes the sessions that grpcio callbacks handed over (they must not block)."""
        while True:
            sid, why, counter = self._to_close.get()
            try:
                if self.close_session(sid, why) and counter:
                    with self.lock:
                        self.stats[counter] += 1
            except Exception:
                log.exception("closing session %s", sid)

    def CloseSession(self, request, context):
        def run():
            if not self.close_session(request.session_id, "CloseSession"):
                raise SessionError(
                    "NOT_FOUND", f"session_id: unknown or closed session {request.session_id!r}"
                )
            return self.pb2.CloseSessionResponse()

        return self._call(context, run)

    def Reset(self, request, context):
        def run():
            h = self._handle(request.session_id)
            ids = check_env_ids(request.env_ids, h.opts.num_envs)
            seeds = list(request.seeds)
            if seeds and len(seeds) != len(ids):
                raise SessionError(
                    "INVALID_ARGUMENT",
                    f"seeds: got {len(seeds)} seeds for {len(ids)} envs; "
                    "give none or one per env reset",
                )
            return h.reset(ids, seeds)

        return self._call(context, run)

    def _submit_step(self, request, stream_failed: threading.Event | None = None,
                     inline: bool = False) -> tuple[Handle, Any]:
        """The request's session and its submitted step (stream.submit_step)."""
        h = self._handle(request.session_id)
        return h, submit_step(h, request, stream_failed, inline)

    def Step(self, request, context):
        return self._call(context, lambda: self._submit_step(request, inline=True)[1].result())

    def StepStream(self, request_iterator, context):
        return serve_stream(request_iterator, context, submit=self._submit_step,
                            answer=self._call, draining=self.draining,
                            on_cancel=self._stream_cancelled)

    def _stream_cancelled(self, sids: list[str]) -> None:
        """The client cancelled a StepStream that stepped sessions `sids`: they are closed,
        unless --keep-sessions-on-cancel or the server is stopping. This runs on grpcio's
        callback thread: the closing (which waits for a running step) goes to the closer
        thread, or every call of the server would stall."""
        if self.args.keep_sessions_on_cancel or self._stop.is_set():
            return
        for sid in sids:
            self._to_close.put((sid, "its StepStream was cancelled by the client",
                                "closed_cancel"))

    def GetServerInfo(self, request, context):
        def run():
            pb2 = self.pb2
            b = self.budget
            versions = package_versions()
            with self.lock:
                sessions = len(self.sessions) + self.reserved
                stats = dict(self.stats)
            rss = rss_bytes()  # one reading: the workers' RSS moves between two
            return pb2.GetServerInfoResponse(
                server_version=versions.get("cp3er-env-server", ""),
                package_versions=versions,
                render_backend=self.render_backend,
                gl_renderer=self.gl_renderer,
                limits=pb2.ServerLimits(
                    max_sessions=self.args.max_sessions,
                    max_envs=b.max_envs,
                    memory_budget_bytes=b.budget_bytes,
                    memory_limit_bytes=b.limit_bytes,
                    memory_budget_source=b.source,
                    max_envs_per_session=LIMITS["num_envs"][1],
                    max_message_bytes=self.args.max_message_bytes,
                ),
                usage=pb2.ServerUsage(
                    sessions=sessions,
                    envs=b.envs,
                    memory_in_use_bytes=b.in_use(rss),
                    rss_bytes=rss,
                    sessions_opened=stats["opened"],
                    sessions_closed_idle=stats["closed_idle"],
                    sessions_closed_cancel=stats["closed_cancel"],
                    opens_refused_budget=b.refused,
                    envs_rebuilt=envs_rebuilt() + (self.pool.rebuilt() if self.pool else 0),
                    ready=self.ready(),
                ),
            )

        return self._call(context, run)

    # -- health ------------------------------------------------------------------------------

    def ready(self) -> bool:
        """Whether a new session can be taken (the readiness health service)."""
        with self.lock:
            sessions = len(self.sessions) + self.reserved
        return (
            self.render_ok
            and sessions < self.args.max_sessions
            and not self.budget.full()
        )

    def update_health(self) -> None:
        """Sets the readiness health status (SERVING or NOT_SERVING) to `ready()`."""
        if self.health is None or self._stop.is_set():
            return
        servicer, health_pb2 = self.health
        ready = self.ready()
        if ready != self._ready:
            self._ready = ready
            st = health_pb2.HealthCheckResponse
            servicer.set(SERVICE, st.SERVING if ready else st.NOT_SERVING)
            log.info("readiness: %s", "SERVING" if ready else "NOT_SERVING")

    def monitor(self, period: float = 1.0) -> None:
        """Keeps the readiness status current (memory use also moves between calls)."""
        while not self._stop.wait(period):
            try:
                self.update_health()
            except Exception:
                log.exception("health monitor")

    # -- idle sessions -----------------------------------------------------------------------

    def _reaper(self) -> None:
        period = max(0.1, min(5.0, self.args.idle_timeout / 4))
        while not self._stop.wait(period):
            now = time.monotonic()
            with self.lock:
                idle = [
                    sid
                    for sid, h in self.sessions.items()
                    if now - h.last_used > self.args.idle_timeout and h.session is not None
                ]
            for sid in idle:
                if self.close_session(sid, f"idle for over {self.args.idle_timeout} s"):
                    with self.lock:
                        self.stats["closed_idle"] += 1

    def shutdown(self) -> None:
        self._stop.set()
        with self.lock:
            ids = list(self.sessions)
        for sid in ids:
            self.close_session(sid, "server shutdown")
