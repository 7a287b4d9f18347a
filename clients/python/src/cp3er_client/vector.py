"""``RemoteVectorEnv``: the ``num_envs`` envs of one server session, as a Gymnasium VectorEnv."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import spaces as _spaces
from .client import Observation, SessionOptions, Timestep, connect_session
from .env import DEFAULT_RENDER_FPS, latest_frame, observation_names, session_kind, to_info, to_obs


def parse_autoreset_mode(value: AutoresetMode | str) -> AutoresetMode:
    """An ``AutoresetMode`` from itself, its value (``"NextStep"``) or name (``"next_step"``)."""
    if isinstance(value, AutoresetMode):
        return value
    for mode in AutoresetMode:
        if isinstance(value, str) and value.lower() in (mode.value.lower(), mode.name.lower()):
            return mode
    allowed = ", ".join(f"{m.name} ({m.value!r})" for m in AutoresetMode)
    raise ValueError(f"autoreset_mode must be one of {allowed}, got {value!r}")


class RemoteVectorEnv(VectorEnv[Any, np.ndarray, np.ndarray]):
    """``num_envs`` environments of one task in one server session, stepped in one call.

    ``autoreset_mode`` (declared in ``metadata["autoreset_mode"]``) is one of Gymnasium's:

    * ``AutoresetMode.NEXT_STEP`` (the default, as Gymnasium's own vector envs): the step that
      ends env ``i``'s episode returns its last observation and info; the next ``step()`` ignores
      env ``i``'s action and returns the new episode's first observation, reward 0, not
      terminated nor truncated.
    * ``AutoresetMode.SAME_STEP``: the step that ends the episode already returns the next
      episode's first observation, and ``info["final_obs"][i]`` / ``info["final_info"]`` (masks
      ``info["_final_obs"]``, ``info["_final_info"]``) hold the ended episode's last observation
      and info. No action is ignored.
    * ``AutoresetMode.DISABLED``: the step that ends the episode returns its last observation;
      ``reset(options={"reset_mask": mask})`` must start the ended envs again before the next
      ``step()`` (which otherwise raises ``gymnasium.error.ResetNeeded``).

    The server resets an env as its episode ends (its new first observation comes with the last
    timestep), so no mode costs an extra call: NEXT_STEP and DISABLED hold that observation
    until the next step or reset, and NEXT_STEP steps only the other envs on the server. In all
    three modes the episodes are those of Gymnasium's ``SyncVectorEnv`` over ``RemoteEnv`` with
    the same seeds and actions.

    Arguments are those of :class:`~cp3er_client.RemoteEnv` (``options``, a
    :class:`~cp3er_client.SessionOptions`, or its fields as keyword arguments), plus
    ``num_envs`` (1..256) and ``autoreset_mode`` (an ``AutoresetMode`` or its value or name,
    e.g. ``"SameStep"`` or ``"same_step"``).
    """

    metadata: dict[str, Any] = {
        "render_modes": ["rgb_array"],
        "render_fps": DEFAULT_RENDER_FPS,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        address: str | None = None,
        task: str = "",
        num_envs: int = 1,
        *,
        options: SessionOptions | None = None,
        render_mode: str | None = None,
        render_fps: float | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **fields: Any,
    ) -> None:
        opts = SessionOptions.merged(options, fields, "RemoteVectorEnv.__init__")
        if not task:
            raise ValueError("RemoteVectorEnv needs a task, e.g. task='dmc/cheetah_run'")
        self.autoreset_mode = parse_autoreset_mode(autoreset_mode)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.metadata = {
            **type(self).metadata,
            "render_fps": render_fps or DEFAULT_RENDER_FPS,
            "autoreset_mode": self.autoreset_mode,
        }
        self.options = opts
        self._names = observation_names(opts.observations)
        self._client, self.session = connect_session(
            address, task, opts, num_envs=num_envs,
            observations=session_kind(self._names, render_mode))
        self.num_envs = self.session.num_envs
        self.task: str = self.session.task.name
        self.task_info = self.session.task
        self.max_episode_steps: int = self.session.max_episode_steps
        self.single_observation_space = _spaces.observation_space(self.session.specs, self._names)
        self.single_action_space = _spaces.action_space(self.session.action_spec)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._last: list[Observation | None] = [None] * self.num_envs
        # The first observation of the episode the server started when env i's ended, not yet
        # returned (NEXT_STEP: until the next step; DISABLED: until a reset of env i).
        self._pending: list[Observation | None] = [None] * self.num_envs

    def reset(
        self,
        *,
        seed: int | Sequence[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ) -> tuple[Any, dict[str, Any]]:
        """Resets all envs, or those of ``options["reset_mask"]`` (a bool array).

        ``seed``: None (each env draws from its seed stream), an int (env i gets seed + i), or
        one seed or None per env. Envs left out by the mask keep their last observation.
        """
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(
                f"RemoteVectorEnv.reset takes only 'reset_mask', got {sorted(options)}"
            )
        if isinstance(seed, int) or seed is None:
            super().reset(seed=seed)
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
        if mask is None:
            chosen = list(range(self.num_envs))
        else:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise ValueError(f"reset_mask must be a bool array of shape ({self.num_envs},)")
            chosen = [int(i) for i in np.flatnonzero(mask)]
            if not chosen:
                raise ValueError("reset_mask must have at least one True value")
        # An unseeded reset of an env that the server already reset (its episode ended) starts
        # that episode without a call, as RemoteEnv.reset() does.
        started = [i for i in chosen if seeds[i] is None and self._pending[i] is not None]
        seeded = [i for i in chosen if seeds[i] is not None]
        unseeded = [i for i in chosen if seeds[i] is None and i not in started]
        timesteps: list[Timestep] = []
        if seeded:
            timesteps += self.session.reset(self._ids(seeded), [seeds[i] for i in seeded])  # type: ignore[misc]
        if unseeded:
            timesteps += self.session.reset(self._ids(unseeded))
        for i in started:
            self._last[i] = self._pending[i]
        for i in chosen:
            self._pending[i] = None
        infos: dict[str, Any] = {}
        for ts in sorted(timesteps, key=lambda t: t.env_id):
            self._last[ts.env_id] = ts.observation
            infos = self._add_info(infos, to_info(ts), ts.env_id)
        return self._batch(), infos

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        if not self.session.integer_actions:
            actions = actions.astype(np.float32, copy=False)
        if actions.shape[:1] != (self.num_envs,):
            raise ValueError(
                f"actions must have shape ({self.num_envs}, ...) (one row per env), "
                f"got {actions.shape}"
            )
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminations = np.zeros(self.num_envs, dtype=np.bool_)
        truncations = np.zeros(self.num_envs, dtype=np.bool_)
        infos: dict[str, Any] = {}
        waiting = [i for i in range(self.num_envs) if self._pending[i] is not None]
        if waiting and self.autoreset_mode == AutoresetMode.DISABLED:
            raise gym.error.ResetNeeded(
                f"envs {waiting} ended their episodes: with autoreset_mode DISABLED, reset them "
                "(reset(options={'reset_mask': mask})) before stepping"
            )
        if any(obs is None for obs in self._last):
            raise gym.error.ResetNeeded("reset the vector env before stepping it")
        # NEXT_STEP: an env whose episode ended last step starts its next one now, and its
        # action is ignored (the server has already reset it); the others are stepped.
        stepped = [i for i in range(self.num_envs) if self._pending[i] is None]
        for i in waiting:
            self._last[i], self._pending[i] = self._pending[i], None
        timesteps = self.session.step(actions[stepped], self._ids(stepped)) if stepped else []
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        for ts in timesteps:
            i = ts.env_id
            rewards[i], terminations[i], truncations[i] = ts.reward, ts.terminated, ts.truncated
            info = to_info(ts)
            self._last[i] = ts.observation
            if ts.reset_observation is not None:
                if same_step:
                    final = {"final_obs": to_obs(ts.observation, self._names), "final_info": info}
                    infos = self._add_info(infos, final, i)
                    self._last[i] = ts.reset_observation
                    continue
                self._pending[i] = ts.reset_observation
            infos = self._add_info(infos, info, i)
        return self._batch(), rewards, terminations, truncations, infos

    def render(self) -> tuple[np.ndarray, ...] | None:
        """The newest frame of each env (H x W x 3 uint8) with render_mode "rgb_array"."""
        if self.render_mode != "rgb_array":
            return None
        if any(obs is None for obs in self._last):
            return None
        return tuple(latest_frame(obs) for obs in self._last)  # type: ignore[misc]

    def __enter__(self) -> RemoteVectorEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close_extras(self, **kwargs: Any) -> None:
        session = getattr(self, "session", None)
        if session is not None:
            session.close()
        client = getattr(self, "_client", None)
        if client is not None:
            client.close()

    def _ids(self, ids: list[int]) -> list[int]:
        # An empty env_ids list means "all envs" on the wire, so send it only for all of them.
        return [] if ids == list(range(self.num_envs)) else ids

    def _batch(self) -> Any:
        if any(obs is None for obs in self._last):
            raise gym.error.ResetNeeded("reset the vector env before stepping it")
        observations: list[Observation] = self._last  # type: ignore[assignment]
        batched = {
            name: np.stack([getattr(obs, name) for obs in observations]) for name in self._names
        }
        return batched[self._names[0]] if len(self._names) == 1 else batched
