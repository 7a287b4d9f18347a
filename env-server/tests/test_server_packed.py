"""Issue 13 item 1: packed timesteps (`packed_timesteps`, TimestepBatch). A session opened packed
and one opened unpacked with the same seed and actions give the same timesteps, decoded here
from env.proto's text (not from the server's code): across autoresets, per-env step faults,
physics failures, newest-frame mode, `--workers 2` sharding, out-of-order env ids, StepStream
and info values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from envserver_testlib import SMALL, TEST_TASKS, ServerProcess, open_session, pb2
from fixtures.test_tasks import FAULT_BASE

STATE = pb2.OBSERVATION_KIND_STATE
BOTH = pb2.OBSERVATION_KIND_PIXELS_AND_STATE
FRAME = 3 * SMALL * SMALL


@pytest.fixture(scope="module", params=["1", "2"])
def stub(request):
    srv = ServerProcess(*TEST_TASKS, "--workers", request.param)
    try:
        yield srv.stub()
    finally:
        assert srv.stop() == 0


def canon(ts) -> tuple:
    """A Timestep message as comparable values."""
    def obs(o):
        return (bytes(o.pixels), tuple(np.float32(o.state).tolist()))

    return (ts.env_id, ts.step_type, np.float32(ts.reward).item(),
            np.float32(ts.discount).item(), ts.terminated, ts.truncated, ts.episode_step,
            ts.truncation_reason, obs(ts.observation),
            obs(ts.reset_observation) if ts.HasField("reset_observation") else None,
            tuple(sorted(ts.info.items())))


def unpack(b, session) -> list[tuple]:
    """A TimestepBatch decoded by the text of env.proto into `canon`'s tuples."""
    n = len(b.env_ids)
    for name in ("rewards", "discounts", "episode_steps"):
        assert len(getattr(b, name)) == n, name
    assert len(b.step_types) == n and len(b.flags) == n
    spec = {s.name: list(s.shape) for s in session.observation_specs}
    stack = int(np.prod(spec["pixels"])) if "pixels" in spec else 0
    frame = stack // max(session.frame_stack, 1)
    dim = spec["state"][0] if "state" in spec else 0
    reset_len = frame if session.newest_frame_only else stack
    keys = list(b.info_keys)
    infos = np.asarray(b.infos, dtype=np.float64).reshape(n, len(keys))
    states = np.asarray(b.states, dtype=np.float32).reshape(n, dim)
    m = sum(1 for f in b.flags if f & 4)
    reset_states = np.asarray(b.reset_states, dtype=np.float32).reshape(m, dim)
    assert len(b.reset_pixels) == m * reset_len
    out, px, r = [], 0, 0
    for k in range(n):
        f = b.flags[k]
        assert f & ~15 == 0
        length = (stack if f & 8 else frame) if stack else 0
        pixels = bytes(b.pixels[px:px + length])
        px += length
        reset = None
        if f & 4:
            reset = (bytes(b.reset_pixels[r * reset_len:(r + 1) * reset_len]),
                     tuple(reset_states[r].tolist()))
            r += 1
        info = tuple(sorted((key, float(v)) for key, v in zip(keys, infos[k], strict=True)
                            if not math.isnan(v)))
        e = b.env_ids[k]
        out.append((e, b.step_types[k], np.float32(b.rewards[k]).item(),
                    np.float32(b.discounts[k]).item(), bool(f & 1), bool(f & 2),
                    b.episode_steps[k], b.truncation_reasons.get(e, ""),
                    (pixels, tuple(states[k].tolist())), reset, info))
    assert px == len(b.pixels)
    assert set(b.truncation_reasons) <= set(b.env_ids)
    return out


def pair(stub, task: str, n: int, **kw):
    out = []
    for packed in (False, True):
        s = open_session(stub, task, num_envs=n, seed=9, packed_timesteps=packed, **kw)
        assert s.packed_timesteps == packed
        out.append(s)
    return out


def both(stub, unpacked, packed, call: str, **kw) -> list[list[tuple]]:
    req = pb2.StepRequest if call == "Step" else pb2.ResetRequest
    u = getattr(stub, call)(req(session_id=unpacked.session_id, **kw), timeout=60)
    p = getattr(stub, call)(req(session_id=packed.session_id, **kw), timeout=60)
    assert not u.HasField("batch") and len(u.timesteps) > 0  # unpacked: as before the option
    assert p.HasField("batch") and len(p.timesteps) == 0
    return [[canon(t) for t in u.timesteps], unpack(p.batch, packed)]


