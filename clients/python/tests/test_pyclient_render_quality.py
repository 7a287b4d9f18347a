"""`render_quality` (env.proto, RenderQuality) through the Python client: the session says which
quality it got, "fast" frames are the server's FAST frames (close to, not equal to, "suite"), and
a bad value is refused in the client with the allowed ones named, before any call."""

from __future__ import annotations

import numpy as np
import pytest
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client import EnvClient, RemoteVectorEnv
from cp3er_client.client import render_quality_value


def test_sessions_report_their_quality_and_fast_frames_differ_a_little(address) -> None:
    got = {}
    with EnvClient(address) as client:
        for q in ("", "suite", "fast"):
            s = client.open_session("dmc/cartpole_balance", seed=4, image_size=32,
                                    render_quality=q)
            got[q] = (s.render_quality, s.reset()[0].observation.pixels.astype(np.int16))
            s.close()
        s = client.open_session("dmc/cartpole_balance", observations="state",
                                render_quality="fast")
        assert s.render_quality == ""  # nothing is drawn
        s.close()
    # "": the server's default, FAST on the tests' servers (pyclient_server.Server)
    assert [got[q][0] for q in ("", "suite", "fast")] == ["fast", "suite", "fast"]
    assert (got[""][1] == got["fast"][1]).all()
    assert 0.05 < np.abs(got["fast"][1] - got["suite"][1]).mean() < 20


def test_the_vector_env_passes_it_on(address) -> None:
    env = RemoteVectorEnv(address, task="dmc/cartpole_balance", num_envs=2, image_size=16,
                          render_quality="fast")
    try:
        assert env.session.render_quality == "fast"
        obs, _ = env.reset(seed=1)
        assert obs.shape == (2, 9, 16, 16)
    finally:
        env.close()


def test_a_bad_value_names_the_allowed_ones() -> None:
    with pytest.raises(ValueError, match=r"render_quality must be one of \['', 'fast', 'suite'\]"):
        render_quality_value("pretty")
    with pytest.raises(ValueError, match="allowed 0, 1, 2"):
        render_quality_value(5)
    assert [render_quality_value(v) for v in ("", "SUITE", "fast", 2)] == [0, 1, 2, 2]
