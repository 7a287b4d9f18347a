"""Every bad input of issue 3 gets the proto's status code and a message naming the field."""

from __future__ import annotations

import math

import grpc
import pytest
from envserver_testlib import ServerProcess, code_of, open_session, pb2, pb2_grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

C = grpc.StatusCode


@pytest.fixture(scope="module")
def cheetah(stub):
    """A reset 2-env state-only cheetah session (action_dim 6)."""
    s = open_session(stub, "dmc/cheetah_run", num_envs=2, seed=1,
                     observations=pb2.OBSERVATION_KIND_STATE)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    return s.session_id


def step(stub, sid, actions, env_ids=()):
    return stub.Step(pb2.StepRequest(session_id=sid, actions=actions, env_ids=env_ids))


def still_serving(server, stub, sid):
    assert server.alive()
    r = step(stub, sid, [0.0] * 12)
    assert len(r.timesteps) == 2
    h = health_pb2_grpc.HealthStub(server.channel())
    assert h.Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING


def test_unknown_task_names_close_matches(server, stub, cheetah):
    code, msg = code_of(lambda: open_session(stub, "dmc/cheetah_rn"))
    assert code == C.NOT_FOUND
    assert "dmc/cheetah_run" in msg and "task" in msg
    code, msg = code_of(lambda: open_session(stub, "metaworld/hammer-v2"))
    assert code == C.NOT_FOUND and "metaworld/hammer-v3" in msg
    code, msg = code_of(lambda: open_session(stub, "gym/Hoper-v5"))
    assert code == C.NOT_FOUND and "gym/Hopper-v5" in msg
    still_serving(server, stub, cheetah)


def test_unknown_and_closed_session(server, stub, cheetah):
    for call in (
        lambda: step(stub, "nope", [0.0] * 6),
        lambda: stub.Reset(pb2.ResetRequest(session_id="nope")),
        lambda: stub.CloseSession(pb2.CloseSessionRequest(session_id="nope")),
        lambda: step(stub, "", []),
    ):
        code, msg = code_of(call)
        assert code == C.NOT_FOUND and "session_id" in msg
    s = open_session(stub, "dmc/cartpole_balance", observations=pb2.OBSERVATION_KIND_STATE)
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))
    code, _ = code_of(lambda: stub.Reset(pb2.ResetRequest(session_id=s.session_id)))
    assert code == C.NOT_FOUND
    code, _ = code_of(lambda: stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id)))
    assert code == C.NOT_FOUND
    still_serving(server, stub, cheetah)


@pytest.mark.parametrize("n", [0, 5, 11, 13, 600])
def test_wrong_action_count(server, stub, cheetah, n):
    code, msg = code_of(lambda: step(stub, cheetah, [0.0] * n))
    assert code == C.INVALID_ARGUMENT
    assert "actions" in msg and "[2, 6]" in msg
    still_serving(server, stub, cheetah)


def test_wrong_count_for_chosen_envs(server, stub, cheetah):
    code, msg = code_of(lambda: step(stub, cheetah, [0.0] * 12, env_ids=[1]))
    assert code == C.INVALID_ARGUMENT and "[1, 6]" in msg
    assert len(step(stub, cheetah, [0.0] * 6, env_ids=[1]).timesteps) == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_actions(server, stub, cheetah, bad):
    a = [0.0] * 12
    a[7] = bad
    code, msg = code_of(lambda: step(stub, cheetah, a))
    assert code == C.INVALID_ARGUMENT and "finite" in msg and "[1, 1]" in msg
    still_serving(server, stub, cheetah)


@pytest.mark.parametrize("bad", [1.0001, -1.5, 1e30])
def test_out_of_bounds_actions(server, stub, cheetah, bad):
    a = [0.0] * 12
    a[3] = bad
    code, msg = code_of(lambda: step(stub, cheetah, a))
    assert code == C.INVALID_ARGUMENT and "bounds" in msg and "[-1.0, 1.0]" in msg
    still_serving(server, stub, cheetah)


def test_bounds_are_inclusive(stub, cheetah):
    assert len(step(stub, cheetah, [1.0] * 6 + [-1.0] * 6).timesteps) == 2


def test_bad_env_ids_and_seeds(server, stub, cheetah):
    code, msg = code_of(lambda: step(stub, cheetah, [0.0] * 6, env_ids=[2]))
    assert code == C.INVALID_ARGUMENT and "env_ids" in msg and "0..1" in msg
    code, msg = code_of(lambda: step(stub, cheetah, [0.0] * 12, env_ids=[1, 1]))
    assert code == C.INVALID_ARGUMENT and "repeated" in msg
    code, msg = code_of(lambda: stub.Reset(pb2.ResetRequest(session_id=cheetah, seeds=[1])))
    assert code == C.INVALID_ARGUMENT and "seeds" in msg
    still_serving(server, stub, cheetah)


def test_step_before_reset(server, stub, cheetah):
    s = open_session(stub, "dmc/cheetah_run", num_envs=2, observations=pb2.OBSERVATION_KIND_STATE)
    code, msg = code_of(lambda: step(stub, s.session_id, [0.0] * 12))
    assert code == C.FAILED_PRECONDITION and "Reset" in msg
    stub.Reset(pb2.ResetRequest(session_id=s.session_id, env_ids=[0]))
    code, msg = code_of(lambda: step(stub, s.session_id, [0.0] * 12))
    assert code == C.FAILED_PRECONDITION and "env 1" in msg
    assert len(step(stub, s.session_id, [0.0] * 6, env_ids=[0]).timesteps) == 1
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))


