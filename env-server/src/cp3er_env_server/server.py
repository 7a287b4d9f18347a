"""The gRPC server: `cp3er-env-server --help`.

Contract: proto/cp3er/env/v1/env.proto. Handler threads validate requests (status codes as the
proto lists them) and hand the work to the session's own worker thread (see session.py; a
state-only session's unary Step and Reset run on the handler thread, under the worker's lock).
Admission against the resource budget: budget.py. Nothing that can block runs on grpcio's own
threads (its callbacks): closing the sessions of a cancelled stream is handed to a closer thread.

`cp3er-env-server probe ...` is a health probe client (for Docker HEALTHCHECK and Kubernetes exec
probes): see `cp3er-env-server probe --help`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hmac
import ipaddress
import logging
import os
import queue
import secrets
import signal
import sys
import threading
import time
from concurrent import futures
from pathlib import Path

import numpy as np

from .budget import BudgetError, place
from .grpcio_internals import call_state

log = logging.getLogger("cp3er_env_server")

SERVICE = "cp3er.env.v1.EnvService"
# The shortest interval between a client's keepalive pings that the server accepts (env.proto,
# "Keepalive").
MIN_PING_INTERVAL_MS = 5000
DRAINING = ("server is draining (it got SIGTERM or SIGINT): it takes no new steps on this "
            "stream; open a session on another server")
LIMITS = {
    "num_envs": (1, 256),
    "frame_stack": (1, 16),
    "action_repeat": (1, 16),
    "image_size": (16, 512),
}
DEFAULTS = {"num_envs": 1, "frame_stack": 3, "action_repeat": 2, "image_size": 84}
# Bytes of protobuf framing per Timestep beyond its payloads (generous upper bound).
_TIMESTEP_OVERHEAD = 512
# The versions GetServerInfo reports (distribution names).
VERSIONED = ("cp3er-env-server", "mujoco", "dm-control", "metaworld", "gymnasium", "numpy",
             "grpcio", "protobuf")
HEALTH_PREFIX = "/grpc.health.v1.Health/"


def package_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in VERSIONED:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def parse_bytes(text: str) -> int:
    """`--memory-budget`: bytes, or with a suffix K, M, G, T (powers of 1024), e.g. 8G."""
    s = text.strip().upper().removesuffix("IB").removesuffix("B")
    mult = 1
    for i, suffix in enumerate("KMGT", start=1):
        if s.endswith(suffix):
            s, mult = s[:-1], 1024**i
            break
    try:
        v = float(s) * mult
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a byte count (e.g. 8000000000, 8G or 512M)"
        ) from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a byte count is >= 0")
    return int(v)


def _is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _wait_s(context) -> float:
    """How long an open may wait (for the worker processes, for another open's measurement):
    the caller's deadline, at most 300 s."""
    remaining = context.time_remaining() if context is not None else None
    return 300.0 if remaining is None else max(0.0, min(300.0, remaining))


def _gave_up(context):
    """Whether the caller is gone (deadline or cancel), as a function."""
    return lambda: context is not None and not context.is_active()


def _frame_bytes(opts) -> int:
    """Bytes per env beyond what the measured cost covers: the stack, the observation and the
    response copies of every env's frames, and its share of the offscreen buffers."""
    size = opts.image_size
    return size * size * (9 * opts.frame_stack + 16) if opts.pixels else 0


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
        import grpc

        from .admission import BuildSlots
        from .budget import Budget, BudgetError, default_budget
        from .session import SessionError
        from .tasks import TaskError

        self._grpc = grpc
        self._SessionError = SessionError
        # What _call maps to a status (looked up once, not on every call).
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
            from .budget import set_worker_rss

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
        self.health = None  # (HealthServicer, health_pb2), set by main()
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
        context.abort(getattr(self._grpc.StatusCode, code), message)

    def _call(self, context, fn):
        """Runs fn(); maps SessionError/TaskError to their status, anything else to INTERNAL."""
        try:
            return fn()
        except self._mapped as e:
            self._abort(context, e.code, e.message)
        except Exception as e:
            if isinstance(e, self._grpc.RpcError) or call_state(context).aborted:
                raise
            log.exception("internal error")
            self._abort(context, "INTERNAL", f"internal error: {type(e).__name__}: {e}")

    def _handle(self, session_id: str):
        with self.lock:
            h = self.sessions.get(session_id)
        if h is None or h.closed:
            lost = self._lost.get(session_id)
            if lost is not None:
                raise self._SessionError(
                    "UNAVAILABLE", f"session_id: session {session_id!r} was lost: {lost}; "
                    "open a new session")
            raise self._SessionError(
                "NOT_FOUND", f"session_id: unknown or closed session {session_id!r}"
            )
        return h

    def _env_ids(self, req_ids, n: int) -> list[int]:
        if not req_ids:
            return list(range(n))
        ids = list(req_ids)
        for i in ids:
            if i >= n:
                raise self._SessionError(
                    "INVALID_ARGUMENT", f"env_ids: {i} out of range; allowed 0..{n - 1}"
                )
        if len(set(ids)) != len(ids):
            raise self._SessionError("INVALID_ARGUMENT", f"env_ids: repeated id in {ids}")
        return ids

    def _check_actions(self, h, env_ids: list[int], request) -> np.ndarray:
        """The request's actions as [len(env_ids), action_dim]: float32 for a float32 action
        spec, int64 for an int64 one (see StepRequest.actions and int_actions)."""
        if h.spec.integer_actions:
            return self._check_int_actions(h, env_ids, request)
        session_error = self._SessionError
        dim = len(h.action_low)
        n = len(env_ids)
        raw = request.actions
        if len(request.int_actions):
            raise session_error(
                "INVALID_ARGUMENT",
                f"int_actions: task {h.spec.name} has float32 actions (action spec dtype "
                "DTYPE_FLOAT32); send them in `actions`",
            )
        if len(raw) != n * dim:
            raise session_error(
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
            raise session_error(
                "INVALID_ARGUMENT",
                f"actions: element [{r}, {c}] is {a[r, c]}; actions must be finite",
            )
        a64 = a.astype(np.float64)
        out = (a64 < h.action_low) | (a64 > h.action_high)
        if out.any():
            r, c = np.argwhere(out)[0]
            raise session_error(
                "INVALID_ARGUMENT",
                f"actions: element [{r}, {c}] = {a[r, c]} is outside the bounds "
                f"[{h.action_low[c]}, {h.action_high[c]}]",
            )
        return a

    def _check_int_actions(self, h, env_ids: list[int], request) -> np.ndarray:
        """Integer actions from `int_actions`, or from `actions` holding integer values."""
        session_error = self._SessionError
        dim = len(h.action_low)
        n = len(env_ids)
        if len(request.int_actions) and len(request.actions):
            raise session_error(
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
            raise session_error(
                "INVALID_ARGUMENT",
                f"{field}: got {len(raw)} values, expected shape [{n}, {dim}] "
                f"(len(env_ids)={n} x action_dim={dim} = {n * dim} int64 values)",
            )
        if field == "actions":
            f = np.asarray(raw, dtype=np.float64).reshape(n, dim)
            bad = ~np.isfinite(f) | (f != np.round(f))
            if bad.any():
                r, c = np.argwhere(bad)[0]
                raise session_error(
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
            raise session_error(
                "INVALID_ARGUMENT",
                f"{field}: env {env_ids[r]}: action {where(c)}= {v} is outside the allowed range "
                f"[{h.action_low_int[c]}, {h.action_high_int[c]}] (integer actions of task "
                f"{h.spec.name})",
            )
        return vals.astype(np.int64)

    # -- RPCs ------------------------------------------------------------------------------

    def ListTasks(self, request, context):
        from .session import task_info

        def run():
            names = [n for n in self.registry.names() if n.startswith(request.prefix)]
            return self.pb2.ListTasksResponse(
                tasks=[task_info(self.pb2, self.registry.spec(n)) for n in names]
            )

        return self._call(context, run)

    def OpenSession(self, request, context):
        return self._call(context, lambda: self._open(request, context))

    def _open(self, request, context=None):
        """OpenSession, the request's data going one way through the modules: checked here
        (_options, the Step-size bound) -> planned by the registry (tasks.py, one call: the
        task, the Step-size check, the cost per env) -> placed and admitted by the budget
        (budget.py) -> built (pool.open_session, then session.py), measuring and recording
        the task's cost on the way -> held in the session table and answered. A failure
        releases what the open holds here: its reservation, the task's measuring."""
        from .admission import open_session
        from .session import open_response

        self._wait_for_workers(context)
        opts, kind = self._options(request)
        frame_bytes, bound = _frame_bytes(opts), self._step_bound(opts)
        plan = self.registry.plan(request.task, opts, frame_bytes, bound, _wait_s(context),
                                  self.builds.slot)
        placement = place(self.pool, plan, opts.pixels)
        sid, admitted = secrets.token_hex(12), False
        try:
            with self._session_slot():
                self.budget.admit(sid, plan)
            admitted = True
            handle = open_session(sid, plan, opts, placement, _gave_up(context), pool=self.pool,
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
        self._update_health()
        log.info("opened session %s: %s", sid, handle.describe())
        response = open_response(self.pb2, handle, kind)
        self.registry.remember(handle.spec)  # what the build taught the registry
        return response

    def _wait_for_workers(self, context) -> None:
        """Only right after start: the budget measures a build's memory with the workers' own
        imports done."""
        if self.pool is not None and not self.pool.wait_ready(_wait_s(context)):
            raise self._SessionError("UNAVAILABLE", "env worker processes are still starting; "
                                     "try again")

    def _options(self, request):
        """(session Options, observation kind) of a valid request, or raises the error naming
        the first field that is not (the task is the registry's: `Registry.plan`)."""
        from .session import Options

        session_error, pb2 = self._SessionError, self.pb2
        vals = {}
        for f, (lo, hi) in LIMITS.items():
            v = getattr(request, f) or DEFAULTS[f]
            if not lo <= v <= hi:
                raise session_error(
                    "INVALID_ARGUMENT",
                    f"{f}: {v} is out of range; allowed {lo}..{hi} (0 means {DEFAULTS[f]})",
                )
            vals[f] = v
        kind = request.observations or pb2.OBSERVATION_KIND_PIXELS
        if kind not in (pb2.OBSERVATION_KIND_PIXELS, pb2.OBSERVATION_KIND_STATE,
                        pb2.OBSERVATION_KIND_PIXELS_AND_STATE):
            raise session_error(
                "INVALID_ARGUMENT",
                f"observations: unknown value {kind}; allowed PIXELS (1), STATE (2), "
                "PIXELS_AND_STATE (3)",
            )
        pixels = kind != pb2.OBSERVATION_KIND_STATE
        if pixels and not self.render_ok:
            raise session_error(
                "FAILED_PRECONDITION",
                "observations: this server has no working render backend (egl, osmesa); "
                "open the session with observations=STATE",
            )
        fast = self._fast_render(request) and pixels  # (an unknown quality: refused even so)
        seed = request.seed if request.HasField("seed") else secrets.randbits(63)
        opts = Options(
            num_envs=vals["num_envs"], seed=seed, frame_stack=vals["frame_stack"],
            action_repeat=vals["action_repeat"], image_size=vals["image_size"],
            camera=request.camera, pixels=pixels, state=kind != pb2.OBSERVATION_KIND_PIXELS,
            newest_frame_only=pixels and request.newest_frame_only,
            packed=request.packed_timesteps, fast_render=fast,
        )
        return opts, kind

    def _fast_render(self, request) -> bool:
        """Whether the session draws FAST frames (its render_quality, or the server's)."""
        pb2 = self.pb2
        quality = request.render_quality or (
            pb2.RENDER_QUALITY_FAST if self.args.render_quality == "fast"
            else pb2.RENDER_QUALITY_SUITE)
        if quality not in (pb2.RENDER_QUALITY_SUITE, pb2.RENDER_QUALITY_FAST):
            raise self._SessionError(
                "INVALID_ARGUMENT",
                f"render_quality: unknown value {request.render_quality}; allowed UNSPECIFIED "
                "(0, the server's default), SUITE (1), FAST (2)",
            )
        return quality == pb2.RENDER_QUALITY_FAST

    def _step_bound(self, opts):
        """The largest possible Step response of the session (every env ends an episode: two
        observations) against --max-message-bytes; the registry checks it with the task's state
        size (`tasks.StepBound`)."""
        from .tasks import StepBound

        size, n = opts.image_size, opts.num_envs
        pix_bytes = 3 * opts.frame_stack * size * size if opts.pixels else 0
        per_state = 2 * 5 * n if opts.state else 0  # 5 bytes per float of two observations
        return StepBound(n, n * (2 * pix_bytes + _TIMESTEP_OVERHEAD), per_state,
                         self.args.max_message_bytes)

    @contextlib.contextmanager
    def _session_slot(self):
        """Around the budget's admission of a session, under the lock: refuses it over
        --max-sessions (RESOURCE_EXHAUSTED), and counts an admitted one as reserved until it
        is registered or `_unreserve`d."""
        with self.lock:
            if len(self.sessions) + self.reserved >= self.args.max_sessions:
                raise self._SessionError(
                    "RESOURCE_EXHAUSTED",
                    f"session: the server already holds {self.args.max_sessions} sessions "
                    "(--max-sessions); close one first",
                )
            yield
            self.reserved += 1
        self._update_health()

    def _unreserve(self, sid: str) -> None:
        """Releases the reservation of an open that failed after its admission."""
        with self.lock:
            self.reserved -= 1
        self.budget.release(sid)
        self._update_health()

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
        self._update_health()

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
        from .budget import release_free_memory

        release_free_memory()
        self.budget.release(sid)
        self._update_health()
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
                raise self._SessionError(
                    "NOT_FOUND", f"session_id: unknown or closed session {request.session_id!r}"
                )
            return self.pb2.CloseSessionResponse()

        return self._call(context, run)

    def Reset(self, request, context):
        def run():
            h = self._handle(request.session_id)
            ids = self._env_ids(request.env_ids, h.opts.num_envs)
            seeds = list(request.seeds)
            if seeds and len(seeds) != len(ids):
                raise self._SessionError(
                    "INVALID_ARGUMENT",
                    f"seeds: got {len(seeds)} seeds for {len(ids)} envs; "
                    "give none or one per env reset",
                )
            return h.reset(ids, seeds)

        return self._call(context, run)

    def _submit_step(self, request, stream_failed: threading.Event | None = None,
                     inline: bool = False):
        h = self._handle(request.session_id)
        ids = self._env_ids(request.env_ids, h.opts.num_envs)
        actions = self._check_actions(h, ids, request)
        return h, h.step(ids, actions, stream_failed, inline)

    def Step(self, request, context):
        return self._call(context, lambda: self._submit_step(request, inline=True)[1].result())

    def StepStream(self, request_iterator, context):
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
                        if self.draining.is_set():
                            raise self._SessionError("UNAVAILABLE", DRAINING)
                        if isinstance(req, _Malformed):
                            raise self._SessionError("INVALID_ARGUMENT", req.message)
                        h, fut = self._submit_step(req, failed)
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
            # A cancel, as grpcio recorded it (grpcio_internals); without that record, a call
            # that did not end cleanly (an error status, the end of its requests) was cancelled.
            client = call_state(context).client
            cancelled = client == "cancelled" if client is not None else not done["clean"]
            if not cancelled or self.args.keep_sessions_on_cancel or self._stop.is_set():
                return
            # This runs on grpcio's polling thread: hand the closing (which waits for a
            # running step) to the closer thread, or every call of the server would stall.
            for sid in list(used):
                self._to_close.put(
                    (sid, "its StepStream was cancelled by the client", "closed_cancel"))

        context.add_callback(on_done)
        threading.Thread(target=reader, name="stream-reader", daemon=True).start()
        while True:
            try:
                fut = pending.get(timeout=0.1 if self.draining.is_set() else 0.5)
            except queue.Empty:
                if finished.is_set():  # the call is over (cancelled): free this thread
                    return
                if self.draining.is_set():  # every request taken is answered: end the stream
                    done["clean"] = True
                    self._abort(context, "UNAVAILABLE", DRAINING)
                continue
            if fut is None:
                done["clean"] = done["half_closed"]
                return
            try:
                resp = self._call(context, fut.result)
            except BaseException:
                done["clean"] = True  # ended by an error status, not by a disconnect
                raise
            yield resp

    def GetServerInfo(self, request, context):
        def run():
            from .budget import rss_bytes
            from .session import envs_rebuilt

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

    def _update_health(self) -> None:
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
                self._update_health()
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


class _Malformed:
    """What the request deserializer returns for bytes that are not the request message."""

    def __init__(self, kind: str, error: Exception) -> None:
        self.message = f"request: not a valid {kind} ({type(error).__name__}: {error})"


def _parser(cls):
    def parse(data: bytes):
        try:
            return cls.FromString(data)
        except Exception as e:
            return _Malformed(cls.DESCRIPTOR.full_name, e)

    return parse


def _serialize(message) -> bytes:
    """A response message's bytes; bytes pass through as they are (the merged, already
    serialized replies of a session's env worker processes, pool.py)."""
    return message if type(message) is bytes else message.SerializeToString()


def _service_handler(servicer: Servicer, pb2):
    """The EnvService handlers with our own request parsing, so that bytes that do not decode
    get INVALID_ARGUMENT (the generated code's parsing failure would be INTERNAL)."""
    import grpc

    def unary(fn):
        def call(request, context):
            if isinstance(request, _Malformed):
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
            request_deserializer=_parser(req),
            response_serializer=_serialize if name in ("Step", "Reset") else resp.SerializeToString,
        )
        for name, (req, resp) in methods.items()
    }
    handlers["StepStream"] = grpc.stream_stream_rpc_method_handler(
        servicer.StepStream,  # checks for _Malformed requests itself
        request_deserializer=_parser(pb2.StepRequest),
        response_serializer=_serialize,
    )
    return grpc.method_handlers_generic_handler(SERVICE, handlers)


def _auth_interceptor(token: str):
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cp3er-env-server",
        description="gRPC environment server (cp3er.env.v1.EnvService): DeepMind Control, "
        "Meta-World v3 and Gymnasium tasks with frame stacking and action repeat.",
    )
    p.add_argument("--listen", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, loopback only). Any other "
                   "address needs --tls-cert/--tls-key with --token, or --insecure")
    p.add_argument("--port", type=int, default=50051, help="TCP port; 0 picks a free one")
    p.add_argument("--port-file", type=Path,
                   help="write the bound port (one line) to this file once serving")
    p.add_argument("--max-sessions", type=int, default=64,
                   help="sessions held at once; more get RESOURCE_EXHAUSTED")
    p.add_argument("--max-envs", type=int, default=1024,
                   help="envs held at once across all sessions (default 1024); an OpenSession "
                   "that would exceed it gets RESOURCE_EXHAUSTED")
    p.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="BYTES",
                   help="resident memory the server may hold, in bytes or with a K/M/G suffix "
                   "(default: 0.75 x the memory the process may use: the smallest of physical "
                   "memory, the cgroup limit and RLIMIT_AS). OpenSession is admitted against "
                   "each task's measured memory per env (before it is measured: against a "
                   "lower bound, the MuJoCo model and data of one bare env of the task); what "
                   "would not fit gets RESOURCE_EXHAUSTED")
    p.add_argument("--render-backend", choices=("auto", "egl", "osmesa"), default="auto",
                   help="MuJoCo GL backend; auto tries egl then osmesa and logs the choice")
    p.add_argument("--render-quality", choices=("suite", "fast"), default="suite",
                   help="how sessions that do not choose (render_quality UNSPECIFIED) draw their "
                        "frames: suite (the model's shadows and multisampling, as the suite "
                        "renders) or fast (neither: 8-18x cheaper on a software renderer)")
    p.add_argument("--idle-timeout", type=float, default=600.0,
                   help="seconds without a call after which a session is closed (0: never)")
    p.add_argument("--max-message-bytes", type=int, default=64 << 20,
                   help="largest request or response message (default 64 MiB)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--gym-ids", default="HalfCheetah-v5,Hopper-v5,Walker2d-v5",
        help="comma-separated Gymnasium ids ListTasks advertises (any registered id opens)")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate chain for TLS")
    p.add_argument("--tls-key", type=Path, help="PEM private key for TLS")
    p.add_argument("--token-file", type=Path,
                   help="file holding the shared token (or set CP3ER_ENV_TOKEN); checked on "
                   "every call as metadata 'authorization: Bearer <token>'")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback address without TLS and token (logs a warning)")
    p.add_argument("--drain-seconds", type=float, default=10.0,
                   help="on SIGTERM/SIGINT, how long in-flight calls may finish")
    p.add_argument("--workers", type=int, default=0,
                   help="env worker processes that step the sessions' envs (default 0: one per "
                   "core the process may use: its CPU affinity, capped by a cgroup CPU "
                   "quota). A session's envs are split over min(num_envs, N) of them; 1 steps "
                   "every env in the server process itself, one thread per session")
    p.add_argument("--handler-threads", type=int, default=0,
                   help="gRPC handler threads (0: 2 x max-sessions + 8)")
    p.add_argument("--keep-sessions-on-cancel", action="store_true",
                   help="do not close the sessions of a StepStream the client cancels")
    p.add_argument("--tasks-module", action="append", default=[], metavar="MODULE",
                   help="serve the tasks of MODULE too (repeatable): a dotted module name "
                   "(installed or on PYTHONPATH) or the path of a .py file, defining "
                   "register_tasks(registry), which calls registry.add_task(name, make_env) "
                   "for each task: make_env(render_size, camera) returns an EnvAdapter "
                   "(cp3er_env_server.adapter). The env worker processes load it too. See the "
                   "package README, 'Your own tasks'")
    return p


