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
"""

from __future__ import annotations

import time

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

    def setup_render(self, gl, size, camera):
        self._size = size

    def render(self) -> np.ndarray:
        v = int((self._x[0] + 1) * 127)
        return np.full((3, self._size, self._size), v, np.uint8)


class SlowOpenEnv(DmcEnv):
    def __init__(self) -> None:
        time.sleep(SLOW_BUILD_S)
        super().__init__("cartpole", "balance", name="test/slow_open")


TEST_TASKS = {
    "test/unstable": lambda size, cam: UnstableEnv(),
    "test/faulty": lambda size, cam: FaultyEnv(),
    "test/hog": lambda size, cam: HogEnv(),
    "test/slow_open": lambda size, cam: SlowOpenEnv(),
}
