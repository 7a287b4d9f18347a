"""`OpenSessionRequest.render_quality` (env.proto, RenderQuality): FAST frames are drawn without
shadows and multisampling, reproducibly, and close to the SUITE frames; UNSPECIFIED takes the
server's --render-quality; a session without pixels echoes UNSPECIFIED; a value outside the enum
is INVALID_ARGUMENT naming the field; and a session split over env worker processes draws the
same FAST frames as one in the server's own process. (The tests' servers default to FAST:
envserver_testlib.TEST_RENDER_QUALITY; here SUITE is asked for by name or by a server's flag.)"""

from __future__ import annotations

import grpc
import numpy as np
import pytest
from envserver_testlib import ServerProcess, code_of, open_session, pb2

SUITE, FAST = pb2.RENDER_QUALITY_SUITE, pb2.RENDER_QUALITY_FAST
STEPS = 6


def frames(stub, task: str, quality: int, n: int = 2, seed: int = 3) -> tuple[int, np.ndarray]:
    """The echoed quality and the pixels of `STEPS` steps of a fixed action sequence."""
    s = open_session(stub, task, num_envs=n, seed=seed, image_size=32, render_quality=quality)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id), timeout=60)
    dim = int(np.prod(s.action_spec.shape))
    out = []
    for t in range(STEPS):
        acts = np.full(n * dim, np.sin(t), np.float32).tolist()
        r = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=acts), timeout=60)
        out += [np.frombuffer(ts.observation.pixels, np.uint8) for ts in r.timesteps]
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id), timeout=60)
    return s.render_quality, np.stack(out).astype(np.int16)


@pytest.mark.parametrize("task", ["dmc/cartpole_balance", "metaworld/reach-v3"])
def test_fast_frames_are_reproducible_and_close_to_the_suites(stub, task) -> None:
    q_suite, suite = frames(stub, task, SUITE)
    q_fast, fast = frames(stub, task, FAST)
    assert (q_suite, q_fast) == (SUITE, FAST)
    assert (frames(stub, task, FAST)[1] == fast).all()  # same seed and actions: same frames
    diff = np.abs(fast - suite).mean()
    # no shadows, aliased edges: a little off (here about 2 for cartpole, 11 for reach-v3),
    # not another scene
    assert 0.05 < diff < 20.0, diff
    # The unspecified quality is the server's default: FAST on the tests' servers
    # (envserver_testlib.TEST_RENDER_QUALITY)
    q, default = frames(stub, task, pb2.RENDER_QUALITY_UNSPECIFIED)
    assert q == FAST and (default == fast).all()


def test_the_server_default_and_sessions_without_pixels() -> None:
    suite_default = ServerProcess("--render-quality", "suite", "--workers", "2")
    one = ServerProcess("--render-quality", "fast", "--workers", "1")
    try:
        two = suite_default.stub()
        q, suite = frames(two, "dmc/cartpole_balance", pb2.RENDER_QUALITY_UNSPECIFIED, n=3)
        assert q == SUITE
        q, fast = frames(one.stub(), "dmc/cartpole_balance", pb2.RENDER_QUALITY_UNSPECIFIED, n=3)
        assert q == FAST and not (fast == suite).all()
        # 3 envs over 2 worker processes draw what one process draws (the quality travels in
        # the shards' options)
        assert (frames(two, "dmc/cartpole_balance", FAST, n=3)[1] == fast).all()
        s = open_session(two, "dmc/cartpole_balance", observations=pb2.OBSERVATION_KIND_STATE,
                         render_quality=FAST)
        assert s.render_quality == pb2.RENDER_QUALITY_UNSPECIFIED  # nothing is drawn
    finally:
        assert suite_default.stop() == 0
        assert one.stop() == 0


def test_an_unknown_quality_is_invalid_argument(stub) -> None:
    code, msg = code_of(lambda: open_session(stub, "dmc/cartpole_balance", render_quality=7))
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert "render_quality" in msg and "SUITE (1), FAST (2)" in msg, msg
