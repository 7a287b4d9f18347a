"""Synthetic tasks drawn with NumPy: pixel control whose reward depends on one visible feature.

`synthetic/point_reach`: a point in the square [-1, 1]^2 moves by `STEP * action` per env step
(clipped to the square); the reward is exp(-4 |p|^2), largest at the centre. The image shows the
point as a red disk and the centre as a grey cross on a black background, so a policy learned
from pixels must find the point in the image; the state is the point's position (2 floats).

It costs microseconds per frame (no MuJoCo, no GL), so the pixel path of a learner (encoder,
augmentation, frame stack, replay) can be tested end to end in minutes on a CPU. Uniform random
actions return about 0.19 per env step (the mean of exp(-4 |p|^2) over the square); a policy
that walks to the centre and stays gets close to 1.
"""

from __future__ import annotations

import numpy as np

from .adapter import EnvAdapter, StepResult, TaskSpec

# Distance moved per env step at |action| = 1.
STEP = 0.1
# Env steps per episode.
EPISODE_ENV_STEPS = 100


def point_reach_reward(p: np.ndarray) -> float:
    """exp(-4 |p|^2): 1 at the centre, 0.018 at a side's midpoint, 3e-4 in a corner."""
    return float(np.exp(-4.0 * float(np.dot(p, p))))


class PointReachEnv(EnvAdapter):
    """The `synthetic/point_reach` task (see the module doc)."""

    uses_gl_context = False

    def __init__(self, name: str = "synthetic/point_reach") -> None:
        self.spec = TaskSpec(
            name=name,
            suite="synthetic",
            action_low=[-1.0, -1.0],
            action_high=[1.0, 1.0],
            state_dim=2,
            max_episode_env_steps=EPISODE_ENV_STEPS,
            default_camera="0",
            info_keys=[],
        )
        self._p = np.zeros(2, dtype=np.float64)
        self._size = 84
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)
        self._p = self._rng.uniform(-1.0, 1.0, size=2)

    def step(self, action: np.ndarray) -> StepResult:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        self._p = np.clip(self._p + STEP * a, -1.0, 1.0)
        return StepResult(point_reach_reward(self._p), 1.0, False, False)

    def state(self) -> np.ndarray:
        return self._p.astype(np.float32)

    def setup_render(self, gl, size, camera, fast=False) -> None:  # no MuJoCo: `fast` unused
        self._size = int(size)

    def render(self) -> np.ndarray:
        return draw_point_reach(self._p, self._size)


def pixel_of(v: float, size: int) -> float:
    """Image coordinate (0 .. size-1, continuous) of a square coordinate in [-1, 1]."""
    return (v + 1.0) * 0.5 * (size - 1)


def draw_point_reach(p: np.ndarray, size: int) -> np.ndarray:
    """The frame [3, size, size] uint8: grey centre cross, red disk at p (x right, y down)."""
    img = np.zeros((3, size, size), dtype=np.uint8)
    c = size // 2
    arm = max(1, size // 16)
    img[:, c, c - arm : c + arm + 1] = 96
    img[:, c - arm : c + arm + 1, c] = 96
    radius = max(1.5, size / 14)
    x, y = pixel_of(float(p[0]), size), pixel_of(float(p[1]), size)
    rows, cols = np.ogrid[:size, :size]
    disk = (rows - y) ** 2 + (cols - x) ** 2 <= radius * radius
    img[0][disk] = 255
    img[1][disk] = 32
    img[2][disk] = 32
    return img
