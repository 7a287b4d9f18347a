"""Sessions: N envs of one task, frame stacking, action repeat, seeding and autoreset.

Placement: every session has one `Worker` thread. The session's envs, their renderers and its GL
context are created, rendered and freed on that thread only; gRPC handler threads only validate
requests and hand jobs to it. Jobs of one session run one at a time (the worker's lock), in the
order they were submitted.

One exception, for the fixed cost of a call: a state-only session (no renderer, no GL context)
runs the unary `Step` and `Reset` of a caller (and the env rebuilds they may do) on that
caller's handler thread, under the same lock (`Worker.run_inline`), which saves two thread
hand-offs per call. A caller waits for its unary call, so its own calls keep their order; calls
of different callers to one session have no order anyway. Opening, closing and `StepStream`
jobs still go through the worker's queue.

With env worker processes (`--workers N`, N > 1, pool.py) a session is split into shards, and
each shard is a `Session` of its envs in one worker process, with its own worker thread there;
`Options.env_offset` makes it seed and number its envs by their session-wide index.

The service holds either kind through a `Handle`: `SessionHandle` for a Session in this
process, `RemoteHandle` for a session's shards in the worker processes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .adapter import EnvAdapter, TaskError, TaskSpec
from .batch import TERMINATED, TRUNCATED, WHOLE_STACK, Batch, finite_info
from .render import CameraError, ThreadGLContext
from .tasks import TaskEntry

if TYPE_CHECKING:
    from .pool import RemoteResult, RemoteSession

log = logging.getLogger(__name__)

MASK64 = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15


_SEED_KEY = 0x63703365725F7365  # "cp3er_se"


def splitmix64(z: int) -> int:
    """One SplitMix64 step: the output for state `z` (a bijection of 64-bit integers)."""
    z = (z + _GOLDEN) & MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
    return z ^ (z >> 31)


def env_seed(session_seed: int, env_index: int) -> int:
    """The seed of env `env_index` of a session opened with `session_seed` (env.proto,
    OpenSessionRequest.seed): mix(mix(0x63703365725F7365 ^ mix(seed)) ^ mix(i)), mix being
    `splitmix64`; the Rust agent derives its envs' seeds the same way.

    A hash, not `session_seed + env_index`, so that sessions with nearby seeds (s and s + 1)
    share no env seed stream."""
    h = _SEED_KEY
    for part in (session_seed & MASK64, env_index & MASK64):
        h = splitmix64(h ^ splitmix64(part))
    return h


# Envs rebuilt after an error, since the process started (GetServerInfo reports it).
_rebuilds_lock = threading.Lock()
_rebuilds = 0


def envs_rebuilt() -> int:
    with _rebuilds_lock:
        return _rebuilds


def error_reason(e: BaseException) -> str:
    """The truncation reason of an env whose step raised: `error: <type>: <message>`."""
    msg = " ".join(str(e).split())[:300]
    return f"error: {type(e).__name__}: {msg}"


class SessionError(Exception):
    """An error to return to the client; `code` names a grpc.StatusCode."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def not_usable(i: int, broken: str | None) -> SessionError:
    """The error of a Step that names env `i`, which is broken (why) or was never reset."""
    if broken is not None:
        return SessionError(
            "FAILED_PRECONDITION",
            f"env_ids: env {i} failed and could not be rebuilt ({broken}); Reset it to try again",
        )
    return SessionError(
        "FAILED_PRECONDITION",
        f"env_ids: env {i} has not been reset since the session was opened; call Reset first",
    )


class Done:
    """The outcome of a job run inline: `result()` returns it or raises, as Future.result()."""

    __slots__ = ("_error", "_value")

    def __init__(self, value: object, error: BaseException | None) -> None:
        self._value, self._error = value, error

    def result(self, timeout: float | None = None) -> object:
        if self._error is not None:
            raise self._error
        return self._value