def main(argv: list[str] | None = None) -> int:
    """`cp3er-env-server`: parse the flags, build the server, serve until SIGTERM or SIGINT
    (then drain). `cp3er-env-server probe ...` is the health probe (probe.py)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "probe":
        from .probe import main as probe_main

        return probe_main(argv[1:])
    args = build_parser().parse_args(argv)
    auth = _check_flags(args)
    if auth is None:
        return 2
    built = _build_servicer(args)
    if built is None:
        return 2
    servicer, pb2 = built
    server = _grpc_server(args, servicer, pb2, auth)
    if server is None:
        return 2
    return _serve(args, servicer, auth, *server)


@dataclasses.dataclass
class _Auth:
    """How callers are checked: the shared token ("" for none) and whether TLS is on."""

    token: str
    tls: bool


def _check_flags(args: argparse.Namespace) -> _Auth | None:
    """Checks the flags that go together, sets up logging and resolves --workers 0; returns
    the server's auth, or None (logged) when the flags cannot run."""
    if args.max_envs < 1:
        log.error("--max-envs must be >= 1")
        return None
    if args.workers < 0 or args.handler_threads < 0:
        log.error("--workers and --handler-threads must be >= 0 (0: the default)")
        return None
    from .pool import usable_cpus

    args.cores = usable_cpus()
    if args.workers > 256:
        log.error("--workers %d: at most 256 env worker processes (this process may use %d "
                  "cores); the gRPC handler threads are --handler-threads", args.workers,
                  args.cores)
        return None
    args.workers = args.workers or args.cores
    logging.basicConfig(
        level=args.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    token = os.environ.get("CP3ER_ENV_TOKEN", "")
    if args.token_file:
        token = args.token_file.read_text().strip()
    tls = args.tls_cert is not None or args.tls_key is not None
    if tls and (args.tls_cert is None or args.tls_key is None):
        log.error("--tls-cert and --tls-key go together")
        return None
    if tls and not token:
        log.error("TLS needs a shared token: --token-file or CP3ER_ENV_TOKEN")
        return None
    if not _is_loopback(args.listen):
        if not (tls and token) and not args.insecure:
            log.error(
                "refusing to listen on non-loopback address %s without TLS and a token; give "
                "--tls-cert, --tls-key and --token-file, or --insecure", args.listen)
            return None
        if not (tls and token):
            log.warning(
                "INSECURE: listening on %s with no TLS and no token; anyone who reaches this "
                "port can drive the server", args.listen)
    if token and not tls:
        log.warning("a token without TLS travels in clear text; give --tls-cert/--tls-key")
    return _Auth(token, tls)


def _build_servicer(args: argparse.Namespace):
    """The render backend, the env worker processes (started first, so that they import
    meanwhile), the task registry with the tasks modules, and the Servicer; returns
    (servicer, pb2), or None (logged) when a tasks module cannot be loaded."""
    from . import taskmodules
    from .proto import load
    from .render import configure_backend, last_gl_renderer

    backend, how = configure_backend(args.render_backend)
    if backend is None:
        log.warning("render backend: %s", how)
    else:
        log.info("render backend: %s", how)
    # gRPC's modules (_grpc_server's) are imported before the env worker processes start, so
    # that this process is done with them while the workers import their simulators.
    import grpc  # noqa: F401
    from grpc_health.v1 import health  # noqa: F401
    from grpc_reflection.v1alpha import reflection  # noqa: F401

    from .tasks import Registry

    args.tasks_module = [taskmodules.resolve(m) for m in args.tasks_module]
    pb2, _ = load()
    pool = None
    box: list[Servicer] = []
    if args.workers > 1:
        from .pool import Pool

        def on_death(worker, why: str) -> None:
            if box:
                box[0].worker_died(worker, why)

        pool = Pool(args.workers, args.gym_ids, args.tasks_module, args.log_level, on_death)
    registry = Registry(tuple(x for x in args.gym_ids.split(",") if x))
    try:
        taskmodules.load(registry, args.tasks_module)
    except taskmodules.TasksModuleError as e:
        log.error("%s", e)
        if pool is not None:
            pool.stop()
        return None
    servicer = Servicer(args, pb2, registry, backend is not None,
                        render_backend=backend or "", gl_renderer=last_gl_renderer(), pool=pool)
    box.append(servicer)
    if pool is not None:
        log.info("env worker processes: %d (pids %s)", len(pool),
                 ", ".join(str(p) for p in pool.pids()))
        if len(pool) > args.cores:
            log.warning("--workers %d is more than the %d cores this process may use",
                        len(pool), args.cores)
    else:
        log.info("env worker processes: none (--workers 1): envs step in this process")
    b = servicer.budget
    log.info("budget: %d envs (--max-envs), memory %d bytes (%s; resident at start %d)",
             b.max_envs, b.budget_bytes, b.source, b.base_rss)
    return servicer, pb2


def _grpc_server(args: argparse.Namespace, servicer: Servicer, pb2, auth: _Auth):
    """The gRPC server with the service, health and reflection, bound to --listen:--port;
    returns (server, health servicer, health_pb2, shown host, port), or None (logged) when it
    cannot listen."""
    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection

    workers = args.handler_threads or 2 * args.max_sessions + 8
    interceptors = [_auth_interceptor(auth.token)] if auth.token else []
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grpc"),
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", args.max_message_bytes),
            ("grpc.max_send_message_length", args.max_message_bytes),
            ("grpc.so_reuseport", 0),
            # Clients keep idle connections alive with pings (the agent every 20 s, while its
            # stream waits out an evaluation): accept one every 5 s, calls in flight or not.
            # gRPC's default (5 minutes, then GOAWAY too_many_pings) dropped the agent's
            # training stream during every evaluation longer than a minute.
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", MIN_PING_INTERVAL_MS),
        ],
        maximum_concurrent_rpcs=workers,
    )
    server.add_generic_rpc_handlers((_service_handler(servicer, pb2),))
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME),
        server,
    )
    host = args.listen
    addr = f"[{host}]:{args.port}" if ":" in host and not host.startswith("[") else \
        f"{host}:{args.port}"
    try:
        if auth.tls:
            creds = grpc.ssl_server_credentials(
                [(args.tls_key.read_bytes(), args.tls_cert.read_bytes())]
            )
            port = server.add_secure_port(addr, creds)
        else:
            port = server.add_insecure_port(addr)
    except RuntimeError as e:
        log.error("cannot listen on %s: %s", addr, e)
        return None
    if port == 0:
        log.error("cannot listen on %s", addr)
        return None
    return server, health_servicer, health_pb2, addr.rsplit(":", 1)[0], port


