"""OpenSession's admission: the request checked, its session planned, placed, admitted, built
and measured.

The service (service.py, `Servicer._open`) runs the steps in order, and the request's data goes
one way through them: `session_options` and `step_bound` check the request here;
`tasks.Registry.plan` plans it (the task, the Step-size check, the cost per env); `budget.place`
and `Budget.admit` place and admit the plan; `open_session` builds the admitted session (its
shards on the env worker processes, pool.py, or one Session on a thread of its own,
session.py), with `BuildWatch` after each env measuring the task's memory per env and
abandoning the build when the caller gave up or the next env would not fit. `BuildSlots`
counts the builds running at once, so that a build that ran beside another is not taken as the
measure of its task.
"""

from __future__ import annotations

import contextlib
import secrets
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from .budget import (
    COST_MARGIN,
    FLOOR_ENV_BYTES,
    Budget,
    Placement,
    Plan,
    release_free_memory,
    rss_bytes,
)
from .pool import build_shards
from .session import (
    Handle,
    Options,
    RemoteHandle,
    SessionError,
    keep_unless_gone,
    open_local,
)
from .tasks import StepBound

if TYPE_CHECKING:
    from .pool import Pool
    from .tasks import Registry

LIMITS = {
    "num_envs": (1, 256),
    "frame_stack": (1, 16),
    "action_repeat": (1, 16),
    "image_size": (16, 512),
}
DEFAULTS = {"num_envs": 1, "frame_stack": 3, "action_repeat": 2, "image_size": 84}
# Bytes of protobuf framing per Timestep beyond its payloads (generous upper bound).
TIMESTEP_OVERHEAD = 512


def wait_s(context) -> float:
    """How long an open may wait (for the worker processes, for another open's measurement):
    the caller's deadline, at most 300 s."""
    remaining = context.time_remaining() if context is not None else None
    return 300.0 if remaining is None else max(0.0, min(300.0, remaining))


def caller_gone(context) -> Callable[[], bool]:
    """Whether the caller of `context` is gone (deadline or cancel), as a function."""
    return lambda: context is not None and not context.is_active()


def session_options(request, pb2, render_ok: bool, server_quality: str) -> tuple[Options, int]:
    """(session Options, observation kind) of a valid OpenSessionRequest, or raises the error
    naming the first field that is not (the task is the registry's: `Registry.plan`).
    `render_ok`: the server has a working render backend; `server_quality`: its
    --render-quality, for a request that leaves render_quality UNSPECIFIED."""
    vals = {}
    for f, (lo, hi) in LIMITS.items():
        v = getattr(request, f) or DEFAULTS[f]
        if not lo <= v <= hi:
            raise SessionError(
                "INVALID_ARGUMENT",
                f"{f}: {v} is out of range; allowed {lo}..{hi} (0 means {DEFAULTS[f]})",
            )
        vals[f] = v
    kind = request.observations or pb2.OBSERVATION_KIND_PIXELS
    if kind not in (pb2.OBSERVATION_KIND_PIXELS, pb2.OBSERVATION_KIND_STATE,
                    pb2.OBSERVATION_KIND_PIXELS_AND_STATE):
        raise SessionError(
            "INVALID_ARGUMENT",
            f"observations: unknown value {kind}; allowed PIXELS (1), STATE (2), "
            "PIXELS_AND_STATE (3)",
        )
    pixels = kind != pb2.OBSERVATION_KIND_STATE
    if pixels and not render_ok:
        raise SessionError(
            "FAILED_PRECONDITION",
            "observations: this server has no working render backend (egl, osmesa); "
            "open the session with observations=STATE",
        )
    # Checked without pixels too: an unknown render_quality is refused either way.
    fast = _fast_render(request, pb2, server_quality) and pixels
    seed = request.seed if request.HasField("seed") else secrets.randbits(63)
    opts = Options(
        num_envs=vals["num_envs"], seed=seed, frame_stack=vals["frame_stack"],
        action_repeat=vals["action_repeat"], image_size=vals["image_size"],
        camera=request.camera, pixels=pixels, state=kind != pb2.OBSERVATION_KIND_PIXELS,
        newest_frame_only=pixels and request.newest_frame_only,
        packed=request.packed_timesteps, fast_render=fast,
    )
    return opts, kind


def _fast_render(request, pb2, server_quality: str) -> bool:
    """Whether the session draws FAST frames (its render_quality, or the server's)."""
    quality = request.render_quality or (
        pb2.RENDER_QUALITY_FAST if server_quality == "fast" else pb2.RENDER_QUALITY_SUITE)
    if quality not in (pb2.RENDER_QUALITY_SUITE, pb2.RENDER_QUALITY_FAST):
        raise SessionError(
            "INVALID_ARGUMENT",
            f"render_quality: unknown value {request.render_quality}; allowed UNSPECIFIED "
            "(0, the server's default), SUITE (1), FAST (2)",
        )
    return quality == pb2.RENDER_QUALITY_FAST


def step_bound(opts: Options, max_message_bytes: int) -> StepBound:
    """The largest possible Step response of the session (every env ends an episode: two
    observations) against --max-message-bytes; the registry checks it with the task's state
    size (`tasks.StepBound`)."""
    size, n = opts.image_size, opts.num_envs
    pix_bytes = 3 * opts.frame_stack * size * size if opts.pixels else 0
    per_state = 2 * 5 * n if opts.state else 0  # 5 bytes per float of two observations
    return StepBound(n, n * (2 * pix_bytes + TIMESTEP_OVERHEAD), per_state,
                     max_message_bytes)


