"""``RemoteDmEnv``: one environment of a server session, as a ``dm_env.Environment``.

Needs the ``dm-env`` package (``pip install 'cp3er-client[dm]'``; dm_control brings it too).
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs
from gymnasium import spaces as gym_spaces

from . import spaces as _spaces
from .client import Observation, SessionOptions, Timestep, connect_session, pb
from .env import observation_names, to_obs


def _spec(spec: Any) -> specs.Array:
    """A TensorSpec as a dm_env spec: a BoundedArray where the server gives bounds (with the
    float32 rounding of the Gymnasium Box, so every value in it is within the server's). Integer
    actions: a ``DiscreteArray`` (int64) for a scalar in [0, n - 1] (Gymnasium ``Discrete(n)``),
    an int64 ``BoundedArray`` otherwise (a ``start`` offset, or ``MultiDiscrete``)."""
    if spec.dtype == pb.DTYPE_INT64:
        space = _spaces.action_space(spec)
        if isinstance(space, gym_spaces.Discrete):
            if int(space.start) == 0:
                return specs.DiscreteArray(int(space.n), dtype=np.int64, name=spec.name)
            low, high = np.int64(space.start), np.int64(space.start + space.n - 1)
            return specs.BoundedArray((), np.int64, minimum=low, maximum=high, name=spec.name)
        low = np.asarray(space.start, dtype=np.int64)
        high = low + np.asarray(space.nvec, dtype=np.int64) - 1
        return specs.BoundedArray(space.shape, np.int64, minimum=low, maximum=high, name=spec.name)
    box = _spaces.box(spec)
    if np.isfinite(box.low).any() or np.isfinite(box.high).any():
        return specs.BoundedArray(
            box.shape, box.dtype, minimum=box.low, maximum=box.high, name=spec.name
        )
    return specs.Array(box.shape, box.dtype, name=spec.name)


class RemoteDmEnv(dm_env.Environment):
    """One environment served by a cp3er env server, with DeepMind's ``dm_env`` API.

    Arguments are those of :class:`~cp3er_client.RemoteEnv` (``address``, ``task``,
    ``options``, a :class:`~cp3er_client.SessionOptions`, or its fields as keyword arguments);
    there is no ``render_mode``.

    * ``observation_spec()`` / ``action_spec()`` are the server's TensorSpecs (uint8 pixels
      ``[3 * frame_stack, H, W]`` in [0, 255], float32 state, the action's bounds; integer
      actions: a ``DiscreteArray`` for ``Discrete(n)``, an int64 ``BoundedArray`` for
      ``MultiDiscrete`` or a ``start`` offset); a dict of
      ``pixels`` and ``state`` for ``observations="pixels_and_state"``.
    * Each ``TimeStep`` has the server's step type, reward and discount (``None`` on FIRST, as
      dm_env wants): a time limit ends an episode with discount 1, a termination with the
      task's own (0 for a fall), as dm_control does.
    * ``step()`` on a fresh env, or after a LAST timestep, starts a new episode and returns its
      FIRST timestep (the action is ignored); after a LAST the server has already reset the env,
      so this costs no call. ``reset(seed=...)`` restarts the env's seed stream.
    """

    def __init__(
        self,
        address: str | None = None,
        task: str = "",
        *,
        options: SessionOptions | None = None,
        **fields: Any,
    ) -> None:
        opts = SessionOptions.merged(options, fields, "RemoteDmEnv.__init__")
        if not task:
            raise ValueError("RemoteDmEnv needs a task, e.g. task='dmc/cheetah_run'")
        self.options = opts
        self._names = observation_names(opts.observations)
        self._client, self.session = connect_session(address, task, opts, num_envs=1)
        self.task: str = self.session.task.name
        self.task_info = self.session.task
        self.max_episode_steps: int = self.session.max_episode_steps
        self._observation_spec: Any = (
            _spec(self.session.specs[self._names[0]])
            if len(self._names) == 1
            else {name: _spec(self.session.specs[name]) for name in self._names}
        )
        self._action_spec = _spec(self.session.action_spec)
        self._action_shape = tuple(int(d) for d in self.session.action_spec.shape)
        # The next episode's first observation, once the server has reset the env (after LAST).
        self._pending: Observation | None = None
        self._needs_reset = True

    def reset(self, seed: int | None = None) -> dm_env.TimeStep:
        """Starts an episode (FIRST). ``seed`` restarts the env's seed stream; without one,
        right after a LAST, this is the episode the server already started."""
        pending, self._pending = self._pending, None
        self._needs_reset = False
        if seed is None and pending is not None:
            return dm_env.restart(to_obs(pending, self._names))
        (ts,) = self.session.reset(seeds=() if seed is None else (seed,))
        return dm_env.restart(to_obs(ts.observation, self._names))

    def step(self, action: Any) -> dm_env.TimeStep:
        if self._needs_reset:
            return self.reset()
        action = np.asarray(action)
        if not self.session.integer_actions:
            action = action.astype(np.float32, copy=False)
        if action.shape != self._action_shape:
            raise ValueError(f"action must have shape {self._action_shape}, got {action.shape}")
        (ts,) = self.session.step(action)
        return self._timestep(ts)

    def _timestep(self, ts: Timestep) -> dm_env.TimeStep:
        obs = to_obs(ts.observation, self._names)
        if ts.reset_observation is None:
            return dm_env.TimeStep(dm_env.StepType.MID, ts.reward, ts.discount, obs)
        self._pending = ts.reset_observation
        self._needs_reset = True
        return dm_env.TimeStep(dm_env.StepType.LAST, ts.reward, ts.discount, obs)

    def observation_spec(self) -> Any:
        return self._observation_spec

    def action_spec(self) -> specs.Array:
        return self._action_spec

    def close(self) -> None:
        """Closes the session and the channel; closing again does nothing."""
        session = getattr(self, "session", None)
        if session is not None:
            session.close()
        client = getattr(self, "_client", None)
        if client is not None:
            client.close()
