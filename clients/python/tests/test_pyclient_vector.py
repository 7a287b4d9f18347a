"""RemoteVectorEnv against a real server: seeding, masks, SAME_STEP details, make_vec (the three
autoreset modes against Gymnasium are in test_pyclient_autoreset.py)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client import RemoteEnv, RemoteVectorEnv

FAST = {"observations": "state", "action_repeat": 16}  # cheetah: 1000 / 16 -> 63 agent steps
SAME = {**FAST, "autoreset_mode": AutoresetMode.SAME_STEP}


def test_metadata_and_spaces(address: str) -> None:
    with RemoteVectorEnv(address, "dmc/cheetah_run", 3, image_size=16, frame_stack=2) as env:
        assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP  # Gymnasium's default
        assert env.num_envs == 3
        assert env.single_observation_space.shape == (6, 16, 16)
        assert env.observation_space.shape == (3, 6, 16, 16)
        assert env.action_space.shape == (3, 6)
        obs, info = env.reset(seed=0)
        assert obs.shape == (3, 6, 16, 16) and obs.dtype == np.uint8
        assert info == {}
        obs, rewards, terminations, truncations, info = env.step(env.action_space.sample())
        assert obs.shape == (3, 6, 16, 16)
        assert rewards.shape == (3,) and rewards.dtype == np.float64
        assert terminations.dtype == np.bool_ and not terminations.any()
        assert truncations.dtype == np.bool_ and not truncations.any()


def test_int_seed_seeds_env_i_with_seed_plus_i(address: str) -> None:
    with RemoteVectorEnv(address, "dmc/cheetah_run", 2, observations="state") as vec, \
         RemoteEnv(address, "dmc/cheetah_run", observations="state") as single:  # fmt: skip
        obs, _ = vec.reset(seed=100)
        np.testing.assert_array_equal(obs[0], single.reset(seed=100)[0])
        np.testing.assert_array_equal(obs[1], single.reset(seed=101)[0])
        obs, _ = vec.reset(seed=[101, 100])
        np.testing.assert_array_equal(obs[0], single.reset(seed=101)[0])
        assert not np.array_equal(obs[0], obs[1])


def test_same_step_autoreset(address: str) -> None:
    with RemoteVectorEnv(address, "dmc/cheetah_run", 2, seed=5, **SAME) as env, \
         RemoteVectorEnv(address, "dmc/cheetah_run", 2, seed=5, **SAME) as twin:  # fmt: skip
        steps = env.max_episode_steps
        assert steps == 63
        obs, _ = env.reset(seed=5)
        twin.reset(seed=5)
        rng = np.random.default_rng(1)
        for t in range(1, steps + 1):
            actions = rng.uniform(-1, 1, (2, 6)).astype(np.float32)
            prev = obs
            obs, rewards, terminations, truncations, info = env.step(actions)
            twin_obs, twin_rewards, *_ = twin.step(actions)
            np.testing.assert_array_equal(obs, twin_obs)
            np.testing.assert_array_equal(rewards, twin_rewards)
            if t < steps:
                assert not truncations.any() and "final_obs" not in info
        assert truncations.all() and not terminations.any()
        # Gymnasium's SAME_STEP layout: the final observation and info under final_*, with masks.
        assert info["_final_obs"].tolist() == [True, True]
        assert info["_final_info"].tolist() == [True, True]
        assert info["final_obs"].dtype == object and info["final_obs"][0].shape == (17,)
        assert info["final_info"]["truncation_reason"].tolist() == ["time_limit", "time_limit"]
        for i in range(2):
            # The returned obs is the new episode's first one, not the final one.
            assert not np.array_equal(info["final_obs"][i], obs[i])
            assert not np.array_equal(prev[i], obs[i])
        # The next action acts on the new episode: no step is lost and nothing ends.
        obs2, _, terminations, truncations, info = env.step(np.zeros((2, 6), np.float32))
        assert not terminations.any() and not truncations.any()
        assert "final_obs" not in info
        assert not np.array_equal(obs2, obs)


def test_reset_mask(address: str) -> None:
    with RemoteVectorEnv(address, "dmc/cheetah_run", 2, observations="state") as env:
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(np.ones((2, 6), np.float32))
        reset, _ = env.reset(seed=[0, None], options={"reset_mask": np.array([True, False])})
        np.testing.assert_array_equal(reset[1], obs[1])  # untouched
        first, _ = env.reset(seed=0)
        np.testing.assert_array_equal(reset[0], first[0])


def test_metaworld_success_in_vector_info(address: str) -> None:
    with RemoteVectorEnv(address, "metaworld/reach-v3", 2, observations="state") as env:
        env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["success"].shape == (2,)
        assert info["_success"].tolist() == [True, True]
        assert set(info["success"].tolist()) <= {0.0, 1.0}


def test_make_vec_uses_the_vector_entry_point(address: str) -> None:
    env = gym.make_vec("cp3er/dmc-cheetah_run-v0", num_envs=2, address=address,
                       observations="state")  # fmt: skip
    try:
        assert isinstance(env.unwrapped, RemoteVectorEnv)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (2, 17)
    finally:
        env.close()
        env.close()


def test_gymnasium_sync_vectorization_over_remote_envs(address: str) -> None:
    env = gym.make_vec("cp3er/dmc-cheetah_run-v0", num_envs=2, vectorization_mode="sync",
                       address=address, observations="state")  # fmt: skip
    try:
        assert isinstance(env, gym.vector.SyncVectorEnv)
        assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
        obs, _ = env.reset(seed=3)
        with RemoteVectorEnv(address, "dmc/cheetah_run", 2, observations="state") as ours:
            np.testing.assert_array_equal(obs, ours.reset(seed=3)[0])  # seeds 3 and 4 alike
    finally:
        env.close()


def test_render_gives_one_frame_per_env(address: str) -> None:
    with RemoteVectorEnv(address, "dmc/cheetah_run", 2, image_size=16, frame_stack=1,
                         render_mode="rgb_array") as env:  # fmt: skip
        obs, _ = env.reset(seed=0)
        frames = env.render()
        assert frames is not None and len(frames) == 2
        np.testing.assert_array_equal(frames[1], obs[1].transpose(1, 2, 0))


def test_vector_record_episode_statistics(address: str) -> None:
    """Gymnasium's vector RecordEpisodeStatistics reads the SAME_STEP mode from the metadata."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. "missing `autoreset_mode`" would fail here
        env = RecordEpisodeStatistics(
            RemoteVectorEnv(address, "dmc/cheetah_run", 2, seed=0, **SAME)
        )
    try:
        env.reset(seed=0)
        totals = np.zeros(2)
        for t in range(1, env.unwrapped.max_episode_steps + 1):
            _, rewards, _, truncations, info = env.step(np.zeros((2, 6), np.float32))
            totals += rewards
            assert ("episode" in info) == (t == 63)
        assert truncations.all()
        np.testing.assert_allclose(info["episode"]["r"], totals, rtol=1e-6)
        assert info["episode"]["l"].tolist() == [63, 63]
        _, rewards, _, _, info = env.step(np.zeros((2, 6), np.float32))
        assert "episode" not in info
        assert env.episode_lengths.tolist() == [1, 1]  # counting the new episodes from here
    finally:
        env.close()


def test_envs_end_at_different_steps(address: str) -> None:
    """Hopper envs fall at different times: only an ended env has final_obs (and its mask)."""
    with RemoteVectorEnv(address, "gym/Hopper-v5", 3, observations="state",
                         autoreset_mode="same_step") as env:  # fmt: skip
        env.reset(seed=0)
        env.action_space.seed(0)
        done = np.zeros(3, bool)
        for _ in range(env.max_episode_steps):
            obs, _, terminations, truncations, info = env.step(env.action_space.sample())
            done = terminations | truncations
            if done.any():
                break
        assert done.any() and terminations.any()
        assert info["_final_obs"].tolist() == done.tolist()
        assert info["_final_info"].tolist() == done.tolist()
        for i in range(3):
            assert (info["final_obs"][i] is not None) == done[i]
            if done[i]:
                assert not np.array_equal(info["final_obs"][i], obs[i])
