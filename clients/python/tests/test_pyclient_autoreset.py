"""RemoteVectorEnv's three autoreset modes, step by step against Gymnasium's SyncVectorEnv over
RemoteEnv (same seeds, same actions, through episode ends), and under Gymnasium's vector wrappers.

Tasks: ``synthetic/point_reach`` (NumPy, 100 env steps; action_repeat 10 gives 10-step episodes
that all end together, by truncation) and ``gym/Hopper-v5`` with state observations (random
actions make it fall: episodes end by termination, at different steps in each env).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.wrappers import vector as vw
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client import RemoteEnv, RemoteVectorEnv

MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
POINT = ("synthetic/point_reach", {"observations": "state", "action_repeat": 10})
HOPPER = ("gym/Hopper-v5", {"observations": "state"})


def assert_same(ours: Any, theirs: Any, where: str) -> None:
    """Equal observations/infos, recursing into dicts and object arrays."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict) and sorted(ours) == sorted(theirs), (where, ours, theirs)
        for key in theirs:
            if key in ("t", "_t") and where.endswith("['episode']"):
                continue  # RecordEpisodeStatistics' wall-clock time
            assert_same(ours[key], theirs[key], f"{where}[{key!r}]")
    elif isinstance(theirs, tuple):
        assert isinstance(ours, tuple) and len(ours) == len(theirs), where
        for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
            assert_same(a, b, f"{where}[{i}]")
    elif isinstance(theirs, np.ndarray) and theirs.dtype == object:
        assert isinstance(ours, np.ndarray) and ours.shape == theirs.shape, where
        for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
            assert_same(a, b, f"{where}[{i}]")
    elif theirs is None:
        assert ours is None, where
    else:
        ours, theirs = np.asarray(ours), np.asarray(theirs)
        assert ours.dtype == theirs.dtype, (where, ours.dtype, theirs.dtype)
        np.testing.assert_array_equal(ours, theirs, err_msg=where)


def pair(
    address: str, task: tuple[str, dict[str, Any]], n: int, mode: AutoresetMode
) -> tuple[RemoteVectorEnv, SyncVectorEnv]:
    name, options = task
    ours = RemoteVectorEnv(address, name, n, autoreset_mode=mode, **options)

    def make(_: int) -> Callable[[], gym.Env[Any, Any]]:
        return lambda: RemoteEnv(address, name, **options)

    theirs = SyncVectorEnv([make(i) for i in range(n)], autoreset_mode=mode)
    return ours, theirs


def run_side_by_side(
    ours: gym.vector.VectorEnv[Any, Any, Any],
    theirs: gym.vector.VectorEnv[Any, Any, Any],
    steps: int,
    seed: int,
    mode: AutoresetMode,
    reset_at: int = -1,
    mask_all: bool = False,
) -> dict[str, int]:
    """Steps both with the same actions, comparing everything; returns what was seen.

    DISABLED: ended envs are reset with a mask (seeded for every second end, to cover both).
    ``reset_at``: a plain ``reset()`` of all envs at that step (just after an episode end).
    ``mask_all``: DISABLED resets every env when one ended (see test_gymnasium_vector_wrappers).
    """
    seen = {"terminated": 0, "truncated": 0, "uneven": 0, "masked_resets": 0}
    assert_same(ours.reset(seed=seed), theirs.reset(seed=seed), "reset")
    rng = np.random.default_rng(seed)
    n = ours.num_envs
    for t in range(steps):
        if t == reset_at:
            assert_same(ours.reset(), theirs.reset(), f"reset() at step {t}")
        actions = rng.uniform(-1, 1, ours.action_space.shape).astype(np.float32)
        a, b = ours.step(actions), theirs.step(actions)
        for k, name in enumerate(("obs", "rewards", "terminations", "truncations", "infos")):
            assert_same(a[k], b[k], f"step {t} {name}")
        done = b[2] | b[3]
        seen["terminated"] += int(b[2].sum())
        seen["truncated"] += int(b[3].sum())
        seen["uneven"] += int(done.any() and not done.all())
        if mode == AutoresetMode.DISABLED and done.any():
            seeds = [int(seed + 1000 + t + i) if seen["masked_resets"] % 2 else None
                     for i in range(n)]  # fmt: skip
            seen["masked_resets"] += 1
            options = {"reset_mask": np.ones(n, bool) if mask_all else done}
            assert_same(
                ours.reset(seed=seeds, options=dict(options)),
                theirs.reset(seed=seeds, options=dict(options)),
                f"masked reset at step {t}",
            )
    return seen


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_matches_sync_vector_env_through_episode_ends(address: str, mode: AutoresetMode) -> None:
    ours, theirs = pair(address, POINT, 3, mode)
    try:
        assert ours.metadata["autoreset_mode"] == theirs.metadata["autoreset_mode"] == mode
        # 4 episodes of 10 steps, and a plain reset() right after the second one ended.
        seen = run_side_by_side(ours, theirs, 45, seed=11, mode=mode, reset_at=21)
        assert seen["truncated"] >= 3 * 3
    finally:
        ours.close()
        theirs.close()


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_matches_sync_vector_env_with_uneven_terminations(
    address: str, mode: AutoresetMode
) -> None:
    ours, theirs = pair(address, HOPPER, 3, mode)
    try:
        seen = run_side_by_side(ours, theirs, 120, seed=3, mode=mode)
        # Hopper falls under random actions: envs end alone, by termination.
        assert seen["terminated"] >= 3 and seen["uneven"] >= 1, seen
    finally:
        ours.close()
        theirs.close()