def frame_bytes(opts: Options) -> int:
    """Bytes per env beyond what the measured cost covers: the stack, the observation and the
    response copies of every env's frames, and its share of the offscreen buffers."""
    size = opts.image_size
    return size * size * (9 * opts.frame_stack + 16) if opts.pixels else 0


class BuildSlots:
    """The builds running now and the builds started so far: a session's, or a bare env's
    (`tasks.Registry.env_floor`). Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running = 0
        self._started = 0

    @contextlib.contextmanager
    def slot(self) -> Iterator[None]:
        """Counts a build while it runs."""
        with self._lock:
            self._running += 1
            self._started += 1
        try:
            yield
        finally:
            with self._lock:
                self._running -= 1

    def started(self) -> int:
        """The builds started so far (for `alone_since`)."""
        with self._lock:
            return self._started

    def alone_since(self, started: int) -> bool:
        """Whether the one build running now is the only one since `started()` was `started`:
        no other build ran beside it since then."""
        with self._lock:
            return self._running == 1 and self._started == started


class BuildWatch:
    """Called after each env of a build (its session-wide index k): measures the task's cost
    per env from the RSS (over envs 1 and 2 of shard 0, then over the whole build), reports it
    back (the registry records it, the budget re-checks the reservation with it, the pool keeps
    a fresh worker's first growth), and abandons the build when the caller gave up or the next
    env would take the RSS over the budget."""

    def __init__(self, sid: str, opts: Options, plan: Plan, placement: Placement,
                 gave_up: Callable[[], bool], *, budget: Budget, registry: Registry,
                 pool: Pool | None, slots: BuildSlots) -> None:
        self.sid, self.opts, self.plan, self.placement = sid, opts, plan, placement
        self.gave_up = gave_up
        self.budget, self.registry, self.pool, self.slots = budget, registry, pool, slots
        self.per_env = plan.per_env  # the estimate the reservation holds
        self.before = rss_bytes()
        self.first = 0
        self.gen = 0
        self.rss_after: list[int] = []

    def __call__(self, k: int) -> None:
        rss = rss_bytes()
        self.rss_after.append(rss)
        n = self.plan.envs
        if k == 0:
            self._first_env(rss)
        if self.plan.measuring is not None:
            self._measure(k, rss)
        if k == n - 1:
            self._whole_build()
        if self.gave_up():
            raise SessionError(
                "DEADLINE_EXCEEDED",
                "the caller gave up (deadline or cancel) while the session was built; "
                "the build was abandoned",
            )
        if k < n - 1:
            self.budget.check_build(self.sid, k + 1, n, self.per_env + self.plan.frames)

    def _first_env(self, rss: int) -> None:
        key = self.plan.cost_key
        self.first = rss
        if self.placement.first_fresh:  # what a worker's first env of the task takes
            growth = self.pool.first_growth
            growth[key] = max(growth.get(key, 0), rss - self.before)
        self.gen = self.slots.started()

    def _measure(self, k: int, rss: int) -> None:
        """Envs after the first of shard 0 (the first carries one-time costs; the first env of
        another shard carries its worker's). Releases the plan's `measuring` once measured."""
        m = min(self.placement.sizes[0] - 1, 2)
        if m == 0:  # one env in shard 0: its cost includes one-time costs; provisional
            cost, over = max(FLOOR_ENV_BYTES, rss - self.before), 0
        elif k == m:
            cost, over = max(FLOOR_ENV_BYTES, (rss - self.first) // m), m
        else:
            return
        self.registry.record_cost(self.plan.task, self.opts.pixels, cost, over,
                                  self.opts.fast_render)
        self.plan.measuring.release()
        self.plan.measuring = None
        self.per_env = int(cost * COST_MARGIN)
        self.budget.resize(self.sid, self.plan.need(self.per_env), self.plan.what(self.per_env))

    def _whole_build(self) -> None:
        """A better estimate from the whole build, unless another build ran meanwhile (its
        growth would count as this one's)."""
        sizes = self.placement.sizes
        over = self.plan.envs - len(sizes)  # envs that are not the first of their shard
        if over < 2:
            return
        if self.slots.alone_since(self.gen):
            starts = [sum(sizes[:j]) for j in range(len(sizes))]
            growth = sum(self.rss_after[a + c - 1] - self.rss_after[a]
                         for a, c in zip(starts, sizes, strict=True))
            cost = max(FLOOR_ENV_BYTES, growth // over)
            self.registry.record_cost(self.plan.task, self.opts.pixels, cost, over,
                                      self.opts.fast_render)


def open_session(sid: str, plan: Plan, opts: Options, placement: Placement,
                 gave_up: Callable[[], bool], *, pool: Pool | None, budget: Budget,
                 registry: Registry, slots: BuildSlots, pb2) -> Handle:
    """Builds an admitted session: its shards on the env worker processes of `pool`
    (pool.build_shards), or without a pool one Session on a thread of its own
    (session.open_local), inside a build slot, measuring its memory on the way (BuildWatch);
    returns its handle (session.Handle). Raises on any failure (DEADLINE_EXCEEDED when the
    caller gave up), leaving the budget's reservation to the caller."""
    if gave_up():
        raise SessionError("DEADLINE_EXCEEDED", "the caller gave up before the build")
    watch = BuildWatch(sid, opts, plan, placement, gave_up, budget=budget, registry=registry,
                       pool=pool, slots=slots)
    try:
        if pool is not None:
            with slots.slot():
                remote = build_shards(pool, sid, plan.task, plan.cost_key, opts, placement,
                                      watch, pb2)
            handle = RemoteHandle(sid, opts, remote)
            handle.hold(remote)
            return keep_unless_gone(handle, gave_up)
        return open_local(sid, plan.entry, opts, pb2, watch, slots.slot, gave_up)
    except BaseException:
        release_free_memory()
        raise
