"""Packed timesteps (the client's default): a session whose replies are one TimestepBatch gives
the same decoded timesteps as one sent Timestep messages, with the same seed and actions: across
autoresets, per-env step faults (test/faulty), newest-frame mode, info values, out-of-order env
ids and a server whose sessions are split over 2 worker processes; and RemoteVectorEnv's
observations do not depend on the option."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cp3er_client import EnvClient, RemoteVectorEnv
from cp3er_client.client import Timestep

FAULT_BASE = 7_000_000  # env-server/tests/fixtures/test_tasks.py


def same(a: Timestep, b: Timestep) -> None:
    def obs(o):
        if o is None:
            return None
        return (None if o.pixels is None else o.pixels.tobytes(),
                None if o.state is None else o.state.tobytes())

    assert obs(a.observation) == obs(b.observation), a.env_id
    assert obs(a.reset_observation) == obs(b.reset_observation), a.env_id
    for field in ("env_id", "first", "reward", "discount", "terminated", "truncated",
                  "episode_step", "truncation_reason", "info"):
        assert getattr(a, field) == getattr(b, field), (field, a.env_id)


@pytest.fixture(scope="module")
def servers():
    from pyclient_server import TEST_TASKS, Server

    started = [Server(*TEST_TASKS, "--workers", w) for w in ("1", "2")]
    yield [s.address for s in started]
    for s in started:
        s.stop()


@pytest.mark.parametrize("workers", [0, 1])
@pytest.mark.parametrize("newest", [False, True])
def test_packed_timesteps_decode_as_the_unpacked_ones(servers, workers, newest) -> None:
    seeds = [5, FAULT_BASE + 103, FAULT_BASE + 216, FAULT_BASE + 407]
    opts = dict(num_envs=4, seed=5, frame_stack=3, image_size=16, action_repeat=16,
                observations="pixels_and_state", newest_frame_only=newest)
    with EnvClient(servers[workers]) as client:
        plain = client.open_session("test/faulty", packed_timesteps=False, **opts)
        packed = client.open_session("test/faulty", **opts)
        assert (plain.packed, packed.packed) == (False, True)
        for a, b in zip(plain.reset(seeds=seeds), packed.reset(seeds=seeds), strict=True):
            same(a, b)
        rng = np.random.default_rng(1)
        ends, reasons = 0, set()
        for t in range(66):  # 63-step episodes: every env reaches the time limit
            ids = [3, 0, 1] if t % 10 == 5 else []  # across the shards, out of their order
            act = rng.uniform(-1, 1, (len(ids) or 4, 1)).astype(np.float32)
            got = packed.step(act, ids)
            for a, b in zip(plain.step(act, ids), got, strict=True):
                same(a, b)
                ends += b.reset_observation is not None
                reasons.add(b.truncation_reason.split(":")[0])
            if ids:
                assert [x.env_id for x in got] == ids
        assert ends >= 6 and {"error", "time_limit"} <= reasons
        # observations are the caller's own arrays: writing one leaves the next stack intact
        got = packed.step(np.zeros((4, 1), np.float32))
        want = plain.step(np.zeros((4, 1), np.float32))
        got[0].observation.pixels[:] = 0
        got[0].observation.state[:] = 0
        for a, b in zip(plain.step(np.zeros((4, 1), np.float32)),
                        packed.step(np.zeros((4, 1), np.float32)), strict=True):
            same(a, b)
        assert want[0].observation.pixels.any()


def test_info_values(servers) -> None:
    with EnvClient(servers[1]) as client:
        plain, packed = (client.open_session("gym/Hopper-v5", num_envs=3, seed=2,
                                             observations="state", packed_timesteps=p)
                         for p in (False, True))
        for a, b in zip(plain.reset(), packed.reset(), strict=True):
            same(a, b)
        keys = 0
        for t in range(20):
            act = np.full((3, 3), math.sin(t), np.float32)
            for a, b in zip(plain.step(act), packed.step(act), strict=True):
                same(a, b)
                keys += len(b.info)
        assert keys >= 20 * 3 * 5


def test_vector_env_observations_do_not_depend_on_packing(servers) -> None:
    def run(packed: bool) -> list:
        env = RemoteVectorEnv(servers[1], "dmc/cartpole_balance", 3, observations="state",
                              seed=3, action_repeat=16, packed_timesteps=packed)
        try:
            assert env.session.packed == packed
            obs, _ = env.reset(seed=3)
            out = [obs]
            for _ in range(70):
                obs, rew, term, trunc, info = env.step(np.full((3, 1), 0.3, np.float32))
                out += [obs, rew, term, trunc, sorted(info)]
            return out
        finally:
            env.close()

    for x, y in zip(run(False), run(True), strict=True):
        assert np.array_equal(x, y)
