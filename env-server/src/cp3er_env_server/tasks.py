"""The tasks the server can open and one adapter per simulator family.

Every adapter has the same small interface (`EnvAdapter`): seedable `reset`, one simulator
`step`, the proprioceptive `state`, and `render` into a frame owned by the session's GL context.
Frame stacking, action repeat, time limits and autoreset live above it, in `session.py`, so they
are the same for every task.

Import this module only after `render.configure_backend()` has set MUJOCO_GL.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import json
import logging
import os
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import _compat  # noqa: F401  (NumPy aliases the simulators need)
from .adapter import EnvAdapter, StepResult, TaskError, TaskSpec
from .budget import COST_MARGIN, FLOOR_ENV_BYTES, LOWER_BOUND, MEASURED, UNKNOWN, Plan
from .render import MjRenderer, resolve_camera
from .synthetic import PointReachEnv

log = logging.getLogger(__name__)

# The camera position the authors' Meta-World release gives `corner2` (model.cam_pos).
METAWORLD_CORNER2_POS = (0.75, 0.075, 0.7)
# Environment steps per Meta-World episode (the benchmark's max_path_length).
METAWORLD_EPISODE_ENV_STEPS = 500
# Gymnasium ids advertised by ListTasks by default (the paper's state-based comparison).
DEFAULT_GYM_IDS = ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")


def _resize_nearest(img: np.ndarray, size: int) -> np.ndarray:
    h, w = img.shape[:2]
    if (h, w) == (size, size):
        return img
    rows = (np.arange(size) * h // size).clip(0, h - 1)
    cols = (np.arange(size) * w // size).clip(0, w - 1)
    return img[rows][:, cols]


# ----------------------------------------------------------------------------------------------
# DeepMind Control


class DmcEnv(EnvAdapter):
    def __init__(self, domain: str, task: str, name: str = "") -> None:
        from dm_control import suite
        from dm_control.rl import control

        self._physics_error = control.PhysicsError
        self._env = suite.load(domain, task, task_kwargs={"random": 0})
        aspec = self._env.action_spec()
        obs_spec = self._env.observation_spec()
        state_dim = int(sum(int(np.prod(s.shape)) for s in obs_spec.values()))
        name = name or f"dmc/{domain}_{task}"
        self.spec = TaskSpec(
            name=name,
            suite="dmc",
            action_low=np.broadcast_to(aspec.minimum, aspec.shape).astype(float).tolist(),
            action_high=np.broadcast_to(aspec.maximum, aspec.shape).astype(float).tolist(),
            state_dim=state_dim,
            # 0: no limit (the lqr tasks run until their terminal state).
            max_episode_env_steps=(
                round(self._env._step_limit) if np.isfinite(self._env._step_limit) else 0
            ),
            default_camera="2" if domain == "quadruped" else "0",
            info_keys=[],
        )
        self._ts = None
        self._renderer: MjRenderer | None = None

    def reset(self, seed: int) -> None:
        self._env.task._random = np.random.RandomState(np.random.MT19937(seed))
        self._ts = self._env.reset()

    def step(self, action: np.ndarray) -> StepResult:
        try:
            ts = self._env.step(action)
        except self._physics_error as e:
            return StepResult(0.0, 1.0, False, True, failure=f"physics: {e}")
        self._ts = ts
        reward = float(ts.reward or 0.0)
        discount = float(ts.discount if ts.discount is not None else 1.0)
        terminated = bool(ts.last() and discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        return StepResult(reward, discount, terminated, truncated)

    def state(self) -> np.ndarray:
        obs = self._ts.observation
        return np.concatenate([np.asarray(v, dtype=np.float32).ravel() for v in obs.values()])

    def setup_render(self, gl, size, camera, fast=False):
        physics = self._env.physics
        cam = resolve_camera(physics.model.ptr, camera)
        self._renderer = MjRenderer(gl, physics.model.ptr, size, cam, fast)

    def render(self) -> np.ndarray:
        return self._renderer.render(self._env.physics.data.ptr)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.free()
            self._renderer = None


# ----------------------------------------------------------------------------------------------
# Meta-World v3 (MT1 task, goal observable, positions re-drawn from the env's seeded RNG)

_MW_TASKS: dict[str, object] = {}
_MW_LOCK = threading.Lock()


def _metaworld_task(name: str):
    import metaworld

    with _MW_LOCK:
        if name not in _MW_TASKS:
            _MW_TASKS[name] = metaworld.MT1(name, seed=0).train_tasks[0]
        return _MW_TASKS[name]


def _metaworld_spec(name: str, env) -> TaskSpec:
    """The spec of a Meta-World v3 task from an env of its class; the spaces do not depend on
    the MT1 task set on it, so a bare env (no task, about 5x cheaper to make) gives it too."""
    return TaskSpec(
        name=f"metaworld/{name}",
        suite="metaworld",
        action_low=env.action_space.low.astype(float).tolist(),
        action_high=env.action_space.high.astype(float).tolist(),
        state_dim=int(np.prod(env.observation_space.shape)),
        max_episode_env_steps=METAWORLD_EPISODE_ENV_STEPS,
        default_camera="corner2",
        info_keys=[
            "success",
            "near_object",
            "grasp_success",
            "grasp_reward",
            "in_place_reward",
            "obj_to_target",
            "unscaled_reward",
        ],
    )


def metaworld_bare_spec(name: str) -> TaskSpec:
    """The spec of `metaworld/<name>` from a bare env: what ListTasks needs, without the MT1
    benchmark (which makes and resets the env for its 50 tasks: 70 s for the 50 tasks' specs
    on 2 idle cores against about 13 s this way)."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[name]()
    try:
        return _metaworld_spec(name, env)
    finally:
        env.close()