@pytest.mark.parametrize(
    ("field", "value", "allowed"),
    [("num_envs", 257, "1..256"), ("frame_stack", 17, "1..16"), ("action_repeat", 99, "1..16"),
     ("image_size", 8, "16..512"), ("image_size", 4096, "16..512")],
)
def test_option_out_of_range(server, stub, cheetah, field, value, allowed):
    code, msg = code_of(lambda: open_session(stub, "dmc/cheetah_run", **{field: value}))
    assert code == C.INVALID_ARGUMENT and field in msg and allowed in msg
    still_serving(server, stub, cheetah)


def test_unknown_camera(server, stub, cheetah):
    code, msg = code_of(lambda: open_session(stub, "dmc/cheetah_run", camera="nosuchcam"))
    assert code == C.INVALID_ARGUMENT and "camera" in msg
    code, msg = code_of(lambda: open_session(stub, "dmc/cheetah_run", camera="42"))
    assert code == C.INVALID_ARGUMENT and "camera" in msg
    code, _ = code_of(lambda: open_session(stub, "dmc/cheetah_run", observations=7))
    assert code == C.INVALID_ARGUMENT
    still_serving(server, stub, cheetah)


def test_too_many_sessions():
    srv = ServerProcess("--max-sessions", "2")
    try:
        stub = srv.stub()
        state = pb2.OBSERVATION_KIND_STATE
        a = open_session(stub, "dmc/cartpole_balance", observations=state)
        open_session(stub, "dmc/cartpole_balance", observations=state)
        code, msg = code_of(lambda: open_session(stub, "dmc/cartpole_balance", observations=state))
        assert code == C.RESOURCE_EXHAUSTED and "max-sessions" in msg
        stub.CloseSession(pb2.CloseSessionRequest(session_id=a.session_id))
        open_session(stub, "dmc/cartpole_balance", observations=state)
        assert srv.alive()
    finally:
        assert srv.stop() == 0


def test_oversized_messages():
    srv = ServerProcess("--max-message-bytes", "100000")
    try:
        stub = srv.stub()
        # A request over the limit: gRPC itself refuses it.
        s = open_session(stub, "dmc/cheetah_run", observations=pb2.OBSERVATION_KIND_STATE)
        code, _ = code_of(lambda: step(stub, s.session_id, [0.0] * 50_000))
        assert code == C.RESOURCE_EXHAUSTED
        # A session whose responses could not fit.
        code, msg = code_of(lambda: open_session(stub, "dmc/cheetah_run", num_envs=8,
                                                 image_size=84))
        assert code == C.RESOURCE_EXHAUSTED and "max-message-bytes" in msg
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        assert len(step(stub, s.session_id, [0.0] * 6).timesteps) == 1
        assert srv.alive()
    finally:
        assert srv.stop() == 0


def test_stream_error_ends_stream_and_session_survives(server, stub, cheetah):
    def reqs():
        yield pb2.StepRequest(session_id=cheetah, actions=[0.0] * 12)
        yield pb2.StepRequest(session_id=cheetah, actions=[0.0] * 3)
        yield pb2.StepRequest(session_id=cheetah, actions=[0.0] * 12)

    got = []
    with pytest.raises(grpc.RpcError) as e:
        for r in stub.StepStream(reqs()):
            got.append(r)
    assert e.value.code() == C.INVALID_ARGUMENT and "[2, 6]" in e.value.details()
    assert len(got) == 1
    still_serving(server, stub, cheetah)


def test_health_and_reflection(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    ch = server.channel()
    r = reflection_pb2_grpc.ServerReflectionStub(ch)
    resp = next(iter(r.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(
        list_services="")]))))
    names = {s.name for s in resp.list_services_response.service}
    assert "cp3er.env.v1.EnvService" in names and "grpc.health.v1.Health" in names
    h = health_pb2_grpc.HealthStub(ch)
    req = health_pb2.HealthCheckRequest(service="cp3er.env.v1.EnvService")
    assert h.Check(req).status == health_pb2.HealthCheckResponse.SERVING
    assert isinstance(pb2_grpc.EnvServiceStub(ch), pb2_grpc.EnvServiceStub)


def test_stream_answers_every_request_before_a_bad_one(stub, cheetah):
    """Pipelined: the requests read before an invalid one are all answered, in order."""
    good = [pb2.StepRequest(session_id=cheetah, actions=[0.0] * 12) for _ in range(6)]
    got = []
    with pytest.raises(grpc.RpcError) as e:
        for r in stub.StepStream(iter([*good, pb2.StepRequest(session_id=cheetah,
                                                              actions=[math.nan] * 12)])):
            got.append(r)
    assert e.value.code() == C.INVALID_ARGUMENT and "finite" in e.value.details()
    assert len(got) == 6
    steps = [r.timesteps[0].episode_step for r in got]
    assert steps == sorted(steps) and len(set(steps)) == 6