class Worker:
    """One thread that runs a session's jobs in submission order."""

    def __init__(self, name: str) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        # Held while a job runs, on the thread or inline: one job of the session at a time.
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], object]) -> Future:
        fut: Future = Future()
        self._q.put((fn, fut))
        return fut

    def run_inline(self, fn: Callable[[], object]) -> Done:
        """Runs fn on the calling thread, never at the same time as another job of this worker;
        returns its outcome (`.result()` as a future's). Only for jobs that need no thread of
        their own (no GL context)."""
        with self._lock:
            try:
                return Done(fn(), None)
            except BaseException as e:  # delivered to the caller by .result()
                return Done(None, e)

    def stop(self) -> None:
        self._q.put(None)

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    @property
    def ident(self) -> int | None:
        return self._thread.ident

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, fut = item
            if not fut.set_running_or_notify_cancel():
                continue
            with self._lock:
                try:
                    fut.set_result(fn())
                except BaseException as e:  # delivered to the waiting handler
                    fut.set_exception(e)


@dataclass
class Options:
    num_envs: int
    seed: int
    frame_stack: int
    action_repeat: int
    image_size: int
    camera: str
    pixels: bool
    state: bool
    # Observations carry the newest frame only (see Observation.pixels in env.proto).
    newest_frame_only: bool = False
    # Step and Reset answer with a TimestepBatch (batch.py) instead of Timestep messages.
    packed: bool = False
    # RENDER_QUALITY_FAST (env.proto): MuJoCo draws without shadows and multisampling.
    fast_render: bool = False
    # The session-wide index of env 0 of this Session: a shard of a session split over env
    # worker processes (pool.py) seeds, names and numbers its envs as the whole session does.
    env_offset: int = 0


class EnvSlot:
    """One env of a session and its episode bookkeeping."""

    def __init__(self, adapter: EnvAdapter) -> None:
        self.env = adapter
        self.frames: deque[np.ndarray] = deque()
        self.rng: np.random.Generator | None = None
        self.started = False
        self.episode_step = 0
        self.env_steps = 0
        self.state: np.ndarray | None = None
        # Why the env is unusable (it failed and could not be rebuilt); None when it is fine.
        self.broken: str | None = None


