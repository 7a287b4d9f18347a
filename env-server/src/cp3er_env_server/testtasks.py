"""Tasks that fail on purpose, for the tests only: registered by `--test-tasks` and nowhere else.

Every one is DMC cartpole_balance with one fault, chosen by the episode's seed so that a test
picks which env fails (Reset with explicit seeds) and when:

* `test/unstable`: an episode with an odd seed puts NaN into the physics at env step 5 (the
  simulator's own failure path: truncated, `physics: ...`).
* `test/faulty`: an episode seeded `FAULT_BASE + kind * 100 + at` (0 <= at < 100) raises
  `InjectedError` in `step` (kind 1), `render` (kind 2) or `state` (kind 3) at env step `at`;
  kind 4 ends the episode (time limit) at env step `at` and then raises in the autoreset's
  `reset`; kind 5 makes every env step from `at` on take SLOW_STEP_S seconds. Any other seed
  gives a normal episode.
* `test/hog`: no simulator; each env holds HOG_BYTES of touched memory (a cheap, large env for
  the memory budget's tests).
* `test/slow_open`: building an env takes SLOW_BUILD_S seconds (an OpenSession that outlives
  its caller's deadline).

`--test-tasks` also registers two Gymnasium ids with integer actions, opened as `gym/<id>`
through the same Gymnasium adapter as every `gym/...` task (Gymnasium ships no MultiDiscrete
env): `Cp3erTestMultiDiscrete-v0` (`MultiDiscrete([3, 4], start=[1, -2])`, int32) and
`Cp3erTestDiscreteStart-v0` (`Discrete(3, start=-1)`). Each raises unless its action is in its
space with the space's own type, and its state echoes the last action it got (then the step
count), so a test sees exactly what reached the env.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np

from .tasks import DmcEnv, EnvAdapter, StepResult, TaskSpec

FAULT_BASE = 7_000_000
SLOW_STEP_S = 2.0
SLOW_BUILD_S = 1.5
HOG_BYTES = 32 << 20


class InjectedError(RuntimeError):
    """The exception the test tasks raise."""


class UnstableEnv(DmcEnv):
    def __init__(self) -> None:
        super().__init__("cartpole", "balance", name="test/unstable")
        self._t = 0
        self._inject = False

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._t = 0
        self._inject = seed % 2 == 1

    def step(self, action: np.ndarray) -> StepResult:
        self._t += 1
        if self._inject and self._t == 5:
            self._env.physics.data.qpos[:] = np.nan
        return super().step(action)


class FaultyEnv(DmcEnv):
    def __init__(self) -> None:
        super().__init__("cartpole", "balance", name="test/faulty")
        self._t = 0
        self._kind = 0
        self._at = 0
        self._reset_fault = False

    def reset(self, seed: int) -> None:
        if self._reset_fault:
            self._reset_fault = False
            raise InjectedError("injected fault in reset")
        super().reset(seed)
        self._t = 0
        code = seed - FAULT_BASE
        self._kind, self._at = (code // 100, code % 100) if 0 <= code < 1000 else (0, 0)

    def _due(self, kind: int) -> bool:
        return self._kind == kind and self._t == self._at

    def step(self, action: np.ndarray) -> StepResult:
        self._t += 1
        if self._due(1):
            raise InjectedError(f"injected fault in step at env step {self._t}")
        if self._kind == 5 and self._t >= self._at:
            time.sleep(SLOW_STEP_S)
        r = super().step(action)
        if self._due(4):
            self._reset_fault = True
            return StepResult(r.reward, r.discount, False, True, r.info)
        return r

    def state(self) -> np.ndarray:
        if self._due(3):
            raise InjectedError(f"injected fault in state at env step {self._t}")
        return super().state()

    def render(self) -> np.ndarray:
        if self._due(2):
            raise InjectedError(f"injected fault in render at env step {self._t}")
        return super().render()


class HogEnv(EnvAdapter):
    """No simulator: a 4-dim state that follows the action, and HOG_BYTES of resident ballast.
    Cheap to build and step, large in memory."""

    uses_gl_context = False

    def __init__(self) -> None:
        self.spec = TaskSpec(name="test/hog", suite="test", action_low=[-1.0],
                             action_high=[1.0], state_dim=4, max_episode_env_steps=100,
                             default_camera="", info_keys=[])
        self._ballast = np.ones(HOG_BYTES, dtype=np.uint8)  # touched: resident
        self._x = np.zeros(4, np.float32)
        self._size = 16

    def reset(self, seed: int) -> None:
        self._x = np.random.default_rng(seed).uniform(-1, 1, 4).astype(np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        self._x = np.roll(self._x, 1)
        self._x[0] = float(action[0])
        return StepResult(float(-abs(self._x).sum()), 1.0, False, False)

    def state(self) -> np.ndarray:
        return self._x.copy()

    def setup_render(self, gl, size, camera, fast=False):
        self._size = size

    def render(self) -> np.ndarray:
        v = int((self._x[0] + 1) * 127)
        return np.full((3, self._size, self._size), v, np.uint8)


class SlowOpenEnv(DmcEnv):
    def __init__(self) -> None:
        time.sleep(SLOW_BUILD_S)
        super().__init__("cartpole", "balance", name="test/slow_open")


class IntActionEchoEnv(gym.Env):
    """A Gymnasium env whose state is [last action..., steps]; it raises on an action outside
    its space or not of the space's own type (a Python int for Discrete, an array of its dtype
    for MultiDiscrete)."""

    metadata: dict = {"render_modes": ["rgb_array"]}

    def __init__(self, space: str = "multi", render_mode: str | None = None, **_: object):
        self.action_space: gym.spaces.Space
        if space == "multi":
            self.action_space = gym.spaces.MultiDiscrete([3, 4], start=[1, -2], dtype=np.int32)
        else:
            self.action_space = gym.spaces.Discrete(3, start=-1)
        dim = int(np.prod(self.action_space.shape, dtype=np.int64))
        self.observation_space = gym.spaces.Box(-10, 1000, (dim + 1,), np.float32)
        self.render_mode = render_mode
        self._obs = np.zeros(dim + 1, np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._obs[:] = 0
        return self._obs.copy(), {}

    def step(self, action):
        if isinstance(self.action_space, gym.spaces.Discrete):
            ok_type = type(action) is int
        else:
            ok_type = isinstance(action, np.ndarray) and action.dtype == self.action_space.dtype
        if not ok_type or not self.action_space.contains(action):
            raise TypeError(f"action {action!r} ({type(action).__name__}) is not an element "
                            f"of {self.action_space} of its own type")
        self._obs[:-1] = np.asarray(action, np.float32).ravel()
        self._obs[-1] += 1
        return self._obs.copy(), 1.0, False, False, {}

    def render(self):
        return np.zeros((16, 16, 3), np.uint8)


GYM_TEST_IDS = {
    "Cp3erTestMultiDiscrete-v0": {"space": "multi"},
    "Cp3erTestDiscreteStart-v0": {"space": "discrete"},
}


def register_gym_test_ids() -> None:
    """Registers GYM_TEST_IDS with Gymnasium (once per process)."""
    import gymnasium as gym

    for gid, kwargs in GYM_TEST_IDS.items():
        if gid not in gym.registry:
            gym.register(gid, entry_point=IntActionEchoEnv, kwargs=kwargs, max_episode_steps=50)


TEST_TASKS = {
    "test/unstable": lambda size, cam: UnstableEnv(),
    "test/faulty": lambda size, cam: FaultyEnv(),
    "test/hog": lambda size, cam: HogEnv(),
    "test/slow_open": lambda size, cam: SlowOpenEnv(),
}
