"""RemoteEnv against a real server: Gymnasium's env checker, spaces, render, info, wrappers."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RecordEpisodeStatistics
from pyclient_server import address  # noqa: F401 (pytest fixtures)

import cp3er_client
from cp3er_client import RemoteEnv, RemoteVectorEnv

SMALL = {"image_size": 16, "frame_stack": 2}


# The state vector is unbounded by the contract, which check_env points out.
UNBOUNDED = (
    "A Box observation space minimum value is -infinity. This is probably too low.",
    "A Box observation space maximum value is infinity. This is probably too high.",
)


def run_check_env(
    env_id: str, address: str, allowed: tuple[str, ...] = (), **kwargs: object
) -> None:
    """check_env on the unwrapped env of gym.make (so its render and close checks run too), with
    every warning it gives (but the `allowed` ones) turned into a failure."""
    env = gym.make(env_id, address=address, render_mode="rgb_array", **kwargs)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        messages = [str(w.message) for w in caught]
        assert [m for m in messages if not any(a in m for a in allowed)] == [], messages
    finally:
        env.close()


def test_check_env_dmc(address: str) -> None:
    run_check_env("cp3er/dmc-cheetah_run-v0", address, **SMALL)


def test_check_env_metaworld(address: str) -> None:
    run_check_env("cp3er/metaworld-reach-v3", address, **SMALL)


def test_check_env_state_and_pixels_dict(address: str) -> None:
    run_check_env(
        "cp3er/dmc-cheetah_run-v0",
        address,
        allowed=UNBOUNDED,
        observations="pixels_and_state",
        image_size=16,
    )


def test_spaces_come_from_the_server_specs(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", image_size=16, frame_stack=3) as env:
        assert env.observation_space == gym.spaces.Box(0, 255, (9, 16, 16), np.uint8)
        assert env.action_space.shape == (6,)
        assert env.action_space.dtype == np.float32
        np.testing.assert_array_equal(env.action_space.low, -np.ones(6, np.float32))
        np.testing.assert_array_equal(env.action_space.high, np.ones(6, np.float32))
        assert env.task == "dmc/cheetah_run"
        assert env.max_episode_steps == 500  # 1000 env steps / default action_repeat 2
        obs, info = env.reset(seed=1)
        assert obs.shape == (9, 16, 16) and obs.dtype == np.uint8 and obs.flags.writeable
        assert info == {}

    with RemoteEnv(address, "dmc/cheetah_run", observations="pixels_and_state") as env:
        assert isinstance(env.observation_space, gym.spaces.Dict)
        assert set(env.observation_space.keys()) == {"pixels", "state"}
        assert env.observation_space["state"].shape == (17,)
        assert env.observation_space["state"].dtype == np.float32


def test_render_is_the_newest_frame(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", render_mode="rgb_array", **SMALL) as env:
        assert env.render() is None  # nothing to show before the first reset
        obs, _ = env.reset(seed=3)
        frame = env.render()
        assert frame is not None
        assert frame.shape == (16, 16, 3) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame, obs[-3:].transpose(1, 2, 0))
        obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_array_equal(env.render(), obs[-3:].transpose(1, 2, 0))
        assert frame.std() > 0  # a real image, not a blank buffer


def test_render_with_state_observations(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", observations="state", render_mode="rgb_array",
                   image_size=16) as env:  # fmt: skip
        obs, _ = env.reset(seed=0)
        assert obs.shape == (17,)
        frame = env.render()
        assert frame is not None and frame.shape == (16, 16, 3)


def test_no_render_mode_renders_nothing(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", observations="state") as env:
        env.reset(seed=0)
        assert env.render() is None


def test_metaworld_info_has_success(address: str) -> None:
    with RemoteEnv(address, "metaworld/reach-v3", observations="state") as env:
        assert "success" in list(env.task_info.info_keys)
        env.reset(seed=0)
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert info["success"] in (0.0, 1.0)
        assert isinstance(reward, float)
        assert terminated is False and truncated is False


def test_seeding_is_deterministic(address: str) -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, size=(5, 6)).astype(np.float32)

    def rollout(env: RemoteEnv, seed: int) -> tuple[np.ndarray, list[float]]:
        obs, _ = env.reset(seed=seed)
        rewards = []
        for a in actions:
            obs, r, *_ = env.step(a)
            rewards.append(r)
        return obs, rewards

    with RemoteEnv(address, "dmc/cheetah_run", observations="state") as a, \
         RemoteEnv(address, "dmc/cheetah_run", observations="state") as b:  # fmt: skip
        obs_a, rew_a = rollout(a, 7)
        obs_b, rew_b = rollout(b, 7)
        np.testing.assert_array_equal(obs_a, obs_b)
        assert rew_a == rew_b
        obs_c, _ = rollout(b, 8)
        assert not np.array_equal(obs_a, obs_c)


def test_record_episode_statistics_and_autoreset(address: str) -> None:
    """A whole episode (fast: state only, action repeat 8): the wrapper's statistics, the time
    limit, and reset() continuing with the episode the server already started."""
    seed = 11
    env = RecordEpisodeStatistics(
        RemoteEnv(address, "dmc/cheetah_run", observations="state", action_repeat=8)
    )
    vec = RemoteVectorEnv(address, "dmc/cheetah_run", 1, observations="state", action_repeat=8,
                          autoreset_mode="same_step")  # fmt: skip
    try:
        assert env.unwrapped.max_episode_steps == 125
        env.reset(seed=seed)
        vec.reset(seed=seed)
        rng = np.random.default_rng(0)
        total, steps, done = 0.0, 0, False
        while not done:
            action = rng.uniform(-1, 1, 6).astype(np.float32)
            _, reward, terminated, truncated, info = env.step(action)
            vobs, vreward, *_ = vec.step(action[None])
            assert float(vreward[0]) == reward
            total += reward
            steps += 1
            done = terminated or truncated
        assert steps == 125
        assert truncated and not terminated
        assert info["truncation_reason"] == "time_limit"
        assert info["episode"]["l"] == 125
        assert info["episode"]["r"] == pytest.approx(total, rel=1e-6)
        # The vector env (same seed, same actions) put the next episode's first observation in
        # its obs; RemoteEnv.reset() must give that same observation.
        first, reset_info = env.reset()
        np.testing.assert_array_equal(first, vobs[0])
        assert reset_info == {}
        _, _, terminated, truncated, _ = env.step(np.zeros(6, np.float32))
        assert not terminated and not truncated
    finally:
        env.close()
        vec.close()


def test_make_and_close_twice(address: str) -> None:
    env = gym.make("cp3er/dmc-cheetah_run-v0", address=address, observations="state")
    assert isinstance(env.unwrapped, RemoteEnv)
    env.reset(seed=0)
    env.close()
    env.close()


def test_address_from_environment(address: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(cp3er_client.client.ADDRESS_ENV_VAR, address)
    with RemoteEnv(task="dmc/cheetah_run", observations="state") as env:
        assert env.reset(seed=0)[0].shape == (17,)
    monkeypatch.delenv(cp3er_client.client.ADDRESS_ENV_VAR)
    with pytest.raises(ValueError, match="CP3ER_ENV_ADDRESS"):
        RemoteEnv(task="dmc/cheetah_run")


def test_gymnasium_task_terminates(address: str) -> None:
    """Hopper falls under random actions: a terminated (not truncated) end, then reset()."""
    env = gym.make("cp3er/gym-Hopper-v5", address=address, observations="state")
    try:
        assert env.observation_space.shape == (11,) and env.action_space.shape == (3,)
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(env.unwrapped.max_episode_steps):
            obs, _, terminated, truncated, info = env.step(env.action_space.sample())
            if terminated or truncated:
                break
        assert terminated and not truncated
        assert "truncation_reason" not in info
        first, _ = env.reset()
        assert not np.array_equal(first, obs)
        _, _, terminated, _, _ = env.step(np.zeros(3, np.float32))
        assert not terminated
    finally:
        env.close()