class Session:
    """Created on its worker thread by `Session.open`; every method runs on that thread."""

    def __init__(self, sid: str, entry: TaskEntry, opts: Options, pb2) -> None:
        self.id = sid
        self.entry = entry
        self.opts = opts
        self.pb2 = pb2
        self.gl: ThreadGLContext | None = None
        self.slots: list[EnvSlot] = []
        self.spec: TaskSpec | None = None
        self.owner = threading.get_ident()

    # -- lifecycle -----------------------------------------------------------------------

    def build(self, after_env: Callable[[int], None] | None = None) -> None:
        """Builds the envs (and their renderers) one by one; `after_env(k)` runs after env k is
        built and may raise to abandon the build (the memory budget's check)."""
        o = self.opts
        try:
            for k in range(o.num_envs):
                self.slots.append(EnvSlot(self._new_env()))
                if after_env is not None:
                    after_env(k)
        except CameraError as e:
            self.close()
            raise SessionError("INVALID_ARGUMENT", str(e)) from None
        except TaskError as e:
            self.close()
            raise SessionError(e.code, e.message) from None
        except BaseException:
            self.close()
            raise

    def _new_env(self) -> EnvAdapter:
        """One env of this session with its renderer set up (the GL context made on first use)."""
        o = self.opts
        env = self.entry.factory(o.image_size if o.pixels else None, o.camera)
        try:
            if self.spec is None:
                self.spec = env.spec
            if o.pixels:
                if env.uses_gl_context and self.gl is None:
                    # Its default surface: every renderer draws into an offscreen buffer of
                    # its own model's size (render.MjRenderer), never into this one.
                    self.gl = ThreadGLContext()
                env.setup_render(self.gl, o.image_size, o.camera or self.spec.default_camera,
                                 o.fast_render)
        except BaseException:
            with contextlib.suppress(Exception):
                env.close()
            raise
        return env

    def _rebuild(self, slot: EnvSlot, i: int, why: str, seed: int | None = None) -> bool:
        """Replaces a failed env by a new one and starts its next episode (with `seed`, or a
        seed drawn from the env's stream). Returns False, and marks the env broken, when that
        fails too."""
        global _rebuilds
        i += self.opts.env_offset
        log.warning("session %s env %d: %s; rebuilding the env", self.id, i, why)
        with _rebuilds_lock:
            _rebuilds += 1
        with contextlib.suppress(Exception):
            slot.env.close()
        try:
            slot.env = self._new_env()
            self._begin_episode(slot, seed)
            slot.broken = None
            return True
        except Exception as e:
            slot.broken = f"{why}; rebuilding it failed: {error_reason(e)}"
            slot.started = False
            log.error("session %s env %d: %s", self.id, i, slot.broken)  # i: session-wide
            return False

    def close(self) -> None:
        for slot in self.slots:
            try:
                slot.env.close()
            except Exception as e:
                log.warning("session %s: closing an env failed: %s", self.id, e)
        self.slots = []
        if self.gl is not None:
            try:
                self.gl.free()
            except Exception as e:
                log.warning("session %s: freeing the GL context failed: %s", self.id, e)
            self.gl = None

    # -- episodes ------------------------------------------------------------------------

    def _begin_episode(self, slot: EnvSlot, seed: int | None) -> None:
        """Resets one env: with `seed` the env's stream restarts from it, else it draws one."""
        if seed is not None:
            slot.rng = np.random.default_rng(seed)
            episode_seed = seed
        else:
            episode_seed = int(slot.rng.integers(0, 1 << 63))
        slot.started = False  # until the reset below completed
        slot.env.reset(episode_seed)
        state = slot.env.state()
        frames = None
        if self.opts.pixels:
            frame = slot.env.render()
            frames = deque([frame] * self.opts.frame_stack, maxlen=self.opts.frame_stack)
        slot.state = state
        if frames is not None:
            slot.frames = frames
        slot.started = True
        slot.episode_step = 0
        slot.env_steps = 0

    def _fill_observation(self, obs, slot: EnvSlot, new_frame: bool = True) -> None:
        """Writes the env's observation into `obs` (an Observation field of a Timestep, filled
        in place: no message is built and copied per env). In newest-frame mode only the newest
        frame goes out, unless no new frame was rendered (`new_frame` False): then the whole
        stack, which the client takes as it is."""
        obs.SetInParent()  # present even if empty, as an assigned message would be
        if self.opts.pixels:
            if self.opts.newest_frame_only and new_frame:
                obs.pixels = slot.frames[-1].tobytes()
            else:
                obs.pixels = np.concatenate(slot.frames, axis=0).tobytes()
        if self.opts.state:
            obs.state.extend(slot.state.tolist())

    def _frames(self, slot: EnvSlot, new_frame: bool = True) -> tuple[tuple, int]:
        """The packed form of `_fill_observation`'s pixels: the frames that go out and the
        whole-stack flag; ((), 0) without pixels."""
        if not self.opts.pixels:
            return (), 0
        if self.opts.newest_frame_only and new_frame:
            return (slot.frames[-1],), 0
        return tuple(slot.frames), WHOLE_STACK

    def _timesteps(self, out):
        """`out` (a repeated Timestep field, e.g. a StepResponse's `timesteps`) or a new one."""
        return self.pb2.StepResponse().timesteps if out is None else out

    def reset(self, env_ids: list[int], seeds: list[int], out=None) -> list:
        """Resets the envs; their FIRST timesteps are appended to `out` (a repeated Timestep
        field) when given. Returns the timesteps."""
        out = self._timesteps(out)
        first = self.pb2.STEP_TYPE_FIRST
        base = self.opts.env_offset
        for k, i in enumerate(env_ids):
            slot = self.slots[i]
            if seeds:
                seed = seeds[k]
            elif slot.rng is None:
                seed = env_seed(self.opts.seed, base + i)
            else:
                seed = None
            if slot.broken is not None:
                ok = self._rebuild(slot, i, slot.broken, seed)
            else:
                try:
                    self._begin_episode(slot, seed)
                    ok = True
                except Exception as e:  # rebuild the env once, then give up with INTERNAL
                    ok = self._rebuild(slot, i, f"reset failed: {error_reason(e)}", seed)
            if not ok:
                raise SessionError("INTERNAL", f"env {base + i}: {slot.broken}")
            if type(out) is Batch:
                frames, whole = self._frames(slot)
                out.add(base + i, first, 0.0, 1.0, whole, 0, frames if frames else None,
                        slot.state if self.opts.state else None, None, "")
                continue
            ts = out.add(env_id=base + i, step_type=first, reward=0.0, discount=1.0, episode_step=0)
            self._fill_observation(ts.observation, slot)
        return out if type(out) is Batch else list(out)

    def check_started(self, env_ids: list[int]) -> None:
        for i in env_ids:
            slot = self.slots[i]
            if slot.broken is not None or not slot.started:
                raise not_usable(self.opts.env_offset + i, slot.broken)

    def step(self, env_ids: list[int], actions: np.ndarray, out=None) -> list:
        """Steps each env; an exception in one env (step, state, render, autoreset) ends only
        that env's episode (truncated, `error: <type>: <message>`), and every env's timestep
        is appended to `out` (a repeated Timestep field) when given, and returned."""
        self.check_started(env_ids)
        out = self._timesteps(out)
        for k, i in enumerate(env_ids):
            self._step_one(i, actions[k], out)
        return out if type(out) is Batch else list(out)

    def _step_one(self, i: int, action: np.ndarray, out) -> None:
        pb2 = self.pb2
        limit = self.spec.max_episode_env_steps
        slot = self.slots[i]
        reward = 0.0
        discount = 1.0
        terminated = truncated = False
        reason = ""
        info: dict[str, float] = {}
        success = 0.0
        failed = False  # physics failure: reset the env
        new_frame = False  # a frame was rendered and appended to the stack
        error: str | None = None  # an exception: rebuild the env
        try:
            for _ in range(self.opts.action_repeat):
                r = slot.env.step(action)
                slot.env_steps += 1
                reward += r.reward
                discount *= r.discount
                info = r.info
                success = max(success, info.get("success", 0.0))
                if r.failure is not None:
                    truncated, reason, failed = True, r.failure, True
                    log.warning("session %s env %d: %s", self.id, self.opts.env_offset + i,
                                r.failure)
                    break
                if r.terminated:
                    terminated = True
                    break
                if r.truncated or (limit and slot.env_steps >= limit):
                    truncated, reason = True, "time_limit"
                    break
            if not failed:
                state = slot.env.state()
                if not np.isfinite(state).all():
                    truncated, reason, failed = True, "physics: non-finite state", True
                else:
                    frame = slot.env.render() if self.opts.pixels else None
                    slot.state = state
                    if frame is not None:
                        slot.frames.append(frame)
                        new_frame = True
        except Exception as e:
            error = error_reason(e)
            terminated, truncated, reason = False, True, error
            discount = 1.0
        if "success" in info:
            info = dict(info)
            info["success"] = success
        slot.episode_step += 1
        ended = terminated or truncated
        if type(out) is Batch:
            self._step_packed(out, slot, i, error, reward, discount, terminated, truncated,
                              reason, new_frame, info)
            return
        ts = out.add(
            env_id=self.opts.env_offset + i,
            step_type=pb2.STEP_TYPE_LAST if ended else pb2.STEP_TYPE_MID,
            reward=reward,
            discount=discount,
            terminated=terminated,
            truncated=truncated,
            episode_step=slot.episode_step,
            truncation_reason=reason if truncated else "",
        )
        self._fill_observation(ts.observation, slot, new_frame)
        if info:
            tinfo = ts.info
            for key, v in info.items():
                if math.isfinite(v):
                    tinfo[key] = v
        if not ended:
            return
        if self._autoreset(slot, i, error):
            self._fill_observation(ts.reset_observation, slot)

    def _autoreset(self, slot: EnvSlot, i: int, error: str | None) -> bool:
        """After an episode ended: the env rebuilt after an exception (`error`), else reset
        (rebuilt if the reset raises). Whether the env has begun a new episode."""
        if error is not None:
            return self._rebuild(slot, i, error)
        try:
            self._begin_episode(slot, None)
            return True
        except Exception as e:  # the autoreset failed: rebuild the env
            return self._rebuild(slot, i, f"autoreset failed: {error_reason(e)}")

    def _step_packed(self, out: Batch, slot: EnvSlot, i: int, error: str | None, reward: float,
                     discount: float, terminated: bool, truncated: bool, reason: str,
                     new_frame: bool, info: dict[str, float]) -> None:
        """The rest of `_step_one` for a packed session: the same values into `out`."""
        pb2 = self.pb2
        ended = terminated or truncated
        frames, whole = self._frames(slot, new_frame)
        flags = whole | (TERMINATED if terminated else 0) | (TRUNCATED if truncated else 0)
        out.add(self.opts.env_offset + i, pb2.STEP_TYPE_LAST if ended else pb2.STEP_TYPE_MID,
                reward, discount, flags, slot.episode_step, frames if frames else None,
                slot.state if self.opts.state else None, finite_info(info),
                reason if truncated else "")
        if not ended:
            return
        if self._autoreset(slot, i, error):
            frames, _ = self._frames(slot)
            out.add_reset(frames if frames else None, slot.state if self.opts.state else None)


