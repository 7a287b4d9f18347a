"""``RemoteEnv``: one environment of a server session, as a ``gymnasium.Env``."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from . import spaces as _spaces
from .client import (
    Observation,
    SessionOptions,
    Timestep,
    connect_session,
    observation_kind,
    pb,
)

#: ``metadata["render_fps"]`` when not given: the proto does not carry the control timestep.
DEFAULT_RENDER_FPS = 30


def observation_names(observations: str | int) -> tuple[str, ...]:
    kind = observation_kind(observations)
    return {
        pb.OBSERVATION_KIND_PIXELS: ("pixels",),
        pb.OBSERVATION_KIND_STATE: ("state",),
        pb.OBSERVATION_KIND_PIXELS_AND_STATE: ("pixels", "state"),
    }[kind]


def session_kind(names: tuple[str, ...], render_mode: str | None) -> str:
    """What to ask the server for: rendering needs pixels even when only state is observed."""
    if render_mode == "rgb_array" and "pixels" not in names:
        return "pixels_and_state"
    return "pixels_and_state" if len(names) == 2 else names[0]


def to_obs(observation: Observation, names: tuple[str, ...]) -> Any:
    """The Gymnasium observation: an array, or a dict of arrays when both kinds are observed."""
    if len(names) == 1:
        return getattr(observation, names[0])
    return {name: getattr(observation, name) for name in names}


def to_info(ts: Timestep) -> dict[str, Any]:
    """The task's info (e.g. Meta-World ``success``), plus ``truncation_reason`` when set."""
    info: dict[str, Any] = dict(ts.info)
    if ts.truncation_reason:
        info["truncation_reason"] = ts.truncation_reason
    return info


def latest_frame(observation: Observation | None) -> np.ndarray | None:
    """The newest frame of a stack as an H x W x 3 RGB uint8 array."""
    if observation is None or observation.pixels is None:
        return None
    return np.ascontiguousarray(observation.pixels[-3:].transpose(1, 2, 0))


class RemoteEnv(gym.Env[Any, np.ndarray]):
    """One environment served by a cp3er env server, with Gymnasium's API.

    Args:
        address: ``host:port`` of the server (default: ``$CP3ER_ENV_ADDRESS``).
        task: a server task, e.g. ``"dmc/cheetah_run"``, ``"metaworld/hammer-v3"``,
            ``"gym/Hopper-v5"``.
        options: the session's :class:`~cp3er_client.SessionOptions` (observations, frame
            stack, action repeat, image size, camera, seed, timeout, credentials, ...); each of
            its fields may be given as a keyword argument instead, e.g. ``observations="state"``.
        render_mode: ``None`` or ``"rgb_array"`` (the newest frame of the last observation).
        render_fps: ``metadata["render_fps"]``.

    Episodes end by the server's rules (its time limit is ``max_episode_steps`` agent steps). The
    server resets an env as its episode ends; a following ``reset()`` without a seed returns that
    new episode's first observation without another call. Server errors raise
    :class:`~cp3er_client.errors.RemoteError` subclasses (``InvalidArgumentError`` for an action
    outside the bounds, ...).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": DEFAULT_RENDER_FPS}

    def __init__(
        self,
        address: str | None = None,
        task: str = "",
        *,
        options: SessionOptions | None = None,
        render_mode: str | None = None,
        render_fps: float | None = None,
        **fields: Any,
    ) -> None:
        opts = SessionOptions.merged(options, fields, "RemoteEnv.__init__")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if not task:
            raise ValueError("RemoteEnv needs a task, e.g. task='dmc/cheetah_run'")
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": render_fps or DEFAULT_RENDER_FPS}
        self.options = opts
        self._names = observation_names(opts.observations)
        self._client, self.session = connect_session(
            address, task, opts, num_envs=1,
            observations=session_kind(self._names, render_mode))
        self.task: str = self.session.task.name
        self.task_info = self.session.task
        self.max_episode_steps: int = self.session.max_episode_steps
        self.observation_space = _spaces.observation_space(self.session.specs, self._names)
        self.action_space = _spaces.action_space(self.session.action_spec)
        self._last: Observation | None = None
        self._pending_reset: Timestep | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Starts an episode; ``seed`` restarts the env's seed stream (same seed, same episode)."""
        super().reset(seed=seed)
        if options:
            raise ValueError(f"RemoteEnv.reset takes no options, got {sorted(options)}")
        pending, self._pending_reset = self._pending_reset, None
        if seed is None and pending is not None and pending.reset_observation is not None:
            # The server reset this env when its episode ended, from the env's seed stream.
            self._last = pending.reset_observation
            return to_obs(self._last, self._names), {}
        (ts,) = self.session.reset(seeds=() if seed is None else (seed,))
        self._last = ts.observation
        return to_obs(ts.observation, self._names), to_info(ts)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        (ts,) = self.session.step(np.asarray(action))
        self._last = ts.observation
        self._pending_reset = ts if ts.reset_observation is not None else None
        return (
            to_obs(ts.observation, self._names),
            ts.reward,
            ts.terminated,
            ts.truncated,
            to_info(ts),
        )

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        """The newest frame of the last observation (H x W x 3 uint8), with render_mode
        "rgb_array"; None otherwise or before the first reset."""
        if self.render_mode != "rgb_array":
            return None
        return latest_frame(self._last)

    def close(self) -> None:
        """Closes the session and the channel; closing again does nothing."""
        session = getattr(self, "session", None)
        if session is not None:
            session.close()
        client = getattr(self, "_client", None)
        if client is not None:
            client.close()
        super().close()