def test_next_step_ignores_the_action_after_an_end_and_skips_the_server(address: str) -> None:
    with RemoteVectorEnv(address, *POINT[:1], 2, **POINT[1]) as env:
        env.reset(seed=0)
        for _ in range(10):
            obs, rewards, terminations, truncations, info = env.step(np.zeros((2, 2), np.float32))
        assert truncations.all() and "final_obs" not in info
        assert info["truncation_reason"].tolist() == ["time_limit", "time_limit"]
        calls: list[Any] = []
        step = env.session.step
        env.session.step = lambda *a, **k: calls.append(a) or step(*a, **k)  # type: ignore[method-assign]
        first, rewards, terminations, truncations, info = env.step(np.ones((2, 2), np.float32))
        assert calls == []  # both envs were reset by the server already: no call
        assert rewards.tolist() == [0.0, 0.0] and not (terminations | truncations).any()
        assert info == {} and not np.array_equal(first, obs)
        moved, *_ = env.step(np.ones((2, 2), np.float32))
        assert len(calls) == 1
        np.testing.assert_allclose(moved, np.clip(first + 0.1 * 10, -1, 1), atol=1e-5)


def test_disabled_refuses_to_step_an_ended_env(address: str) -> None:
    with RemoteVectorEnv(address, *POINT[:1], 2, autoreset_mode="disabled", **POINT[1]) as env:
        env.reset(seed=0)
        for _ in range(10):
            env.step(np.zeros((2, 2), np.float32))
        with pytest.raises(gym.error.ResetNeeded, match=r"envs \[0, 1\].*reset_mask"):
            env.step(np.zeros((2, 2), np.float32))
        env.reset(options={"reset_mask": np.array([True, True])})
        _, _, terminations, truncations, _ = env.step(np.zeros((2, 2), np.float32))
        assert not (terminations | truncations).any()


def test_autoreset_mode_is_checked(address: str) -> None:
    with pytest.raises(ValueError, match=r"autoreset_mode must be one of NEXT_STEP.*'bogus'"):
        RemoteVectorEnv(address, POINT[0], 1, autoreset_mode="bogus", **POINT[1])
    for value in ("SameStep", "same_step", AutoresetMode.SAME_STEP):
        with RemoteVectorEnv(address, POINT[0], 1, autoreset_mode=value, **POINT[1]) as env:
            assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    env = gym.make_vec(
        "cp3er/dmc-cheetah_run-v0", num_envs=2, address=address, observations="state",
        autoreset_mode="SameStep",
    )  # fmt: skip
    try:
        assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    finally:
        env.close()