def build_on_thread(sid: str, entry: TaskEntry, opts: Options, pb2,
                    after_env: Callable[[int], None] | None = None,
                    slot: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
                    ) -> tuple[Session, Worker]:
    """Builds a Session on a Worker thread of its own (its envs, renderers and GL context live
    there), inside `slot()`; returns both. On failure the worker is stopped (the abandoned envs
    are freed on it: Session.build closes them) and the error raised."""
    worker = Worker(f"session-{sid[:8]}")

    def build() -> Session:
        with slot():
            s = Session(sid, entry, opts, pb2)
            s.build(after_env)
            return s

    try:
        return worker.submit(build).result(), worker
    except BaseException:
        worker.stop()
        worker.join(30)
        raise


# Why an open fails when its caller is gone once the session is built.
GAVE_UP_CLOSED = ("the caller gave up (deadline or cancel) while the session was built; "
                  "it was closed")
# Why a StepStream request fails once an earlier request of the stream failed.
STREAM_FAILED = "an earlier request of this stream failed"


def keep_unless_gone(handle: Handle, gave_up: Callable[[], bool]) -> Handle:
    """The handle of a session just built; when its caller gave up meanwhile nobody will read
    the response, so the session is discarded at once (never an orphan) and the open fails
    with DEADLINE_EXCEEDED."""
    if gave_up():
        handle.discard()
        raise SessionError("DEADLINE_EXCEEDED", GAVE_UP_CLOSED)
    return handle


