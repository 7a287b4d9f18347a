"""Integer actions through the Python client: Gymnasium's Discrete / MultiDiscrete spaces (and
the batched ones of RemoteVectorEnv), dm_env's DiscreteArray / BoundedArray, and the server's
clear refusal of an action outside them.

gym/CartPole-v1 (Discrete(2), classic control: no download, no pygame for state observations)
runs on the shared server; the MultiDiscrete / start-offset ids are registered by the test
tasks module (``TEST_TASKS``: env-server/tests/fixtures/test_tasks.py) on a second server."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import dm_env
import gymnasium as gym
import numpy as np
import pytest
from absl.testing import absltest
from dm_env import specs, test_utils
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env
from gymnasium.vector.utils import batch_space
from pyclient_server import TEST_TASKS, Server, address, make_server, shared_server  # noqa: F401

from cp3er_client import InvalidArgumentError, RemoteDmEnv, RemoteEnv, RemoteVectorEnv

CARTPOLE = {"task": "gym/CartPole-v1", "observations": "state", "action_repeat": 1}
MULTI = "gym/Cp3erTestMultiDiscrete-v0"  # MultiDiscrete([3, 4], start=[1, -2])
START = "gym/Cp3erTestDiscreteStart-v0"  # Discrete(3, start=-1)


@pytest.fixture
def test_tasks(make_server) -> Server:
    return make_server(*TEST_TASKS)


def test_check_env_cartpole(address: str) -> None:
    env = gym.make("cp3er/gym-CartPole-v1", address=address, observations="state")
    try:
        assert env.action_space == spaces.Discrete(2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # Gymnasium's whole check, its render check included (CartPole's frames are drawn
            # by the server with pygame, pinned in env-server/requirements.txt).
            check_env(env.unwrapped)
        # The state of the contract is unbounded; nothing else may be reported.
        messages = [str(w.message) for w in caught]
        assert [m for m in messages if "infinity" not in m] == [], messages
    finally:
        env.close()


def test_sampled_actions_run_episodes(address: str) -> None:
    with RemoteEnv(address, **CARTPOLE) as env:
        env.action_space.seed(0)
        env.reset(seed=0)
        ends = 0
        for _ in range(300):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert reward == 1.0 and "truncation_reason" not in info
            if terminated or truncated:
                ends += 1
                env.reset()
        assert ends >= 2  # random CartPole episodes last about 20 steps


def test_vector_env_steps_with_sampled_actions(address: str) -> None:
    with RemoteVectorEnv(address, num_envs=3, **CARTPOLE) as envs:
        assert envs.single_action_space == spaces.Discrete(2)
        assert envs.action_space == batch_space(spaces.Discrete(2), 3)
        assert envs.action_space == spaces.MultiDiscrete([2, 2, 2])
        envs.action_space.seed(1)
        obs, _ = envs.reset(seed=1)
        assert obs.shape == (3, 4)
        ends = 0
        for _ in range(100):
            obs, rewards, terminated, truncated, _ = envs.step(envs.action_space.sample())
            assert obs.shape == (3, 4) and rewards.shape == (3,)
            ends += int(np.sum(terminated | truncated))
        assert ends >= 6


def test_out_of_range_action_is_refused(address: str) -> None:
    with RemoteEnv(address, **CARTPOLE) as env:
        env.reset(seed=0)
        with pytest.raises(InvalidArgumentError) as caught:
            env.step(2)
        msg = str(caught.value)
        assert "env 0" in msg and "= 2" in msg and "[0, 1]" in msg and "CartPole" in msg
        with pytest.raises(InvalidArgumentError, match="not an integer"):
            env.step(0.5)
        env.step(np.int64(1))  # still usable; numpy and integral float values are fine
        env.step(1.0)
    with RemoteVectorEnv(address, num_envs=2, **CARTPOLE) as envs:
        envs.reset(seed=0)
        with pytest.raises(InvalidArgumentError, match=r"env 1.*= -1.*\[0, 1\]"):
            envs.step(np.array([0, -1]))


def test_multidiscrete_with_start(test_tasks: Server) -> None:
    kw = {"observations": "state", "action_repeat": 1}
    with RemoteEnv(test_tasks.address, MULTI, **kw) as env:
        expected = spaces.MultiDiscrete([3, 4], start=[1, -2])
        assert env.action_space == expected and env.action_space.dtype == np.int64
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(20):
            a = env.action_space.sample()
            obs, _, _, truncated, info = env.step(a)
            # The env echoes what it got (and raises on a wrong type: an "error:" truncation).
            assert not truncated and "truncation_reason" not in info
            np.testing.assert_array_equal(obs[:2], a)
        with pytest.raises(InvalidArgumentError, match=r"element 1 = 2 .*\[-2, 1\]"):
            env.step(np.array([1, 2]))
    with RemoteVectorEnv(test_tasks.address, MULTI, num_envs=2, **kw) as envs:
        assert envs.action_space == batch_space(expected, 2)
        envs.reset(seed=0)
        envs.action_space.seed(0)
        a = envs.action_space.sample()
        obs, _, _, truncated, _ = envs.step(a)
        assert not truncated.any()
        np.testing.assert_array_equal(obs[:, :2], a)
    with RemoteEnv(test_tasks.address, START, **kw) as env:
        assert env.action_space == spaces.Discrete(3, start=-1)
        env.reset(seed=0)
        obs, _, _, truncated, _ = env.step(-1)
        assert not truncated and obs[0] == -1


def test_dm_env_specs(address: str, test_tasks: Server) -> None:
    with RemoteDmEnv(address, **CARTPOLE) as env:
        spec = env.action_spec()
        assert isinstance(spec, specs.DiscreteArray)
        assert spec.num_values == 2 and spec.dtype == np.int64 and spec.shape == ()
        env.reset()
        assert env.step(np.int64(1)).step_type in (dm_env.StepType.MID, dm_env.StepType.LAST)
    kw = {"observations": "state", "action_repeat": 1}
    with RemoteDmEnv(test_tasks.address, MULTI, **kw) as env:
        spec = env.action_spec()
        assert type(spec) is specs.BoundedArray and spec.dtype == np.int64
        assert spec.shape == (2,)
        np.testing.assert_array_equal(spec.minimum, [1, -2])
        np.testing.assert_array_equal(spec.maximum, [3, 1])
        env.reset()
        ts = env.step(np.array([3, -2]))
        np.testing.assert_array_equal(ts.observation[:2], [3, -2])
    with RemoteDmEnv(test_tasks.address, START, **kw) as env:
        spec = env.action_spec()
        assert type(spec) is specs.BoundedArray and spec.shape == ()
        assert (spec.minimum, spec.maximum) == (-1, 1)


class CartPoleDmEnvTest(test_utils.EnvironmentTestMixin, absltest.TestCase):
    """dm_env's own checks, with DiscreteArray actions (CartPole ends often: several LASTs)."""

    def make_object_under_test(self) -> RemoteDmEnv:
        return RemoteDmEnv(shared_server().address, seed=0, **CARTPOLE)

    def make_action_sequence(self) -> Iterator[Any]:
        spec = self.environment.action_spec()
        rng = np.random.default_rng(0)
        for _ in range(60):
            yield spec.generate_value() + rng.integers(0, spec.num_values)


def test_readme_discrete_example_runs(address: str, capsys: pytest.CaptureFixture[str]) -> None:
    """The Python block of clients/README.md's "Discrete actions" section, as it is."""
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme.split("### Discrete actions", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "clients/README.md", "exec"), {"address": address})
    assert capsys.readouterr().out.strip() == "Discrete(2)"
