"""Integer (Discrete / MultiDiscrete) actions: the int64 action spec, `int_actions`, integral
float `actions` from older clients, the errors, and what reaches the Gymnasium env.

`gym/Cp3erTest*` are the Gymnasium ids that the test tasks module (fixtures/test_tasks.py)
registers: their state is [last action..., env steps], and they raise (an `error:`
truncation) on an action that is not of their space's own type."""

from __future__ import annotations

import grpc
import pytest
from envserver_testlib import code_of, open_session, pb2

C = grpc.StatusCode
MULTI = "gym/Cp3erTestMultiDiscrete-v0"  # MultiDiscrete([3, 4], start=[1, -2]), int32
START = "gym/Cp3erTestDiscreteStart-v0"  # Discrete(3, start=-1)


@pytest.fixture()
def opened(stub):
    """Opens and resets a state-only session (action_repeat 1); closed after the test."""
    sids: list[str] = []

    def open_(task: str, num_envs: int = 2) -> pb2.OpenSessionResponse:
        s = open_session(stub, task, num_envs=num_envs, seed=3, action_repeat=1,
                         observations=pb2.OBSERVATION_KIND_STATE)
        sids.append(s.session_id)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        return s

    yield open_
    for sid in sids:
        stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))


def step(stub, sid: str, **kw):
    return stub.Step(pb2.StepRequest(session_id=sid, **kw))


@pytest.mark.parametrize(
    ("task", "shape", "low", "high"),
    [
        ("gym/CartPole-v1", [], [0], [1]),  # Discrete(2): a scalar in [0, 1]
        (START, [], [-1], [1]),  # Discrete(3, start=-1)
        (MULTI, [2], [1, -2], [3, 1]),  # start[i] .. start[i] + nvec[i] - 1
    ],
)
def test_integer_action_spec(stub, opened, task, shape, low, high):
    s = opened(task, num_envs=1)
    for spec in (s.action_spec, s.task.action):
        assert spec.dtype == pb2.DTYPE_INT64
        assert list(spec.shape) == shape
        assert list(spec.minimum) == low and list(spec.maximum) == high


def test_continuous_spec_unchanged(stub, opened):
    s = opened("gym/Hopper-v5", num_envs=1)
    assert s.action_spec.dtype == pb2.DTYPE_FLOAT32 and list(s.action_spec.shape) == [3]
    assert len(step(stub, s.session_id, actions=[0.5, 0.0, -0.5]).timesteps) == 1


def test_env_gets_integers_of_its_own_type(stub, opened):
    """The echo envs raise unless they get a Python int (Discrete) or an int32 array
    (MultiDiscrete), so a clean step proves the type; the state proves the values."""
    s = opened(MULTI)
    ts = step(stub, s.session_id, int_actions=[1, -2, 3, 1]).timesteps
    assert [t.truncation_reason for t in ts] == ["", ""]
    assert [list(t.observation.state) for t in ts] == [[1, -2, 1], [3, 1, 1]]
    s = opened(START)
    ts = step(stub, s.session_id, int_actions=[-1, 1]).timesteps
    assert [t.truncation_reason for t in ts] == ["", ""]
    assert [list(t.observation.state) for t in ts] == [[-1, 1], [1, 1]]


def test_integral_float_actions_still_accepted(stub, opened):
    """A client written before DTYPE_INT64 sends the integers as floats: still works."""
    s = opened(MULTI)
    ts = step(stub, s.session_id, actions=[2.0, 0.0, 1.0, -1.0]).timesteps
    assert [t.truncation_reason for t in ts] == ["", ""]
    assert [list(t.observation.state)[:2] for t in ts] == [[2, 0], [1, -1]]
    s = opened("gym/CartPole-v1")
    ts = step(stub, s.session_id, actions=[0.0, 1.0]).timesteps
    assert [t.truncation_reason for t in ts] == ["", ""]


def test_cartpole_runs_an_episode(stub, opened):
    s = opened("gym/CartPole-v1", num_envs=1)
    for k in range(600):
        (t,) = step(stub, s.session_id, int_actions=[k % 2]).timesteps
        assert t.truncation_reason in ("", "time_limit")
        if t.step_type == pb2.STEP_TYPE_LAST:
            break
    assert t.step_type == pb2.STEP_TYPE_LAST and len(t.reset_observation.state) == 4


@pytest.mark.parametrize(
    ("task", "kw", "needles"),
    [
        ("gym/CartPole-v1", {"int_actions": [0, 2]},
         ["int_actions", "env 1", "= 2", "[0, 1]", "gym/CartPole-v1"]),
        ("gym/CartPole-v1", {"int_actions": [-1, 0]}, ["env 0", "= -1", "[0, 1]"]),
        (MULTI, {"int_actions": [1, -2, 3, 2]}, ["env 1", "element 1", "= 2", "[-2, 1]"]),
        (MULTI, {"int_actions": [0, 0, 1, 1]}, ["env 0", "element 0", "= 0", "[1, 3]"]),
        (MULTI, {"actions": [1.0, -2.0, 2.5, 0.0]},
         ["actions", "env 1", "element 0", "2.5", "not an integer", "[1, 3]"]),
        (MULTI, {"actions": [1.0, -2.0, 3.0, 1e30]}, ["env 1", "element 1", "[-2, 1]"]),
        (START, {"actions": [float("nan"), 0.0]}, ["env 0", "nan", "not an integer"]),
        (MULTI, {"int_actions": [1, -2, 3]}, ["int_actions", "got 3", "[2, 2]"]),
        (MULTI, {"int_actions": []}, ["int_actions", "got 0", "[2, 2]"]),
        (MULTI, {"int_actions": [1, 0, 1, 0], "actions": [1.0, 0.0, 1.0, 0.0]},
         ["both", "int_actions only"]),
        ("gym/Hopper-v5", {"int_actions": [0] * 6}, ["int_actions", "DTYPE_FLOAT32"]),
    ],
)
def test_bad_integer_actions(stub, opened, task, kw, needles):
    s = opened(task)
    code, msg = code_of(lambda: step(stub, s.session_id, **kw))
    assert code == C.INVALID_ARGUMENT, msg
    for n in needles:
        assert n in msg, (n, msg)
    # the session is unharmed
    good = {"gym/CartPole-v1": [0, 1], MULTI: [1, -2, 3, 1], START: [0, 0]}
    if task in good:
        assert len(step(stub, s.session_id, int_actions=good[task]).timesteps) == 2