class MetaWorldEnv(EnvAdapter):
    def __init__(self, name: str) -> None:
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self._mj = mujoco
        env = ALL_V3_ENVIRONMENTS[name]()
        env.set_task(_metaworld_task(name))
        # As the authors' release: a fresh object/goal position at every reset. Drawn from the
        # env's own seeded np_random (not the global one, Meta-World issues 437 and 555).
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        env.max_path_length = METAWORLD_EPISODE_ENV_STEPS
        cam = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        env.model.cam_pos[cam] = METAWORLD_CORNER2_POS
        self._env = env
        self._obs: np.ndarray | None = None
        self._renderer: MjRenderer | None = None
        self.spec = _metaworld_spec(name, env)

    def reset(self, seed: int) -> None:
        self._env.seed(seed)
        self._obs, _ = self._env.reset()

    def step(self, action: np.ndarray) -> StepResult:
        try:
            obs, reward, terminated, truncated, info = self._env.step(action)
        except Exception as e:  # the simulator raised: end the episode, keep serving
            return StepResult(0.0, 1.0, False, True, failure=f"physics: {e}")
        if getattr(self._env, "_did_see_sim_exception", False):
            return StepResult(0.0, 1.0, False, True, failure="physics: simulation unstable")
        self._obs = obs
        out = {}
        for k in self.spec.info_keys:
            v = info.get(k)
            if v is not None:
                out[k] = float(v)
        return StepResult(float(reward), 1.0, bool(terminated), bool(truncated), out)

    def state(self) -> np.ndarray:
        return np.asarray(self._obs, dtype=np.float32).ravel()

    def setup_render(self, gl, size, camera, fast=False):
        cam = resolve_camera(self._env.model, camera)
        self._renderer = MjRenderer(gl, self._env.model, size, cam, fast)

    def render(self) -> np.ndarray:
        return self._renderer.render(self._env.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.free()
            self._renderer = None
        self._env.close()


# ----------------------------------------------------------------------------------------------
# Gymnasium (any registered id; pixels from its own rgb_array render)


class GymEnv(EnvAdapter):
    uses_gl_context = False

    def __init__(self, env_id: str, render_size: int | None = None, camera: str = "") -> None:
        import gymnasium as gym

        self._gym = gym
        kwargs: dict[str, object] = {}
        if render_size is not None:
            kwargs["render_mode"] = "rgb_array"
        self._size = render_size
        self._env = None
        if render_size is not None:
            extra: dict[str, object] = {"width": render_size, "height": render_size}
            if camera:
                try:
                    extra["camera_id"] = int(camera)
                except ValueError:
                    extra["camera_name"] = camera
            try:
                self._env = gym.make(env_id, disable_env_checker=True, **kwargs, **extra)
            except TypeError:
                if camera:
                    raise TaskError(
                        "INVALID_ARGUMENT",
                        f"camera: gym/{env_id} takes no camera option; leave camera empty",
                    ) from None
            except ValueError as e:
                raise TaskError("INVALID_ARGUMENT", f"camera: {e}") from None
        if self._env is None:
            self._env = gym.make(env_id, disable_env_checker=True, **kwargs)
        env = self._env
        aspace = env.action_space
        dtype, shape = "float32", None
        if isinstance(aspace, gym.spaces.Box):
            low = np.broadcast_to(aspace.low, aspace.shape).astype(float).ravel().tolist()
            high = np.broadcast_to(aspace.high, aspace.shape).astype(float).ravel().tolist()
        elif isinstance(aspace, gym.spaces.Discrete):
            # A scalar in [start, start + n - 1].
            low, high = [float(aspace.start)], [float(aspace.start + aspace.n - 1)]
            dtype, shape = "int64", []
        elif isinstance(aspace, gym.spaces.MultiDiscrete):
            # Element i in [start[i], start[i] + nvec[i] - 1].
            start = np.broadcast_to(aspace.start, aspace.shape).astype(np.int64)
            low = start.astype(float).ravel().tolist()
            high = (start + aspace.nvec.astype(np.int64) - 1).astype(float).ravel().tolist()
            dtype, shape = "int64", [int(d) for d in aspace.shape]
        else:
            raise TaskError(
                "INVALID_ARGUMENT",
                f"task: gym/{env_id} has a {type(aspace).__name__} action space; "
                "supported: Box, Discrete, MultiDiscrete",
            )
        self._action_space = aspace
        self._action_shape = aspace.shape
        try:
            state_dim = int(gym.spaces.flatdim(env.observation_space))
        except Exception as e:
            raise TaskError(
                "INVALID_ARGUMENT", f"task: gym/{env_id} observation space is not flat: {e}"
            ) from None
        limit = env.spec.max_episode_steps if env.spec is not None else None
        self.spec = TaskSpec(
            name=f"gym/{env_id}",
            suite="gym",
            action_low=low,
            action_high=high,
            state_dim=state_dim,
            max_episode_env_steps=int(limit or 0),
            default_camera="",
            info_keys=[],
            action_dtype=dtype,
            action_shape=shape,
        )
        self._obs = None

    def reset(self, seed: int) -> None:
        self._obs, _ = self._env.reset(seed=seed)

    def step(self, action: np.ndarray) -> StepResult:
        space = self._action_space
        if isinstance(space, self._gym.spaces.Discrete):
            a = int(action[0])  # a Python int, as Gymnasium's own Discrete envs expect
        elif isinstance(space, self._gym.spaces.MultiDiscrete):  # integers of its dtype
            a = np.asarray(action).astype(space.dtype).reshape(self._action_shape)
        else:  # Box: the float32 action as sent
            a = action.reshape(self._action_shape)
        try:
            obs, reward, terminated, truncated, info = self._env.step(a)
        except Exception as e:
            return StepResult(0.0, 1.0, False, True, failure=f"physics: {e}")
        self._obs = obs
        out = {}
        for k, v in info.items():
            if isinstance(v, (bool, int, float, np.bool_, np.integer, np.floating)):
                out[str(k)] = float(v)
        return StepResult(
            float(reward), 0.0 if terminated else 1.0, bool(terminated), bool(truncated), out
        )

    def state(self) -> np.ndarray:
        flat = self._gym.spaces.flatten(self._env.observation_space, self._obs)
        return np.asarray(flat, dtype=np.float32).ravel()

    def setup_render(self, gl, size, camera, fast=False):  # its own renderer: `fast` unused
        self._size = size

    def render(self) -> np.ndarray:
        # Gymnasium's MuJoCo renderer makes its context current only at creation; make it
        # current before every frame so envs of one thread never draw into each other's buffers.
        renderer = getattr(self._env.unwrapped, "mujoco_renderer", None)
        viewer = getattr(renderer, "viewer", None)
        if viewer is not None:
            viewer.make_context_current()
        img = np.asarray(self._env.render())
        if img.ndim != 3 or img.shape[2] < 3:
            raise RuntimeError(f"render returned shape {img.shape}, expected HxWx3")
        img = _resize_nearest(img[:, :, :3].astype(np.uint8, copy=False), self._size)
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def close(self) -> None:
        self._env.close()


# The state size a Step-size check assumes for a task whose spec is not known yet.
UNKNOWN_STATE_DIM = 512


@dataclass(frozen=True)
class StepBound:
    """The largest Step response a session can send (every env ends an episode: two
    observations), as the server bounds it for its --max-message-bytes `limit`: `fixed` bytes
    plus `per_state` bytes per element of the task's state. `Registry.plan` checks it against
    the task's spec."""

    envs: int
    fixed: int
    per_state: int
    limit: int

    def check(self, spec: TaskSpec | None) -> None:
        """Raises RESOURCE_EXHAUSTED when the bound, at the spec's state size (or
        UNKNOWN_STATE_DIM without a spec), is over the limit."""
        worst = self.fixed + self.per_state * (spec.state_dim if spec else UNKNOWN_STATE_DIM)
        if worst > self.limit:
            raise TaskError(
                "RESOURCE_EXHAUSTED",
                f"num_envs: a Step response of {self.envs} envs could reach {worst} bytes, "
                f"over the server's --max-message-bytes {self.limit}; "
                "use fewer envs per session or a smaller image_size",
            )


# ----------------------------------------------------------------------------------------------
# The registry


@dataclass
class TaskEntry:
    name: str
    suite: str
    # (render_size or None, camera) -> adapter
    factory: Callable[[int | None, str], EnvAdapter]
    # () -> a lower bound of one env's memory, in bytes (see `Registry.env_floor`); None: 0
    floor: Callable[[], int] | None = None
    # () -> the task's spec, cheaper than making an env with `factory`; None: use `factory`
    spec_of: Callable[[], TaskSpec] | None = None


def mujoco_buffer_bytes(model, data) -> int:
    """Bytes of a MuJoCo model's and data's main buffers (`nbuffer`): allocated and written when
    they are made, and never shared between envs, so every env holds at least this much."""
    return int(model.nbuffer) + int(data.nbuffer)


def _dmc_floor(domain: str, task: str) -> int:
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    return mujoco_buffer_bytes(env.physics.model.ptr, env.physics.data.ptr)


def _metaworld_floor(name: str) -> int:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[name]()  # the model alone: no MT1 task, no renderer
    try:
        return mujoco_buffer_bytes(env.model, env.data)
    finally:
        env.close()


def _gym_floor(env_id: str) -> int:
    import gymnasium as gym

    env = gym.make(env_id, disable_env_checker=True)
    try:
        u = env.unwrapped
        model, data = getattr(u, "model", None), getattr(u, "data", None)
        if model is None or data is None or not hasattr(model, "nbuffer"):
            return 0  # not a MuJoCo env: no lower bound known
        return mujoco_buffer_bytes(model, data)
    finally:
        env.close()


class Registry:
    """Knows every task name; builds envs; caches task specs and measured env costs (bytes of
    resident memory per env, see budget.py) in memory and on disk."""

    def __init__(self, gym_ids: tuple[str, ...] = DEFAULT_GYM_IDS):
        from dm_control import suite
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self._entries: dict[str, TaskEntry] = {}
        # The whole suite: the benchmarking set plus the "extra" tasks (dog, quadruped, ...).
        for domain, task in suite.ALL_TASKS:
            self._add(f"dmc/{domain}_{task}", "dmc", self._dmc(domain, task),
                      functools.partial(_dmc_floor, domain, task))
        for name in sorted(ALL_V3_ENVIRONMENTS):
            self._add(f"metaworld/{name}", "metaworld", self._mw(name),
                      functools.partial(_metaworld_floor, name),
                      functools.partial(metaworld_bare_spec, name))
        self._add("synthetic/point_reach", "synthetic", lambda size, cam: PointReachEnv())
        self._gym_ids = tuple(gym_ids)
        for gid in self._gym_ids:
            self._add(f"gym/{gid}", "gym", self._gym(gid), functools.partial(_gym_floor, gid))
        self._specs: dict[str, TaskSpec] = {}
        # cost key (`cost_key`) -> (bytes per env, envs it was measured over)
        self._costs: dict[str, tuple[int, int]] = {}
        # task -> lower bound of one env's memory (bytes), see env_floor; kept in memory only
        self._floors: dict[str, int] = {}
        self._floor_lock = threading.Lock()  # one bare env built at a time
        # cost key -> held by the one open that measures it (see `plan`)
        self._measuring: dict[str, threading.Lock] = {}
        self._lock = threading.Lock()
        self._cache_path = _spec_cache_path()
        self._load_cache()

    @staticmethod
    def _dmc(domain, task):
        return lambda size, cam: DmcEnv(domain, task)

    @staticmethod
    def _mw(name):
        return lambda size, cam: MetaWorldEnv(name)

    @staticmethod
    def _gym(gid):
        return lambda size, cam: GymEnv(gid, size, cam)

    def _add(self, name: str, suite: str, factory, floor=None, spec_of=None) -> None:
        self._entries[name] = TaskEntry(name, suite, factory, floor, spec_of)

    def add_task(self, name: str, make_env: Callable[[int | None, str], EnvAdapter], *,
                 floor: Callable[[], int] | None = None,
                 spec: Callable[[], TaskSpec] | None = None) -> None:
        """Adds a task: the hook of a tasks module (`--tasks-module`, README "Your own tasks").

        `name` is `<suite>/<task>` and new to this registry; `make_env(render_size, camera)`
        returns a fresh `EnvAdapter` (`render_size` None for a state-only session, `camera`
        the session's camera string, "" for the task's default). Optional: `floor()`, a lower
        bound of one env's resident bytes (see `env_floor`), and `spec()`, the task's
        `TaskSpec` without building an env. Raises ValueError for a malformed or taken name."""
        suite, _, task = name.partition("/")
        if not suite or not task:
            raise ValueError(f"task name {name!r}: expected <suite>/<task>")
        if name in self._entries:
            raise ValueError(f"task name {name!r} is already registered")
        self._add(name, suite, make_env, floor, spec)

    def names(self) -> list[str]:
        return sorted(self._entries)

    def entry(self, name: str) -> TaskEntry:
        """Returns the task, or raises TaskError(NOT_FOUND) naming close matches."""
        if name in self._entries:
            return self._entries[name]
        if name.startswith("gym/") and len(name) > 4:
            gid = name[4:]
            import gymnasium as gym

            if gid in gym.registry:
                entry = TaskEntry(name, "gym", self._gym(gid), functools.partial(_gym_floor, gid))
                return entry
            close = difflib.get_close_matches(gid, list(gym.registry), n=3, cutoff=0.6)
            close = [f"gym/{c}" for c in close]
        else:
            close = difflib.get_close_matches(name, self.names(), n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise TaskError(
            "NOT_FOUND",
            f"task: unknown task {name!r}{hint} (ListTasks lists them: dmc/<domain>_<task>, "
            "metaworld/<name>-v3, gym/<registered Gymnasium id>, synthetic/point_reach)",
        )

    def spec(self, name: str) -> TaskSpec:
        with self._lock:
            if name in self._specs:
                return self._specs[name]
        entry = self.entry(name)
        if entry.spec_of is not None:
            spec = entry.spec_of()
        else:
            env = entry.factory(None, "")
            try:
                spec = env.spec
            finally:
                env.close()
        with self._lock:
            self._specs[name] = spec
            self._save_cache()
        return spec

    def known_spec(self, name: str) -> TaskSpec | None:
        """The spec if already known (no env is built)."""
        with self._lock:
            return self._specs.get(name)

    def remember(self, spec: TaskSpec) -> None:
        with self._lock:
            if spec.name not in self._specs:
                self._specs[spec.name] = spec
                self._save_cache()

    @staticmethod
    def cost_key(name: str, pixels: bool, fast: bool = False) -> str:
        """The key of a task's measured cost: costs are kept per observation kind, and for
        pixels per render quality (FAST frames have no shadow maps or multisample buffers)."""
        return f"{name}|{('pixels-fast' if fast else 'pixels') if pixels else 'state'}"

    def env_floor(self, name: str) -> int:
        """A lower bound of the memory one env of the task holds, in bytes, for admitting a
        task whose cost is not measured yet: the MuJoCo model and data buffers of one bare env
        (the model alone: for Meta-World no MT1 task, for every suite no renderer), which every
        env of the task has its own copy of. Renderers, frames and the simulator's other
        allocations come on top, so the measured cost is larger (about 190 vs 23 MiB for a
        Meta-World env with pixels here). Built once per task and process, one at a time; 0
        for tasks without a MuJoCo model or whose bare env fails (the real build reports it)."""
        with self._lock:
            if name in self._floors:
                return self._floors[name]
        entry = self.entry(name)
        if entry.floor is None:
            return 0
        with self._floor_lock:
            with self._lock:
                if name in self._floors:
                    return self._floors[name]
            try:
                floor = max(0, int(entry.floor()))
            except Exception as e:
                log.warning("lower bound of %s's memory per env: %s: %s", name,
                            type(e).__name__, e)
                floor = 0
            with self._lock:
                self._floors[name] = floor
            return floor

    def plan(self, name: str, opts, frames: int, step: StepBound, wait_s: float,
             building: Callable[[], AbstractContextManager] = contextlib.nullcontext) -> Plan:
        """The whole plan of an OpenSession of the task for the budget to admit, from the
        session's options `opts` (session.Options: its envs, pixels or state, render quality):
        the task's entry (NOT_FOUND naming close matches), the Step-size check `step` on the
        task's spec if known (RESOURCE_EXHAUSTED), and the cost per env (`frames`: bytes per
        env beyond the measured cost): the task's measured cost times COST_MARGIN, or, not
        measured yet, the larger of FLOOR_ENV_BYTES and its lower bound (`env_floor`, built
        under `building()`). An unmeasured task is measured by one open at a time: the plan
        holds `measuring` until its build records the cost (the caller releases it when the
        open fails first); another open of it waits up to `wait_s` seconds for that, then is
        refused (UNAVAILABLE) or planned on the measured cost."""
        entry = self.entry(name)
        step.check(self.known_spec(name))
        envs, pixels, fast = opts.num_envs, opts.pixels, opts.fast_render
        key = self.cost_key(name, pixels, fast)
        known = self.env_cost(name, pixels, fast)
        measuring = None
        if known is None:
            with self._lock:
                lock = self._measuring.setdefault(key, threading.Lock())
            if not lock.acquire(timeout=wait_s):
                raise TaskError("UNAVAILABLE", f"task: another session of {name} is being built "
                                "to measure its memory per env; try again")
            known = self.env_cost(name, pixels, fast)
            if known is None:
                measuring = lock
            else:
                lock.release()
        if known is not None:
            return Plan(name, envs, key, int(known[0] * COST_MARGIN), MEASURED, frames,
                        entry=entry)
        plan = Plan(name, envs, key, FLOOR_ENV_BYTES, UNKNOWN, frames, measuring=measuring,
                    entry=entry)
        try:
            with building():
                floor = self.env_floor(name)
        except BaseException:
            lock.release()
            raise
        if floor > plan.per_env:
            plan.per_env, plan.basis = floor, LOWER_BOUND
        return plan

    def env_cost(self, name: str, pixels: bool, fast: bool = False) -> tuple[int, int] | None:
        """(bytes per env, envs measured over) of the task, or None if never measured."""
        with self._lock:
            return self._costs.get(self.cost_key(name, pixels, fast))

    def record_cost(self, name: str, pixels: bool, per_env: int, measured_over: int,
                    fast: bool = False) -> None:
        """Keeps the larger of the known and the new cost (an allocator that reuses freed memory
        makes a build look cheaper than it is; the budget errs on the safe side). A cost
        measured over 0 envs (a 1-env build, imports included) is provisional: any real
        measurement replaces it."""
        key = self.cost_key(name, pixels, fast)
        new = (int(per_env), int(measured_over))
        with self._lock:
            old = self._costs.get(key)
            if old is not None:
                if measured_over == 0:
                    return
                if old[1] > 0:
                    new = (max(old[0], new[0]), max(old[1], new[1]))
            if new == old:
                return
            self._costs[key] = new
            self._save_cache()

    def _load_cache(self) -> None:
        if self._cache_path is None or not self._cache_path.is_file():
            return
        try:
            data = json.loads(self._cache_path.read_text())
            self._specs = {k: TaskSpec(**v) for k, v in data["specs"].items()}
            self._costs = {k: (int(v[0]), int(v[1])) for k, v in data["costs"].items()}
        except (OSError, ValueError, TypeError, KeyError, IndexError):
            self._specs, self._costs = {}, {}

    def _save_cache(self) -> None:
        if self._cache_path is None:
            return
        try:
            self._cache_path.parent.mkdir(parents=True, exist_ok=True)
            tmp = self._cache_path.with_suffix(f".{os.getpid()}.tmp")
            data = {"specs": {k: asdict(v) for k, v in self._specs.items()},
                    "costs": {k: list(v) for k, v in self._costs.items()}}
            tmp.write_text(json.dumps(data))
            os.replace(tmp, self._cache_path)
        except OSError:
            pass


def _spec_cache_path() -> Path | None:
    """A per-version cache file of task specs (building 80 envs to list them is slow) and of
    the measured memory per env of each task."""
    if os.environ.get("CP3ER_SPEC_CACHE") == "0":
        return None
    try:
        from importlib.metadata import version

        tag = "-".join(version(p) for p in ("dm-control", "metaworld", "gymnasium", "mujoco"))
    except Exception:
        return None
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return cache / "cp3er-env-server" / f"task-specs-{tag}-v3.json"