def open_local(sid: str, entry: TaskEntry, opts: Options, pb2,
               after_env: Callable[[int], None] | None = None,
               slot: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
               gave_up: Callable[[], bool] = lambda: False) -> Handle:
    """An in-process session, built on its own thread (`build_on_thread`); returns its handle
    (`keep_unless_gone`)."""
    session, worker = build_on_thread(sid, entry, opts, pb2, after_env, slot)
    handle = SessionHandle(sid, opts, worker, pb2)
    handle.hold(session)
    return keep_unless_gone(handle, gave_up)


class Handle:
    """What the service holds of an open session, wherever its envs run: the facts requests are
    checked against (options, spec, action bounds), when it was last used, and the calls that
    reach its envs. Both kinds answer the same calls, so the service never asks which it holds:
    `SessionHandle`, a Session on a thread of this process, and `RemoteHandle`, its shards in
    env worker processes (pool.py)."""

    def __init__(self, sid: str, opts: Options) -> None:
        self.id = sid
        self.opts = opts
        # The built session (a Session, or a pool.RemoteSession); None once it is freed.
        self.session: Any = None
        self.spec: TaskSpec | None = None
        self.action_low: np.ndarray | None = None
        self.action_high: np.ndarray | None = None
        # The same bounds as int64, for integer (DTYPE_INT64) action specs.
        self.action_low_int: np.ndarray | None = None
        self.action_high_int: np.ndarray | None = None
        self.finite_bounds = False  # both bounds finite: the fast path of the action check
        self.closed = False
        self.last_used = time.monotonic()

    def hold(self, session: Any) -> None:
        """Holds the built session and its spec's action bounds, for the checks of Step."""
        self.session = session
        spec = self.spec = session.spec
        self.action_low = np.asarray(spec.action_low, dtype=np.float64)
        self.action_high = np.asarray(spec.action_high, dtype=np.float64)
        if spec.integer_actions:  # finite integer bounds (Discrete / MultiDiscrete)
            self.action_low_int = self.action_low.astype(np.int64)
            self.action_high_int = self.action_high.astype(np.int64)
        self.finite_bounds = bool(
            np.isfinite(self.action_low).all() and np.isfinite(self.action_high).all())

    def touch(self) -> None:
        self.last_used = time.monotonic()

    def reset(self, env_ids: list[int], seeds: list[int]) -> object:
        """Resets the envs `env_ids` (with `seeds`: none, or one per env); returns the
        ResetResponse or its serialized bytes."""
        raise NotImplementedError

    def step(self, env_ids: list[int], actions: np.ndarray,
             failed: threading.Event | None = None, inline: bool = False) -> Any:
        """Submits a Step of the envs `env_ids` with their checked `actions`; `.result()` of
        what it returns is the StepResponse or its serialized bytes. `failed`: the event of a
        StepStream, set when this step fails; once it is set, the stream's later steps fail
        with ABORTED. `inline`: a state-only session may step on the calling thread (see the
        module doc)."""
        raise NotImplementedError

    def close(self, timeout: float = 30.0, wait: bool = True) -> None:
        """Closes the session and frees its envs; waits up to `timeout` seconds for that (and
        raises what the close raised) unless `wait` is False."""
        raise NotImplementedError

    def discard(self) -> None:
        """Closes a session built for a caller who is gone (it was never registered)."""
        raise NotImplementedError

    def uses(self, worker: object) -> bool:
        """Whether some of the session's envs run in env worker process `worker`."""
        return False

    def where(self) -> str:
        """Where the session's envs run, for the log."""
        raise NotImplementedError

    def describe(self) -> str:
        """The session's task, options and where its envs run, for the log."""
        spec, opts = self.spec, self.opts
        return (f"{spec.name} x{opts.num_envs} (seed {opts.seed}, stack {opts.frame_stack}, "
                f"repeat {opts.action_repeat}, size {opts.image_size}, camera "
                f"{opts.camera or spec.default_camera!r}, pixels {opts.pixels}, state "
                f"{opts.state}) on {self.where()}")