@pytest.mark.parametrize("task,seeds,steps,repeat,newest", [
    # env 1 raises in step at env step 3, env 2 in render at env step 16, env 3 ends at env
    # step 7 and its autoreset raises (each truncated and rebuilt); every env then reaches the
    # 1000-step time limit (autoreset)
    ("test/faulty", [5, FAULT_BASE + 103, FAULT_BASE + 216, FAULT_BASE + 407], 66, 16, False),
    ("test/faulty", [5, FAULT_BASE + 103, FAULT_BASE + 216, FAULT_BASE + 407], 66, 16, True),
    # env 1 (odd seed) gets a non-finite state at its 5th env step (physics failure)
    ("test/unstable", [0, 1, 2], 8, 1, True),
])
def test_packed_timesteps_equal_the_unpacked_ones(stub, task, seeds, steps, repeat, newest):
    n = len(seeds)
    unpacked, packed = pair(stub, task, n, frame_stack=3, action_repeat=repeat,
                            observations=BOTH, image_size=SMALL, newest_frame_only=newest)
    assert packed.newest_frame_only == newest
    u, p = both(stub, unpacked, packed, "Reset", seeds=seeds)
    assert u == p
    rng = np.random.default_rng(0)
    reasons, resets, wholes = set(), 0, 0
    for t in range(steps):
        acts = rng.uniform(-1, 1, n).astype(np.float32).tolist()
        u, p = both(stub, unpacked, packed, "Step", actions=acts)
        assert u == p, t
        reasons |= {x[7].split(":")[0] for x in p if x[7]}
        resets += sum(x[9] is not None for x in p)
        wholes += sum(len(x[8][0]) == 3 * FRAME for x in p)
    assert reasons == ({"error", "time_limit"} if task == "test/faulty" else {"physics"})
    assert resets >= (n + 3 if task == "test/faulty" else 1)
    if newest:  # the failed steps sent whole stacks, the others one frame
        assert 0 < wholes < steps * n


def test_out_of_order_env_ids_and_the_stream(stub):
    n = 5  # over 2 workers: shards [0, 1, 2] and [3, 4]
    unpacked, packed = pair(stub, "dmc/cartpole_balance", n, observations=BOTH)
    u, p = both(stub, unpacked, packed, "Reset")
    assert u == p
    for ids in ([4, 0, 1], [3, 2], [1, 0], [4, 3, 2, 1, 0]):
        acts = np.linspace(-1, 1, len(ids)).astype(np.float32).tolist()
        u, p = both(stub, unpacked, packed, "Step", env_ids=ids, actions=acts)
        assert [x[0] for x in p] == ids
        assert u == p
    u, p = both(stub, unpacked, packed, "Reset", env_ids=[4, 1], seeds=[3, 4])
    assert [x[0] for x in p] == [4, 1] and u == p
    reqs = [np.full(n, a, np.float32).tolist() for a in (-0.5, 0.5, 1.0)]
    got = []
    for s in (unpacked, packed):
        resps = list(stub.StepStream(iter(
            [pb2.StepRequest(session_id=s.session_id, actions=a) for a in reqs]), timeout=60))
        got.append([[canon(t) for t in r.timesteps] if s is unpacked else unpack(r.batch, s)
                    for r in resps])
    assert got[0] == got[1] and len(got[1]) == 3


def test_info_values_and_wire_bytes(stub):
    # Gymnasium's Hopper reports its info (x_position, ...) every step
    unpacked, packed = pair(stub, "gym/Hopper-v5", 3, observations=STATE)
    both(stub, unpacked, packed, "Reset")
    seen = 0
    for t in range(30):
        acts = np.full(9, math.sin(t), np.float32).tolist()
        u, p = both(stub, unpacked, packed, "Step", actions=acts)
        assert u == p
        seen += sum(len(x[10]) for x in p)
    assert seen >= 30 * 3 * 5
    # 8 envs of states: the packed reply is smaller
    unpacked, packed = pair(stub, "dmc/cheetah_run", 8, observations=STATE)
    sizes = []
    for s in (unpacked, packed):
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        r = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * 48))
        sizes.append(r.ByteSize())
    assert sizes[1] < sizes[0], sizes
