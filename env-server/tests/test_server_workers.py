"""Issue 13, item 3: env worker processes (`--workers N`). The observations do not depend on N,
a fault in one env stays in its env, and a worker process that dies takes only its sessions."""

from __future__ import annotations

import os
import signal
import threading
import time

import grpc
import numpy as np
import psutil
import pytest
from envserver_testlib import TEST_TASKS, ServerProcess, code_of, open_session, pb2, record
from fixtures.test_tasks import FAULT_BASE

from cp3er_env_server.budget import shard_sizes
from cp3er_env_server.pool import usable_cpus

C = grpc.StatusCode
STATE = pb2.OBSERVATION_KIND_STATE
BOTH = pb2.OBSERVATION_KIND_PIXELS_AND_STATE


def test_shard_sizes():
    assert shard_sizes(64, 2) == [32, 32]
    assert shard_sizes(5, 2) == [3, 2]
    assert shard_sizes(1, 4) == [1]
    assert shard_sizes(7, 3) == [3, 2, 2]
    assert sum(shard_sizes(255, 16)) == 255


def test_usable_cpus_follow_affinity_and_cgroup_quota(tmp_path):
    cores = len(os.sched_getaffinity(0))
    assert usable_cpus(str(tmp_path)) == cores  # no cgroup files: the affinity
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert usable_cpus(str(tmp_path)) == cores
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # half a core: one worker
    assert usable_cpus(str(tmp_path)) == 1
    (tmp_path / "cpu.max").write_text("150000 100000\n")  # 1.5 cores: 2 (if the affinity has)
    assert usable_cpus(str(tmp_path)) == min(cores, 2)


def _script(stub) -> list[bytes]:
    """Every response of a fixed sequence of calls, serialized: two sessions (states with
    autoresets; pixels and states), all envs and subsets of them, in and out of shard order,
    seeded and unseeded resets."""
    out: list[bytes] = []
    rng = np.random.default_rng(0)
    for task, kind, n, steps in (("synthetic/point_reach", STATE, 5, 120),
                                 ("dmc/cartpole_balance", BOTH, 3, 8)):
        s = open_session(stub, task, num_envs=n, seed=11, observations=kind)
        sid, dim = s.session_id, s.action_spec.shape[0]
        lo, hi = np.asarray(s.action_spec.minimum), np.asarray(s.action_spec.maximum)

        def act(k: int, lo=lo, hi=hi, dim=dim) -> np.ndarray:
            return rng.uniform(lo, hi, (k, dim)).astype(np.float32).ravel()

        out.append(stub.Reset(pb2.ResetRequest(session_id=sid)).SerializeToString())
        for t in range(steps):
            out.append(stub.Step(pb2.StepRequest(session_id=sid, actions=act(n)),
                                 timeout=60).SerializeToString())
            if t == steps // 2:
                ids = [n - 1, 0, 1]  # across shards, out of their order
                r = stub.Step(pb2.StepRequest(session_id=sid, env_ids=ids, actions=act(3)))
                assert [x.env_id for x in r.timesteps] == ids
                out.append(r.SerializeToString())
                r = stub.Reset(pb2.ResetRequest(session_id=sid, env_ids=[n - 1, 1],
                                                seeds=[5, 6]))
                assert [x.env_id for x in r.timesteps] == [n - 1, 1]
                out.append(r.SerializeToString())
        stream = list(stub.StepStream(iter(
            [pb2.StepRequest(session_id=sid, actions=act(n)) for _ in range(4)])))
        out += [r.SerializeToString() for r in stream]
        stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))
    return out


@pytest.mark.timeout(300)
def test_observations_do_not_depend_on_the_number_of_workers():
    got = {}
    for workers in ("1", "2", "3"):
        srv = ServerProcess("--workers", workers)
        try:
            got[workers] = _script(srv.stub())
            if workers != "1":
                assert f"env worker processes: {workers}" in srv.log()
        finally:
            assert srv.stop() == 0
    ends = sum(1 for data in got["1"] for t in pb2.StepResponse.FromString(data).timesteps
               if t.step_type == pb2.STEP_TYPE_LAST)
    assert ends >= 5, "the script must cross autoresets"
    assert got["2"] == got["1"] and got["3"] == got["1"]
    record("workers_determinism", "the same calls (states with autoresets; pixels and states; "
           "env subsets across shards; seeded resets; StepStream) on servers with --workers 1, 2 "
           "and 3", f"{len(got['1'])} responses each",
           f"byte-identical responses at every worker count ({ends} episode ends)")


def _workers(srv: ServerProcess) -> dict[int, psutil.Process]:
    """The env worker processes of a server, by index."""
    out = {}
    for p in psutil.Process(srv.proc.pid).children():
        cmd = p.cmdline()
        if "cp3er_env_server.pool" in cmd:
            out[int(cmd[cmd.index("--index") + 1])] = p
    return out


