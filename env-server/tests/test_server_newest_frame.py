"""Issue 13 item 2: newest-frame-only sessions. A client that rebuilds the stacks by the rule of
env.proto's Observation.pixels gets, byte for byte, the stacks of a whole-stack session with the
same seed and actions: across autoresets, per-env step faults and physics failures."""

from __future__ import annotations

import numpy as np
import pytest
from envserver_testlib import SMALL, open_session, pb2
from fixtures.test_tasks import FAULT_BASE

PIXELS = pb2.OBSERVATION_KIND_PIXELS
BOTH = pb2.OBSERVATION_KIND_PIXELS_AND_STATE
FIRST, MID, LAST = pb2.STEP_TYPE_FIRST, pb2.STEP_TYPE_MID, pb2.STEP_TYPE_LAST
FRAME = 3 * SMALL * SMALL


class Stacks:
    """The client's side of the rule, written from env.proto's text (not from the server)."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.stack: dict[int, bytes] = {}

    def take(self, env: int, pixels: bytes, new_episode: bool) -> bytes:
        if len(pixels) == self.k * FRAME:  # the whole stack
            self.stack[env] = pixels
        elif len(pixels) != FRAME:
            raise AssertionError(f"pixels of {len(pixels)} bytes")
        elif new_episode:  # FIRST or reset_observation: k copies
            self.stack[env] = pixels * self.k
        else:  # MID or LAST: drop the oldest, append
            self.stack[env] = self.stack[env][FRAME:] + pixels
        return self.stack[env]


def session_pair(stub, task: str, n: int, k: int, seeds: list[int], kind=BOTH, **kw):
    out = []
    for newest in (False, True):
        s = open_session(stub, task, num_envs=n, seed=9, frame_stack=k, observations=kind,
                         newest_frame_only=newest, **kw)
        assert s.newest_frame_only == newest
        out.append(s)
    return out


def step_both(stub, whole, newest, actions):
    return [list(stub.Step(pb2.StepRequest(session_id=s.session_id, actions=actions)).timesteps)
            for s in (whole, newest)]


@pytest.mark.parametrize("task,seeds,steps,repeat,wholes,resets", [
    # env 1 raises in step at env step 3, env 2 in render at env step 16 (each truncated and
    # rebuilt); every env then reaches the 1000-step time limit (autoreset)
    ("test/faulty", [5, FAULT_BASE + 103, FAULT_BASE + 216], 66, 16, 2, 5),
    # env 1 (odd seed) gets a non-finite state at its 5th env step (physics failure)
    ("test/unstable", [0, 1, 2], 8, 1, 1, 1),
])
def test_rebuilt_stacks_equal_the_whole_stacks(stub, task, seeds, steps, repeat, wholes, resets):
    n, k = len(seeds), 3
    whole, newest = session_pair(stub, task, n, k, seeds, action_repeat=repeat)
    client = Stacks(k)
    a = [list(stub.Reset(pb2.ResetRequest(session_id=s.session_id, seeds=seeds)).timesteps)
         for s in (whole, newest)]
    for w, m in zip(*a, strict=True):
        assert m.step_type == FIRST and len(m.observation.pixels) == FRAME
        assert client.take(m.env_id, m.observation.pixels, True) == w.observation.pixels
    rng = np.random.default_rng(0)
    seen_whole = seen_reset = 0
    for _ in range(steps):
        acts = rng.uniform(-1, 1, n).astype(np.float32).tolist()
        for w, m in zip(*step_both(stub, whole, newest, acts), strict=True):
            assert (w.step_type, w.reward, w.truncation_reason) == (
                m.step_type, m.reward, m.truncation_reason)
            seen_whole += len(m.observation.pixels) == k * FRAME
            assert client.take(m.env_id, m.observation.pixels, False) == w.observation.pixels
            assert m.HasField("reset_observation") == w.HasField("reset_observation")
            if m.HasField("reset_observation"):
                seen_reset += 1
                assert len(m.reset_observation.pixels) == FRAME
                got = client.take(m.env_id, m.reset_observation.pixels, True)
                assert got == w.reset_observation.pixels
                assert list(m.reset_observation.state) == list(w.reset_observation.state)
    # the failed envs sent their unchanged stacks whole; the autoresets were all seen
    assert (seen_whole, seen_reset) == (wholes, resets)


def test_a_step_carries_one_frame_per_env(stub):
    n, k = 4, 3
    whole, newest = session_pair(stub, "dmc/cartpole_swingup", n, k, [], kind=PIXELS)
    for s in (whole, newest):
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    w, m = (stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n))
            for s in (whole, newest))
    per_env = m.ByteSize() / n
    assert per_env <= 1.05 * FRAME, (per_env, FRAME)
    assert w.ByteSize() / n >= k * FRAME


def test_the_option_is_off_for_state_sessions(stub):
    s = open_session(stub, "dmc/cartpole_swingup", observations=pb2.OBSERVATION_KIND_STATE,
                     newest_frame_only=True)
    assert not s.newest_frame_only
