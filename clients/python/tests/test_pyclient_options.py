"""SessionOptions: one options type for RemoteEnv, RemoteVectorEnv, RemoteDmEnv and
EnvClient.open_session, taken as an object or as the keyword arguments they always took."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client import EnvClient, RemoteEnv, RemoteVectorEnv, SessionOptions
from cp3er_client.client import ALL_FIELDS, SESSION_FIELDS, pb

STATE = SessionOptions(observations="state", seed=7, action_repeat=3)


def test_the_request_carries_each_session_field() -> None:
    opts = SessionOptions(observations="pixels_and_state", frame_stack=2, action_repeat=4,
                          image_size=32, camera="side", seed=5, newest_frame_only=False,
                          packed_timesteps=False, render_quality="fast")
    request = opts.request("dmc/cheetah_run", 3)
    assert request == pb.OpenSessionRequest(
        task="dmc/cheetah_run", num_envs=3, frame_stack=2, action_repeat=4, image_size=32,
        camera="side", observations=pb.OBSERVATION_KIND_PIXELS_AND_STATE, seed=5,
        newest_frame_only=False, packed_timesteps=False, render_quality=pb.RENDER_QUALITY_FAST)
    # The defaults: the server's (0 and ""), no seed (the server draws one).
    default = SessionOptions().request("t", 1)
    assert not default.HasField("seed")
    assert default == pb.OpenSessionRequest(task="t", num_envs=1,
                                            observations=pb.OBSERVATION_KIND_PIXELS,
                                            newest_frame_only=True, packed_timesteps=True)
    connection = ALL_FIELDS - SESSION_FIELDS  # the client's, not the request's
    assert connection == {"timeout", "token", "tls", "root_certificates"}


def test_keywords_go_on_top_of_the_options_and_unknown_ones_are_refused() -> None:
    merged = SessionOptions.merged(STATE, {"seed": 9, "timeout": 5.0}, "f")
    assert merged == SessionOptions(observations="state", seed=9, action_repeat=3, timeout=5.0)
    assert SessionOptions.merged(None, {}, "f") == SessionOptions()
    with pytest.raises(TypeError, match="f\\(\\) got an unexpected keyword argument 'bogus'"):
        SessionOptions.merged(None, {"bogus": 1}, "f")
    with pytest.raises(TypeError, match="got an unexpected keyword argument 'timeout'"):
        SessionOptions.merged(None, {"timeout": 1.0}, "open_session", SESSION_FIELDS)
    with pytest.raises(TypeError, match="options must be a SessionOptions, got dict"):
        SessionOptions.merged({"seed": 1}, {}, "f")  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        SessionOptions("state")  # type: ignore[misc]  (keywords only)


def test_an_options_object_opens_the_same_session_as_its_keywords(address: str) -> None:
    with RemoteEnv(address, "dmc/cheetah_run", options=STATE) as a, \
         RemoteEnv(address, "dmc/cheetah_run", observations="state", seed=7,
                   action_repeat=3) as b:  # fmt: skip
        assert a.options == b.options == STATE
        assert a.session.response.action_repeat == b.session.response.action_repeat == 3
        obs_a, _ = a.reset()
        obs_b, _ = b.reset()
        np.testing.assert_array_equal(obs_a, obs_b)
        action = np.zeros(a.action_space.shape, dtype=np.float32)
        np.testing.assert_array_equal(a.step(action)[0], b.step(action)[0])


def test_every_wrapper_takes_the_options(address: str) -> None:
    from cp3er_client import RemoteDmEnv

    with RemoteVectorEnv(address, "dmc/cheetah_run", 2, options=STATE, seed=8) as vec:
        assert vec.options.seed == 8 and vec.session.response.seed == 8
        assert vec.observation_space.shape[0] == 2
    with RemoteDmEnv(address, "dmc/cheetah_run", options=STATE) as dm:
        assert dm.session.response.seed == 7
        assert dm.observation_spec().dtype == np.float32
    env = gym.make("cp3er/dmc-cheetah_run-v0", address=address, options=STATE)
    try:
        assert env.unwrapped.session.response.seed == 7
    finally:
        env.close()
    with EnvClient(address) as client:
        session = client.open_session("dmc/cheetah_run", STATE, num_envs=2, seed=11)
        try:
            assert (session.num_envs, session.response.seed) == (2, 11)
        finally:
            session.close()
        with pytest.raises(TypeError, match="'timeout'"):
            client.open_session("dmc/cheetah_run", timeout=3.0)