@pytest.mark.timeout(240)
def test_fault_in_one_env_of_a_sharded_session():
    """A fault in env 5 of 8 over 2 workers: 8 timesteps, env 5 rebuilt; GetServerInfo counts
    the rebuild (made in a worker process)."""
    srv = ServerProcess("--workers", "2", *TEST_TASKS)
    try:
        stub = srv.stub()
        n, at = 8, 2
        s = open_session(stub, "test/faulty", num_envs=n, seed=1, action_repeat=1,
                         observations=STATE)
        seeds = [10 + i for i in range(n)]
        seeds[5] = FAULT_BASE + 100 + at  # raises in step at env step 2
        stub.Reset(pb2.ResetRequest(session_id=s.session_id, seeds=seeds))
        for _ in range(at):
            ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n)).timesteps
        assert [t.env_id for t in ts] == list(range(n))
        assert ts[5].step_type == pb2.STEP_TYPE_LAST and ts[5].HasField("reset_observation")
        assert "InjectedError" in ts[5].truncation_reason
        assert all(t.step_type == pb2.STEP_TYPE_MID for t in ts[:5] + ts[6:])
        u = stub.GetServerInfo(pb2.GetServerInfoRequest()).usage
        assert u.envs_rebuilt == 1 and u.envs == n
        # the workers' RSS counts: more than this process alone
        assert u.rss_bytes > psutil.Process(srv.proc.pid).memory_info().rss
    finally:
        assert srv.stop() == 0


@pytest.mark.timeout(240)
def test_a_dead_worker_fails_its_sessions_and_is_restarted():
    srv = ServerProcess("--workers", "2", *TEST_TASKS)
    try:
        stub = srv.stub()
        workers = _workers(srv)
        assert sorted(workers) == [0, 1]
        # Placement: least-loaded first. `slow` (1 env) on worker 0, `other` (1 env) on
        # worker 1, `both` (2 envs) on both.
        slow = open_session(stub, "test/faulty", seed=0, action_repeat=1, observations=STATE)
        other = open_session(stub, "dmc/cartpole_balance", observations=STATE)
        both = open_session(stub, "dmc/cartpole_balance", num_envs=2, observations=STATE)
        # kind 5: every env step from the first takes 2 s
        stub.Reset(pb2.ResetRequest(session_id=slow.session_id, seeds=[FAULT_BASE + 501]))
        for s in (other, both):
            stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        assert "worker processes 0 (envs 0..0)" in srv.log()
        box = {}

        def slow_step():
            box["r"] = code_of(lambda: stub.Step(
                pb2.StepRequest(session_id=slow.session_id, actions=[0.0]), timeout=30))

        t = threading.Thread(target=slow_step)
        t.start()
        time.sleep(0.7)  # the slow step runs in worker 0
        pid0 = workers[0].pid
        os.kill(pid0, signal.SIGKILL)
        t.join(30)
        code, msg = box["r"]
        assert code == C.UNAVAILABLE and f"env worker 0 (pid {pid0}) died" in msg, (code, msg)
        assert "killed by signal 9" in msg and "while running this call" in msg
        # Later calls of the sessions it held say why: UNAVAILABLE naming the worker at once
        # ("is not running" until the server has marked its sessions lost), then "was lost".
        for s, n in ((slow, 1), (both, 2)):
            deadline = time.monotonic() + 10
            while True:
                code, msg = code_of(lambda s=s, n=n: stub.Step(
                    pb2.StepRequest(session_id=s.session_id, actions=[0.0] * n), timeout=10))
                assert code == C.UNAVAILABLE and "env worker 0" in msg, (code, msg)
                if "was lost" in msg or time.monotonic() > deadline:
                    break
                time.sleep(0.1)
            assert "was lost" in msg, msg
        # The other session keeps serving.
        for _ in range(5):
            ts = stub.Step(pb2.StepRequest(session_id=other.session_id, actions=[0.0]),
                           timeout=10).timesteps
            assert len(ts) == 1
        u = stub.GetServerInfo(pb2.GetServerInfoRequest()).usage
        assert u.sessions == 1 and u.envs == 1, u
        # Worker 0 is started again: a new 2-env session uses both workers.
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            w = _workers(srv)
            if 0 in w and w[0].pid != pid0:
                break
            time.sleep(0.2)
        assert _workers(srv)[0].pid != pid0
        again = open_session(stub, "dmc/cartpole_balance", num_envs=2, observations=STATE)
        stub.Reset(pb2.ResetRequest(session_id=again.session_id), timeout=60)
        ts = stub.Step(pb2.StepRequest(session_id=again.session_id, actions=[0.0] * 2),
                       timeout=10).timesteps
        assert [x.env_id for x in ts] == [0, 1]
        assert srv.alive()
        record("worker_kill", "SIGKILL of env worker process 0 (of 2) during a 2 s Step; 3 "
               "sessions: one on each worker, one on both", "1",
               "the Step in flight: UNAVAILABLE naming the worker, its pid and the signal; "
               "later calls of its 2 sessions: UNAVAILABLE (lost); the session on worker 1 "
               "steps on; the worker restarted and a new 2-env session steps")
    finally:
        assert srv.stop() == 0
