"""Sessions: N envs of one task, frame stacking, action repeat, seeding and autoreset.

Placement: every session has one `Worker` thread. The session's envs, their renderers and its GL
context are created, stepped, rendered and freed on that thread only; gRPC handler threads only
validate requests and hand jobs to it. Jobs of one session therefore run one at a time, in the
order they were submitted.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from .render import CameraError, ThreadGLContext
from .tasks import EnvAdapter, TaskEntry, TaskError, TaskSpec

log = logging.getLogger(__name__)

MASK64 = (1 << 64) - 1


class SessionError(Exception):
    """An error to return to the client; `code` names a grpc.StatusCode."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


class Worker:
    """One thread that runs a session's jobs in submission order."""

    def __init__(self, name: str) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], object]) -> Future:
        fut: Future = Future()
        self._q.put((fn, fut))
        return fut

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

    def build(self) -> None:
        o = self.opts
        try:
            for _ in range(o.num_envs):
                env = self.entry.factory(o.image_size if o.pixels else None, o.camera)
                self.slots.append(EnvSlot(env))
                if self.spec is None:
                    self.spec = env.spec
            if o.pixels:
                if self.slots[0].env.uses_gl_context:
                    self.gl = ThreadGLContext(o.image_size, o.image_size)
                camera = o.camera or self.spec.default_camera
                for slot in self.slots:
                    slot.env.setup_render(self.gl, o.image_size, camera)
        except CameraError as e:
            self.close()
            raise SessionError("INVALID_ARGUMENT", str(e)) from None
        except TaskError as e:
            self.close()
            raise SessionError(e.code, e.message) from None
        except BaseException:
            self.close()
            raise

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
        slot.env.reset(episode_seed)
        slot.started = True
        slot.episode_step = 0
        slot.env_steps = 0
        slot.state = slot.env.state()
        if self.opts.pixels:
            frame = slot.env.render()
            slot.frames = deque([frame] * self.opts.frame_stack, maxlen=self.opts.frame_stack)

    def _observation(self, slot: EnvSlot):
        obs = self.pb2.Observation()
        if self.opts.pixels:
            obs.pixels = np.concatenate(slot.frames, axis=0).tobytes()
        if self.opts.state:
            obs.state.extend(slot.state.tolist())
        return obs

    def reset(self, env_ids: list[int], seeds: list[int]) -> list:
        out = []
        for k, i in enumerate(env_ids):
            slot = self.slots[i]
            if seeds:
                seed = seeds[k]
            elif not slot.started:
                seed = (self.opts.seed + i) & MASK64
            else:
                seed = None
            self._begin_episode(slot, seed)
            out.append(
                self.pb2.Timestep(
                    env_id=i,
                    step_type=self.pb2.STEP_TYPE_FIRST,
                    observation=self._observation(slot),
                    reward=0.0,
                    discount=1.0,
                    episode_step=0,
                )
            )
        return out

    def check_started(self, env_ids: list[int]) -> None:
        for i in env_ids:
            if not self.slots[i].started:
                raise SessionError(
                    "FAILED_PRECONDITION",
                    f"env_ids: env {i} has not been reset since the session was opened; "
                    "call Reset first",
                )

    def step(self, env_ids: list[int], actions: np.ndarray) -> list:
        self.check_started(env_ids)
        pb2 = self.pb2
        limit = self.spec.max_episode_env_steps
        out = []
        for k, i in enumerate(env_ids):
            slot = self.slots[i]
            action = actions[k]
            reward = 0.0
            discount = 1.0
            terminated = truncated = False
            reason = ""
            info: dict[str, float] = {}
            success = 0.0
            failed = False
            for _ in range(self.opts.action_repeat):
                r = slot.env.step(action)
                slot.env_steps += 1
                reward += r.reward
                discount *= r.discount
                info = r.info
                success = max(success, info.get("success", 0.0))
                if r.failure is not None:
                    truncated, reason, failed = True, r.failure, True
                    log.warning("session %s env %d: %s", self.id, i, r.failure)
                    break
                if r.terminated:
                    terminated = True
                    break
                if r.truncated or (limit and slot.env_steps >= limit):
                    truncated, reason = True, "time_limit"
                    break
            if "success" in info:
                info = dict(info)
                info["success"] = success
            slot.episode_step += 1
            if not failed:
                state = slot.env.state()
                if not np.all(np.isfinite(state)):
                    truncated, reason, failed = True, "physics: non-finite state", True
                else:
                    slot.state = state
                    if self.opts.pixels:
                        slot.frames.append(slot.env.render())
            ts = pb2.Timestep(
                env_id=i,
                observation=self._observation(slot),
                reward=reward,
                discount=discount,
                terminated=terminated,
                truncated=truncated,
                episode_step=slot.episode_step,
                truncation_reason=reason if truncated else "",
            )
            for key, v in info.items():
                if math.isfinite(v):
                    ts.info[key] = v
            if terminated or truncated:
                ts.step_type = pb2.STEP_TYPE_LAST
                self._begin_episode(slot, None)
                ts.reset_observation.CopyFrom(self._observation(slot))
            else:
                ts.step_type = pb2.STEP_TYPE_MID
            out.append(ts)
        return out


class SessionHandle:
    """What handler threads hold: immutable facts plus the worker to send jobs to."""

    def __init__(self, sid: str, opts: Options, worker: Worker) -> None:
        self.id = sid
        self.opts = opts
        self.worker = worker
        self.session: Session | None = None
        self.spec: TaskSpec | None = None
        self.action_low: np.ndarray | None = None
        self.action_high: np.ndarray | None = None
        self.closed = False
        self.busy = 0
        self.last_used = time.monotonic()
        self.lock = threading.Lock()

    def run(self, fn: Callable[[Session], object]) -> Future:
        """Submits fn(session) to the session's thread; NOT_FOUND once the session is closed."""

        def job():
            if self.closed or self.session is None:
                raise SessionError("NOT_FOUND", f"session_id: session {self.id!r} is closed")
            try:
                return fn(self.session)
            finally:
                self.touch()

        self.touch()
        return self.worker.submit(job)

    def touch(self) -> None:
        self.last_used = time.monotonic()