def _serve(args: argparse.Namespace, servicer: Servicer, auth: _Auth, server, health_servicer,
           health_pb2, shown: str, port: int) -> int:
    """Serves, announces the port (stdout, --port-file), and on SIGTERM/SIGINT drains for
    --drain-seconds and stops; returns 0."""
    server.start()
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    servicer.health = (health_servicer, health_pb2)
    servicer._update_health()
    threading.Thread(target=servicer.monitor, name="health-monitor", daemon=True).start()
    print(f"listening on {shown}:{port}", flush=True)
    log.info(
        "listening on %s:%d (%s; max sessions %d, idle timeout %s s, max message %d bytes)",
        shown, port, "TLS + token" if auth.tls else ("token" if auth.token else "no auth"),
        args.max_sessions, args.idle_timeout, args.max_message_bytes)
    if args.port_file:
        tmp = args.port_file.with_name(args.port_file.name + ".tmp")
        tmp.write_text(f"{port}\n")
        os.replace(tmp, args.port_file)

    stop = threading.Event()

    def on_signal(signum, frame):
        log.info("got %s: draining", signal.Signals(signum).name)
        servicer.draining.set()
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop.wait(1.0):
        pass
    health_servicer.enter_graceful_shutdown()
    server.stop(args.drain_seconds).wait()
    servicer.shutdown()
    if servicer.pool is not None:
        servicer.pool.stop()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
