"""What one task is made of: its spec (`TaskSpec`), one simulator instance (`EnvAdapter`) and
the outcome of one of its steps (`StepResult`). Every suite's adapter (tasks.py, synthetic.py)
and a tasks module's own tasks (`--tasks-module`, README "Your own tasks") implement
`EnvAdapter`; frame stacking, action repeat, time limits and autoreset live above it, in
`session.py`, so they are the same for every task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .render import ThreadGLContext


class TaskError(Exception):
    """A task cannot be opened as asked; `code` is a grpc.StatusCode name."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass
class StepResult:
    reward: float
    discount: float
    terminated: bool
    truncated: bool
    info: dict[str, float] = field(default_factory=dict)
    # Set when the simulator failed; the env must be reset before it is stepped again.
    failure: str | None = None


@dataclass
class TaskSpec:
    """What ListTasks reports about a task (computed once from a real env, then cached)."""

    name: str
    suite: str
    action_low: list[float]
    action_high: list[float]
    state_dim: int
    max_episode_env_steps: int
    default_camera: str
    info_keys: list[str]
    # "float32" (continuous actions) or "int64" (Gymnasium Discrete / MultiDiscrete: integer
    # actions, every integer of [action_low[i], action_high[i]] allowed).
    action_dtype: str = "float32"
    # The action's shape; None means [len(action_low)]. Discrete: [] (a scalar);
    # MultiDiscrete: the shape of its nvec.
    action_shape: list[int] | None = None

    @property
    def integer_actions(self) -> bool:
        return self.action_dtype == "int64"

    def action_shape_list(self) -> list[int]:
        return list(self.action_shape) if self.action_shape is not None else [len(self.action_low)]


class EnvAdapter:
    """One simulator instance. All methods run on the owning session's worker thread.

    `reset(seed)` starts an episode; `step(action)` advances one env step (the action as a
    float32 array of the spec's shape, or int64 for integer actions) and returns a
    `StepResult`; `state()` is the proprioceptive state (float32, `spec.state_dim` values);
    `setup_render(gl, size, camera, fast)` is called once before the first `render()` of a
    pixel session, which returns the frame as [3, size, size] uint8. Set `uses_gl_context =
    False` when `render` draws without the session's GL context (NumPy, Gymnasium's own
    renderer)."""

    spec: TaskSpec

    def reset(self, seed: int) -> None:
        raise NotImplementedError

    def step(self, action: np.ndarray) -> StepResult:
        raise NotImplementedError

    def state(self) -> np.ndarray:
        raise NotImplementedError

    def setup_render(self, gl: ThreadGLContext | None, size: int, camera: str,
                     fast: bool = False) -> None:
        raise NotImplementedError

    def render(self) -> np.ndarray:
        """The current frame, [3, size, size] uint8."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    uses_gl_context = True