def wrap_all(env: gym.vector.VectorEnv[Any, Any, Any], mode: AutoresetMode) -> Any:
    """Gymnasium's vector wrappers that the mode allows (NormalizeObservation: NEXT_STEP only)."""
    env = vw.RecordEpisodeStatistics(env)
    env = vw.ClipAction(env)
    env = vw.NormalizeReward(env)
    if mode == AutoresetMode.NEXT_STEP:
        env = vw.NormalizeObservation(env)
    return env


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.name)
def test_gymnasium_vector_wrappers(address: str, mode: AutoresetMode) -> None:
    """The wrappers accept each mode as they accept SyncVectorEnv's, and give the same numbers
    (episode statistics, normalised rewards and observations, clipped actions)."""
    ours, theirs = pair(address, HOPPER, 2, mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. a missing autoreset_mode would warn
        a, b = wrap_all(ours, mode), wrap_all(theirs, mode)
    try:
        # Actions of 3 x the bounds: ClipAction must clip them before the server sees them.
        actions = np.random.default_rng(0).uniform(-3, 3, (150, 2, 3)).astype(np.float32)
        # mask_all: Gymnasium 1.4's vector RecordEpisodeStatistics reads options["reset_mask"]
        # after the env's reset, and SyncVectorEnv.reset pops it from the caller's dict, so over
        # SyncVectorEnv a masked reset clears every env's statistics; RemoteVectorEnv leaves the
        # dict alone (test_record_episode_statistics_with_a_partial_reset_mask).
        seen = run_side_by_side(_Scaled(a, actions), _Scaled(b, actions), 150, 5, mode,
                                mask_all=mode == AutoresetMode.DISABLED)  # fmt: skip
        assert seen["terminated"] >= 2, seen
    finally:
        a.close()
        b.close()
    if mode != AutoresetMode.NEXT_STEP:  # as Gymnasium refuses its own vector envs
        with RemoteVectorEnv(address, HOPPER[0], 1, autoreset_mode=mode, **HOPPER[1]) as env:
            with pytest.raises(ValueError, match="NEXT_STEP"):
                vw.NormalizeObservation(env)
            with pytest.raises(ValueError, match="NEXT_STEP"):
                vw.NormalizeObservation(SyncVectorEnv([lambda: gym.make("Hopper-v5")],
                                                      autoreset_mode=mode))  # fmt: skip


def test_record_episode_statistics_with_a_partial_reset_mask(address: str) -> None:
    """DISABLED with masked resets of the ended envs only: each episode's statistics are its
    own rewards and length (the envs not reset are not touched)."""
    env = vw.RecordEpisodeStatistics(
        RemoteVectorEnv(address, HOPPER[0], 3, autoreset_mode="disabled", **HOPPER[1])
    )
    try:
        env.reset(seed=2)
        rng = np.random.default_rng(2)
        returns, lengths, checked, partial = np.zeros(3), np.zeros(3, int), 0, 0
        for _ in range(150):
            _, rewards, terminations, truncations, info = env.step(
                rng.uniform(-1, 1, (3, 3)).astype(np.float32)
            )
            returns += rewards
            lengths += 1
            done = terminations | truncations
            if done.any():
                for i in np.flatnonzero(done):
                    assert info["episode"]["l"][i] == lengths[i]
                    np.testing.assert_allclose(info["episode"]["r"][i], returns[i], rtol=1e-9)
                    checked += 1
                partial += int(not done.all())
                env.reset(options={"reset_mask": done})
                returns[done], lengths[done] = 0.0, 0
        assert checked >= 3 and partial >= 1
    finally:
        env.close()


class _Scaled(gym.vector.VectorWrapper):
    """Replaces the actions it is given by the next of a fixed list (outside the bounds)."""

    def __init__(self, env: Any, actions: np.ndarray) -> None:
        super().__init__(env)
        self._actions = iter(actions)

    def step(self, actions: Any) -> Any:
        return self.env.step(next(self._actions))
