"""Issue 12, item 1: the resource budget. No request can take the server over its envs or its
memory: OpenSession is admitted against each task's measured memory per env."""

from __future__ import annotations

import collections
import os
import re
import tempfile
import threading
import time

import grpc
import psutil
import pytest
from envserver_testlib import TEST_TASKS, ServerProcess, code_of, open_session, pb2, record
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

C = grpc.StatusCode
STATE = pb2.OBSERVATION_KIND_STATE
PIXELS = pb2.OBSERVATION_KIND_PIXELS
GiB = 1 << 30
# The 10,000 requests (about 2.5 minutes on 2 busy cores); CP3ER_BUDGET_FUZZ_REQUESTS
# sends fewer (or more).
BUDGET_FUZZ_REQUESTS = int(os.environ.get("CP3ER_BUDGET_FUZZ_REQUESTS", "10000"))


def tree_rss(proc: psutil.Process) -> int:
    """The RSS of a server process and its env worker processes (--workers N)."""
    rss = proc.memory_info().rss
    for child in proc.children():
        try:
            rss += child.memory_info().rss
        except psutil.Error:
            continue
    return rss


class RssWatch:
    """Polls the RSS of a server and its workers every 10 ms on a thread; `peak` is the
    largest value seen."""

    def __init__(self, pid: int) -> None:
        self.proc = psutil.Process(pid)
        self.peak = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.01):
            try:
                self.peak = max(self.peak, tree_rss(self.proc))
            except psutil.Error:
                return

    def stop(self) -> int:
        self._stop.set()
        self._t.join(5)
        return self.peak


def info(stub) -> pb2.GetServerInfoResponse:
    return stub.GetServerInfo(pb2.GetServerInfoRequest(), timeout=10)


def figures(msg: str) -> dict[str, int]:
    """The byte counts a memory refusal names."""
    out = {}
    for key, pat in (("budget", r"memory budget (\d+) bytes"), ("in_use", r"in use (\d+) bytes"),
                     ("needs", r"needs (\d+) bytes")):
        m = re.search(pat, msg)
        if m:
            out[key] = int(m.group(1))
    return out


@pytest.fixture()
def cache_dir():
    """A fresh spec/cost cache: the server has measured nothing yet."""
    with tempfile.TemporaryDirectory() as d:
        yield d


def test_256_env_metaworld_open_is_refused_fast(cache_dir):
    budget = 2 * GiB
    env = {"XDG_CACHE_HOME": cache_dir}
    req = {"num_envs": 256, "image_size": 84, "observations": PIXELS}
    srv = ServerProcess("--memory-budget", str(budget), "--render-quality", "suite", env=env)
    watch = RssWatch(srv.proc.pid)
    try:
        stub = srv.stub()
        srv.wait_workers()  # time the refusal, not the worker processes' start beside it
        # Cold: the cost of a Meta-World env is not known; even its lower bound (the MuJoCo
        # model and data of one bare env) cannot fit 256 times: refused before any env is
        # built, within the 2 s (it took 3.1 s when two envs were built to measure it).
        t0 = time.monotonic()
        code, msg = code_of(lambda: open_session(stub, "metaworld/hammer-v3", **req))
        cold = time.monotonic() - t0
        assert code == C.RESOURCE_EXHAUSTED and cold < 2.0, (cold, msg)
        f = figures(msg)
        assert f["budget"] == budget and f["needs"] > budget - f["in_use"] - (32 << 20), msg
        assert "metaworld/hammer-v3" in msg and "256 envs" in msg
        assert "nothing was built" in msg and "at least" in msg, msg
        floor = f["needs"] // 256
        # What fits the lower bound but not the cost is still built, measured and refused:
        # the lower bound only refuses earlier, it admits nothing the measurement would not.
        n_mid = 32
        assert f["in_use"] + n_mid * floor + (32 << 20) < budget, (floor, msg)
        t0 = time.monotonic()
        code, msg = code_of(lambda: open_session(stub, "metaworld/hammer-v3", **{
            **req, "num_envs": n_mid}))
        mid = time.monotonic() - t0
        assert code == C.RESOURCE_EXHAUSTED and "measured while building it" in msg, msg
        f = figures(msg)
        assert f["needs"] // n_mid > floor and f["needs"] > budget - f["in_use"] - (32 << 20)
        cost = f["needs"] // n_mid
        # Warm: refused at once, nothing built.
        t0 = time.monotonic()
        code, msg = code_of(lambda: open_session(stub, "metaworld/hammer-v3", **req))
        warm = time.monotonic() - t0
        assert code == C.RESOURCE_EXHAUSTED and warm < 2.0, (warm, msg)
        # What fits is still served.
        s = open_session(stub, "metaworld/hammer-v3", num_envs=2, image_size=84)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * 8))
        u = info(stub).usage
        assert u.sessions == 1 and u.envs == 2 and u.opens_refused_budget == 3
        stub.CloseSession(pb2.CloseSessionRequest(session_id=s.session_id))
    finally:
        peak = watch.stop()
        assert srv.stop() == 0
    assert peak < budget, (peak, budget)
    # A new server process knows the cost from the cache: its first such open is refused fast.
    srv = ServerProcess("--memory-budget", str(budget), "--render-quality", "suite", env=env)
    watch = RssWatch(srv.proc.pid)
    try:
        t0 = time.monotonic()
        code, msg = code_of(lambda: open_session(srv.stub(), "metaworld/hammer-v3", **req))
        fresh = time.monotonic() - t0
        assert code == C.RESOURCE_EXHAUSTED and fresh < 2.0, (fresh, msg)
    finally:
        peak2 = watch.stop()
        assert srv.stop() == 0
    assert peak2 < budget
    record("budget_open", "OpenSession(metaworld/hammer-v3, num_envs=256, 84 px) on a server "
           f"with --memory-budget {budget >> 20} MiB", "3 (cold, warm, new process) + 1 of 32 envs",
           f"RESOURCE_EXHAUSTED naming budget, use and need; cold (cost not known: refused on "
           f"its lower bound {floor / 2**20:.0f} MiB per env, one bare env's MuJoCo model and "
           f"data, nothing built) {cold:.2f} s, known cost {warm * 1000:.0f} ms, new process "
           f"with the cost cache {fresh * 1000:.0f} ms; peak RSS {peak / 2**20:.0f} MiB < "
           f"budget; {n_mid} envs (fit the lower bound) built, measured "
           f"({cost / 2**20:.0f} MiB per env) and refused in {mid:.1f} s; 2 envs still served")


