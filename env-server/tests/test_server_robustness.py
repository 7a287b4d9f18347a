"""Issue 12, server side: per-env step faults, seeds that share nothing, cleanup off grpcio's
polling thread, no orphan sessions, GetServerInfo and probes."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import grpc
import pytest
from envserver_testlib import ServerProcess, code_of, open_session, pb2, pb2_grpc, record

from cp3er_env_server.session import env_seed
from cp3er_env_server.testtasks import FAULT_BASE

C = grpc.StatusCode
STATE = pb2.OBSERVATION_KIND_STATE
BOTH = pb2.OBSERVATION_KIND_PIXELS_AND_STATE
MID, LAST = pb2.STEP_TYPE_MID, pb2.STEP_TYPE_LAST


# ------------------------------------------------------------------------------------------
# A fault in one env of a batched step


FAULTS = {1: "step", 2: "render", 3: "state", 4: "reset"}


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_fault_in_env_3_of_8_returns_8_timesteps(server, stub, kind):
    n, at = 8, 3
    s = open_session(stub, "test/faulty", num_envs=n, seed=1, action_repeat=1, observations=BOTH)
    seeds = [10 + i for i in range(n)]
    seeds[3] = FAULT_BASE + kind * 100 + at
    stub.Reset(pb2.ResetRequest(session_id=s.session_id, seeds=seeds))
    for _ in range(at - 1):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n)).timesteps
        assert [t.step_type for t in ts] == [MID] * n
    ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n)).timesteps
    assert [t.env_id for t in ts] == list(range(n))
    bad = ts[3]
    assert bad.step_type == LAST and bad.truncated and not bad.terminated
    assert bad.HasField("reset_observation"), "the env was rebuilt and reset"
    if kind == 4:  # the episode ended normally; its autoreset raised and the env was rebuilt
        assert bad.truncation_reason == "time_limit"
    else:
        assert bad.truncation_reason == (
            f"error: InjectedError: injected fault in {FAULTS[kind]} at env step {at}")
        assert bad.discount == 1.0
    assert len(bad.observation.pixels) == len(ts[0].observation.pixels)
    for t in ts[:3] + ts[4:]:
        assert t.step_type == MID and t.truncation_reason == "" and t.episode_step == at
    # the session keeps stepping, env 3 in a new episode
    for k in range(1, 6):
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n)).timesteps
        assert [t.step_type for t in ts] == [MID] * n
        assert ts[3].episode_step == k and ts[0].episode_step == at + k
    stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))
    assert server.alive()
    if kind == 4:
        assert "autoreset failed" in server.log()
    record(f"env_fault_{FAULTS[kind]}", f"an exception in `{FAULTS[kind]}` of env 3 of an "
           "8-env batched Step (test/faulty)", "1",
           "8 timesteps returned; env 3 truncated with reason "
           f"`{bad.truncation_reason}`, rebuilt and reset; the session steps on")


# ------------------------------------------------------------------------------------------
# Seeds


def test_env_seeds_of_nearby_session_seeds_are_disjoint():
    for s in list(range(300)) + [2**63 - 1, 2**64 - 2]:
        a = {env_seed(s, i) for i in range(256)}
        b = {env_seed(s + 1, i) for i in range(256)}
        assert len(a) == len(b) == 256
        assert not a & b, s
    # the documented formula: for seed 0, env 0 gets SplitMix64's well-known first output for
    # state 0 (0xE220A8397B1DCDAF), env 1 its second
    assert env_seed(0, 0) == 0xE220A8397B1DCDAF
    assert env_seed(0, 1) == 0x6E789E6AA1B965F4


def test_sessions_with_consecutive_seeds_share_no_env_seed(stub):
    n = 16
    obs = []
    for seed in (41, 42):
        s = open_session(stub, "dmc/cartpole_swingup", num_envs=n, seed=seed,
                         observations=STATE)
        assert s.seed == seed
        ts = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps
        obs.append([tuple(t.observation.state) for t in ts])
        stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))
    assert len(set(obs[0])) == n and not set(obs[0]) & set(obs[1])
    # an unseeded session reports the seed the server drew
    s = open_session(stub, "dmc/cartpole_swingup", observations=STATE)
    twin = open_session(stub, "dmc/cartpole_swingup", seed=s.seed, observations=STATE)
    a = stub.Reset(pb2.ResetRequest(session_id=s.session_id)).timesteps
    b = stub.Reset(pb2.ResetRequest(session_id=twin.session_id)).timesteps
    assert a == b
    for x in (s, twin):
        stub.CloseSession(pb2.CloseSessionRequest(session_id=x.session_id))
    record("seeds", "sessions seeded 41 and 42 (16 envs each), and env_seed over 302 x 256 "
           "nearby seeds", "2 sessions",
           "no env observation or env seed in common (before: env i+1 of one = env i of the "
           "other); an unseeded session echoes the seed it drew, which reproduces it")
