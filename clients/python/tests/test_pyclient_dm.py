"""RemoteDmEnv against a real server: dm_env's own EnvironmentTestMixin, specs, and timesteps
(reward, discount, observation) exactly as the server sends them."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import dm_env
import numpy as np
import pytest
from absl.testing import absltest
from dm_env import specs, test_utils
from pyclient_server import address, shared_server  # noqa: F401 (pytest fixtures)

from cp3er_client import EnvClient, RemoteDmEnv

POINT = {"task": "synthetic/point_reach", "action_repeat": 10}  # 10 agent steps per episode
CHEETAH = {"task": "dmc/cheetah_run", "observations": "state", "action_repeat": 16}  # 63 steps


class _Mixin(test_utils.EnvironmentTestMixin):
    options: dict[str, Any] = {}
    steps = 25

    def make_object_under_test(self) -> RemoteDmEnv:
        return RemoteDmEnv(shared_server().address, seed=0, **self.options)

    def make_action_sequence(self) -> Iterator[Any]:
        # Long enough to end two episodes: the mixin then checks FIRST after each LAST.
        rng = np.random.default_rng(0)
        spec = self.environment.action_spec()
        for _ in range(self.steps):
            yield rng.uniform(spec.minimum, spec.maximum).astype(spec.dtype)


class StateTest(_Mixin, absltest.TestCase):
    options = CHEETAH
    steps = 140


class PixelsTest(_Mixin, absltest.TestCase):
    options = {**POINT, "image_size": 32, "frame_stack": 2}


class PixelsAndStateTest(_Mixin, absltest.TestCase):
    options = {**POINT, "observations": "pixels_and_state", "image_size": 16}


def test_specs_are_the_servers(address: str) -> None:
    options = {**CHEETAH, "observations": "pixels_and_state", "image_size": 16, "frame_stack": 3}
    with RemoteDmEnv(address, **options) as env:
        obs_spec, action_spec = env.observation_spec(), env.action_spec()
        task = env.task_info
    assert sorted(obs_spec) == ["pixels", "state"]
    pixels = obs_spec["pixels"]
    assert isinstance(pixels, specs.BoundedArray)
    assert pixels.shape == (9, 16, 16) and pixels.dtype == np.uint8
    assert (pixels.minimum == 0).all() and (pixels.maximum == 255).all()
    state = obs_spec["state"]
    assert state.shape == (17,) and state.dtype == np.float32
    assert not isinstance(state, specs.BoundedArray)  # dm_control's state is unbounded
    assert isinstance(action_spec, specs.BoundedArray)
    assert action_spec.shape == (6,) and action_spec.dtype == np.float32
    np.testing.assert_array_equal(action_spec.minimum, np.float32(task.action.minimum))
    np.testing.assert_array_equal(action_spec.maximum, np.float32(task.action.maximum))
    assert env.reward_spec().dtype == np.float64 and env.discount_spec().maximum == 1.0


@pytest.mark.parametrize(
    ("options", "steps", "ends"),
    [(CHEETAH, 130, "truncated"), ({"task": "gym/Hopper-v5", "observations": "state"}, 200,
                                   "terminated")],
    ids=["time_limit", "termination"],
)  # fmt: skip
def test_timesteps_are_the_servers(
    address: str, options: dict[str, Any], steps: int, ends: str
) -> None:
    """Step types, rewards, discounts and observations equal a raw session's with the same seed
    and actions, through episode ends (a time limit: discount 1; a fall: discount 0)."""
    task = options["task"]
    kind = options.get("observations", "pixels")
    rest = {k: v for k, v in options.items() if k not in ("task", "observations")}
    with RemoteDmEnv(address, task, observations=kind, seed=4, **rest) as env, \
         EnvClient(address) as client:  # fmt: skip
        raw = client.open_session(task, seed=4, observations=kind, **rest)
        rng = np.random.default_rng(4)
        spec = env.action_spec()
        first = env.reset(seed=4)
        (expected,) = raw.reset(seeds=[4])
        assert first.first() and first.reward is None and first.discount is None
        np.testing.assert_array_equal(first.observation, expected.observation.state)
        last_discounts: list[float] = []
        ended = 0
        next_first = None
        for _ in range(steps):
            action = rng.uniform(spec.minimum, spec.maximum).astype(np.float32)
            ts = env.step(action)
            if next_first is not None:  # the step after LAST: FIRST, from the server's reset
                assert ts.first() and ts.reward is None and ts.discount is None
                np.testing.assert_array_equal(ts.observation, next_first)
                next_first = None
                continue
            (expected,) = raw.step(action)
            assert ts.reward == expected.reward and ts.discount == expected.discount
            np.testing.assert_array_equal(ts.observation, expected.observation.state)
            assert ts.last() == (expected.reset_observation is not None)
            assert isinstance(ts.step_type, dm_env.StepType)
            if ts.last():
                ended += 1
                last_discounts.append(ts.discount)
                assert getattr(expected, ends)
                assert expected.reset_observation is not None
                next_first = expected.reset_observation.state
            else:
                assert ts.discount == 1.0 and ts.mid()
        raw.close()
    assert ended >= 1
    assert set(last_discounts) == ({1.0} if ends == "truncated" else {0.0})


def test_reset_mid_episode_and_bad_actions(address: str) -> None:
    with RemoteDmEnv(address, **CHEETAH) as env:
        a = env.reset(seed=1)
        env.step(np.zeros(6, np.float32))
        b = env.reset(seed=1)
        np.testing.assert_array_equal(a.observation, b.observation)
        with pytest.raises(ValueError, match=r"action must have shape \(6,\)"):
            env.step(np.zeros(5, np.float32))
    with pytest.raises(ValueError, match="needs a task"):
        RemoteDmEnv(address)


if __name__ == "__main__":
    absltest.main()
