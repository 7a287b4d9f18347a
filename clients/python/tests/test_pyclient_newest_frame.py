"""Sessions in newest-frame mode (the client's default): the client rebuilds each env's stack
from single frames, and a user sees the same observations as from whole stacks."""

from __future__ import annotations

import numpy as np
from pyclient_server import address  # noqa: F401 (pytest fixtures)

from cp3er_client import EnvClient, RemoteVectorEnv


def test_rebuilt_stacks_equal_whole_stacks_across_autoresets(address: str) -> None:
    opts = dict(num_envs=2, seed=5, frame_stack=3, image_size=16, action_repeat=16)
    with EnvClient(address) as client:
        whole = client.open_session("dmc/cartpole_balance", newest_frame_only=False, **opts)
        newest = client.open_session("dmc/cartpole_balance", **opts)
        assert (whole.newest_frame_only, newest.newest_frame_only) == (False, True)
        for a, b in zip(whole.reset(), newest.reset(), strict=True):
            assert np.array_equal(a.observation.pixels, b.observation.pixels)
        rng = np.random.default_rng(1)
        ends = 0
        for _ in range(65):  # episodes of 63 agent steps: one autoreset per env
            act = rng.uniform(-1, 1, (2, 1)).astype(np.float32)
            for a, b in zip(whole.step(act), newest.step(act), strict=True):
                assert b.observation.pixels.shape == (9, 16, 16)
                assert np.array_equal(a.observation.pixels, b.observation.pixels)
                assert (a.reset_observation is None) == (b.reset_observation is None)
                if b.reset_observation is not None:
                    ends += 1
                    assert np.array_equal(a.reset_observation.pixels, b.reset_observation.pixels)
        assert ends == 2
        # observations are the caller's own arrays: writing one leaves the next stack intact
        b = newest.step(np.zeros((2, 1), np.float32))[0]
        a = whole.step(np.zeros((2, 1), np.float32))[0]
        b.observation.pixels[:] = 0
        c = newest.step(np.zeros((2, 1), np.float32))[0]
        d = whole.step(np.zeros((2, 1), np.float32))[0]
        assert np.array_equal(c.observation.pixels, d.observation.pixels)
        assert np.array_equal(a.observation.pixels[3:], d.observation.pixels[:6])


def test_vector_env_observations_do_not_depend_on_the_mode(address: str) -> None:
    def run(newest: bool) -> list[np.ndarray]:
        env = RemoteVectorEnv(address, "dmc/reacher_easy", 2, image_size=16, frame_stack=2,
                              newest_frame_only=newest)
        try:
            obs, _ = env.reset(seed=3)
            out = [obs]
            for _ in range(4):
                obs, *_ = env.step(np.full((2, 2), 0.5, np.float32))
                out.append(obs)
            return out
        finally:
            env.close()

    for x, y in zip(run(False), run(True), strict=True):
        assert np.array_equal(x, y)