class SessionHandle(Handle):
    """An in-process session: a Session on its own worker thread, which runs its jobs."""

    def __init__(self, sid: str, opts: Options, worker: Worker, pb2=None) -> None:
        super().__init__(sid, opts)
        self.worker = worker
        self.pb2 = pb2

    def run(self, fn: Callable[[Session], object], inline: bool = False) -> Future | Done:
        """Submits fn(session) to the session's thread; NOT_FOUND once the session is closed.
        `inline`: a state-only session runs it on this thread instead (see the module doc)."""

        def job():
            session = self.session
            if self.closed or session is None:
                raise SessionError("NOT_FOUND", f"session_id: session {self.id!r} is closed")
            try:
                return fn(session)
            finally:
                self.touch()

        self.touch()
        if inline and not self.opts.pixels:
            return self.worker.run_inline(job)
        return self.worker.submit(job)

    def reset(self, env_ids: list[int], seeds: list[int]) -> object:
        resp = self.pb2.ResetResponse()
        if self.opts.packed:
            batch = self.run(lambda s: s.reset(env_ids, seeds, Batch()), inline=True).result()
            batch.fill(resp.batch)
            return resp
        self.run(lambda s: s.reset(env_ids, seeds, resp.timesteps), inline=True).result()
        return resp

    def step(self, env_ids: list[int], actions: np.ndarray,
             failed: threading.Event | None = None, inline: bool = False) -> Future | Done:
        packed, pb2 = self.opts.packed, self.pb2

        def job(s: Session):
            if failed is not None and failed.is_set():
                raise SessionError("ABORTED", STREAM_FAILED)
            try:
                resp = pb2.StepResponse()
                if packed:
                    s.step(env_ids, actions, Batch()).fill(resp.batch)
                else:
                    s.step(env_ids, actions, resp.timesteps)
                return resp
            except BaseException:
                if failed is not None:
                    failed.set()
                raise

        return self.run(job, inline=inline)

    def close(self, timeout: float = 30.0, wait: bool = True) -> None:
        def close():
            if self.session is not None:
                self.session.close()
                self.session = None

        fut = self.worker.submit(close)
        self.worker.stop()
        if wait:
            fut.result(timeout=timeout)

    def discard(self) -> None:
        try:
            self.worker.submit(self.session.close).result(timeout=30)
        finally:
            self.worker.stop()
            self.worker.join(30)

    def where(self) -> str:
        return f"thread {self.worker.ident}"