def test_20_concurrent_64_env_opens_admit_only_what_fits(cache_dir):
    budget = 2560 << 20
    srv = ServerProcess("--memory-budget", str(budget), "--render-quality", "suite",
                        "--max-sessions", "32",
                        env={"XDG_CACHE_HOME": cache_dir})
    watch = RssWatch(srv.proc.pid)
    try:
        results: list[tuple[C, str]] = []
        lock = threading.Lock()
        barrier = threading.Barrier(20, timeout=60)

        def client():
            stub = srv.stub()
            barrier.wait()
            try:
                s = open_session(stub, "dmc/cartpole_balance", num_envs=64, observations=STATE)
                out = (C.OK, s.session_id)
            except grpc.RpcError as e:
                out = (e.code(), e.details())
            with lock:
                results.append(out)

        threads = [threading.Thread(target=client) for _ in range(20)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=max(1.0, 240 - (time.monotonic() - t0)))
        assert not any(t.is_alive() for t in threads), "opens still running after 240 s"
        dt = time.monotonic() - t0
        ok = [r for c, r in results if c == C.OK]
        refused = [r for c, r in results if c != C.OK]
        assert len(results) == 20
        assert {c for c, _ in results} <= {C.OK, C.RESOURCE_EXHAUSTED}, results
        assert 1 <= len(ok) < 20
        u = info(srv.stub())
        assert u.usage.sessions == len(ok) and u.usage.envs == 64 * len(ok)
        assert u.usage.memory_in_use_bytes <= budget
        overshot = 0
        for msg in refused:
            assert "memory budget" in msg and "needs" in msg, msg
            f = figures(msg)
            headroom = max(32 << 20, budget // 100)
            assert f["in_use"] + f["needs"] + headroom > f["budget"] == budget, msg
            overshot += "overshot" in msg
        # The admitted sessions work.
        stub = srv.stub()
        for sid in ok:
            stub.Reset(pb2.ResetRequest(session_id=sid))
            ts = stub.Step(pb2.StepRequest(session_id=sid, actions=[0.0] * 64)).timesteps
            assert len(ts) == 64
    finally:
        peak = watch.stop()
        alive = srv.alive()
        assert srv.stop() == 0
    assert alive and peak < budget, (peak, budget)
    record("budget_concurrent", "20 concurrent OpenSession(dmc/cartpole_balance, num_envs=64) "
           f"on a fresh server with --memory-budget {budget >> 20} MiB", "20",
           f"{len(ok)} admitted (and stepped), {len(refused)} RESOURCE_EXHAUSTED naming "
           f"budget, use and need ({overshot} of them builds abandoned when the live RSS "
           f"would overshoot), in {dt:.1f} s; peak RSS {peak / 2**20:.0f} MiB < budget")


# ------------------------------------------------------------------------------------------
# Hypothesis: opens of up to 256 envs, closes and steps, against a small budget


TASKS = [("test/hog", STATE)] * 4 + [("dmc/cartpole_balance", STATE),
                                     ("dmc/cheetah_run", PIXELS), ("test/hog", PIXELS)]


@st.composite
def budget_requests(draw):
    kind = draw(st.sampled_from(["open"] * 5 + ["close", "step", "info"]))
    if kind == "open":
        task, obs = draw(st.sampled_from(TASKS))
        n = draw(st.integers(1, 256) | st.integers(1, 256) | st.integers(1, 24))
        if task.startswith("dmc/") and n > 3 and draw(st.integers(0, 9)):
            n = 256  # simulators are slow to build: admit few of them, refuse many
        size = draw(st.sampled_from([16, 32, 84]))
        return ("open", task, obs, n, size, draw(st.integers(0, 2**64 - 1)))
    return (kind, draw(st.integers(0, 100)))


@pytest.mark.timeout(900)
def test_budget_fuzz_keeps_rss_under_budget(cache_dir):
    budget = 768 << 20
    srv = ServerProcess("--memory-budget", str(budget), "--render-quality", "suite",
                        "--max-envs", "256", *TEST_TASKS,
                        "--idle-timeout", "0", env={"XDG_CACHE_HOME": cache_dir})
    watch = RssWatch(srv.proc.pid)
    stub = srv.stub()
    open_ids: list[tuple[str, int]] = []  # (session id, number of action values)
    codes: collections.Counter = collections.Counter()
    sent = {"n": 0}

    def send(r) -> None:
        sent["n"] += 1
        try:
            if r[0] == "open":
                _, task, obs, n, size, seed = r
                s = open_session(stub, task, num_envs=n, observations=obs, image_size=size,
                                 seed=seed)
                open_ids.append((s.session_id, n * s.action_spec.shape[0]))
                stub.Reset(pb2.ResetRequest(session_id=s.session_id))
                if len(open_ids) > 6:
                    sid, _ = open_ids.pop(0)
                    stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))
            elif r[0] == "close" and open_ids:
                sid, _ = open_ids.pop(r[1] % len(open_ids))
                stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))
            elif r[0] == "step" and open_ids:
                sid, k = open_ids[r[1] % len(open_ids)]
                stub.Step(pb2.StepRequest(session_id=sid, actions=[0.0] * k))
            else:
                u = info(stub).usage
                assert u.memory_in_use_bytes <= budget or u.rss_bytes <= budget
            codes[(r[0], "OK")] += 1
        except grpc.RpcError as e:
            codes[(r[0], e.code().name)] += 1
            assert e.code() == C.RESOURCE_EXHAUSTED, (r, e.code(), e.details())

    @settings(max_examples=BUDGET_FUZZ_REQUESTS // 10, deadline=None, derandomize=True,
              database=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(budget_requests(), min_size=10, max_size=10))
    def fuzz(batch):
        for r in batch:
            send(r)
        assert srv.alive()

    t0 = time.monotonic()
    try:
        fuzz()
        dt = time.monotonic() - t0
        u = info(stub)
        assert u.usage.ready or u.usage.envs > 0
    finally:
        peak = watch.stop()
        alive = srv.alive()
        log = srv.log()
        assert srv.stop() == 0
    print(f"budget fuzz: {sent['n']} requests in {dt:.1f} s; {sorted(codes.items())}; "
          f"peak RSS {peak / 2**20:.0f} MiB")
    assert alive, log[-3000:]
    assert sent["n"] >= BUDGET_FUZZ_REQUESTS
    assert peak < budget, (peak, budget)
    assert codes[("open", "OK")] > 0 and codes[("open", "RESOURCE_EXHAUSTED")] > 0
    summary = ", ".join(f"{m} {c} {n}" for (m, c), n in sorted(codes.items()))
    record("budget_fuzz", "Hypothesis: OpenSession with num_envs 1..256 (test/hog 32 MiB per "
           "env, cartpole, cheetah pixels), closes, resets, GetServerInfo, on a server with "
           f"--memory-budget {budget >> 20} MiB", f"{sent['n']} requests in {dt:.0f} s",
           f"{summary}; only RESOURCE_EXHAUSTED refusals; peak RSS {peak / 2**20:.0f} MiB < "
           "budget; server up")