class RemoteHandle(Handle):
    """A session whose envs run in env worker processes: its shards (`remote`, a
    pool.RemoteSession), which merge the shards' replies into one."""

    def __init__(self, sid: str, opts: Options, remote: RemoteSession) -> None:
        super().__init__(sid, opts)
        # Kept once closed: a call that raced the close goes to the shards, which refuse it.
        self.remote = remote

    def reset(self, env_ids: list[int], seeds: list[int]) -> object:
        self.touch()
        try:
            return self.remote.submit("reset", env_ids, seeds).result()
        finally:
            self.touch()

    def step(self, env_ids: list[int], actions: np.ndarray,
             failed: threading.Event | None = None, inline: bool = False) -> RemoteResult:
        # Sent to the worker processes now; RemoteResult.result() merges their replies.
        if failed is not None and failed.is_set():
            raise SessionError("ABORTED", STREAM_FAILED)
        self.remote.check_started(env_ids)
        self.touch()
        return self.remote.submit("step", env_ids, actions,
                                  failed.set if failed is not None else None)

    def close(self, timeout: float = 30.0, wait: bool = True) -> None:
        self.remote.close(timeout=timeout, wait=wait)
        self.session = None

    def discard(self) -> None:
        self.remote.close()

    def uses(self, worker: object) -> bool:
        return self.remote.uses(worker)

    def where(self) -> str:
        return self.remote.where()


def task_info(pb2, spec: TaskSpec):
    """The TaskInfo message of a task's spec."""
    return pb2.TaskInfo(
        name=spec.name,
        suite=spec.suite,
        action=pb2.TensorSpec(
            name="action",
            shape=spec.action_shape_list(),
            dtype=pb2.DTYPE_INT64 if spec.integer_actions else pb2.DTYPE_FLOAT32,
            minimum=spec.action_low,
            maximum=spec.action_high,
        ),
        state=pb2.TensorSpec(name="state", shape=[spec.state_dim], dtype=pb2.DTYPE_FLOAT32),
        max_episode_env_steps=spec.max_episode_env_steps,
        default_camera=spec.default_camera,
        info_keys=spec.info_keys,
    )


def open_response(pb2, handle: Handle, kind: int):
    """The OpenSessionResponse of a built session (`kind`: its ObservationKind)."""
    spec, opts = handle.spec, handle.opts
    obs_specs = []
    if opts.pixels:
        obs_specs.append(pb2.TensorSpec(
            name="pixels", shape=[3 * opts.frame_stack, opts.image_size, opts.image_size],
            dtype=pb2.DTYPE_UINT8, minimum=[], maximum=[]))
    if opts.state:
        obs_specs.append(
            pb2.TensorSpec(name="state", shape=[spec.state_dim], dtype=pb2.DTYPE_FLOAT32)
        )
    info = task_info(pb2, spec)
    limit = spec.max_episode_env_steps
    return pb2.OpenSessionResponse(
        session_id=handle.id,
        num_envs=opts.num_envs,
        observation_specs=obs_specs,
        action_spec=info.action,
        max_episode_steps=-(-limit // opts.action_repeat) if limit else 0,
        task=info,
        frame_stack=opts.frame_stack,
        action_repeat=opts.action_repeat,
        image_size=opts.image_size,
        camera=opts.camera or spec.default_camera,
        observations=kind,
        seed=opts.seed,
        newest_frame_only=opts.newest_frame_only,
        packed_timesteps=opts.packed,
        render_quality=(0 if not opts.pixels else pb2.RENDER_QUALITY_FAST
                        if opts.fast_render else pb2.RENDER_QUALITY_SUITE),
    )
