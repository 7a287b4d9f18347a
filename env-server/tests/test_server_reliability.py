"""Issue 7, server side: fuzzing, resource bounds, and TLS + token / --insecure."""

from __future__ import annotations

import collections
import contextlib
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import grpc
import numpy as np
import psutil
import pytest
from envserver_testlib import ServerProcess, code_of, open_session, pb2, pb2_grpc, record
from grpc_health.v1 import health_pb2, health_pb2_grpc
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

C = grpc.StatusCode
STATE = pb2.OBSERVATION_KIND_STATE
SERVICE = "/cp3er.env.v1.EnvService/"

# The status codes the proto documents for each call (OK included).
ALLOWED = {
    "ListTasks": {C.OK, C.INVALID_ARGUMENT, C.RESOURCE_EXHAUSTED},
    "OpenSession": {C.OK, C.NOT_FOUND, C.INVALID_ARGUMENT, C.RESOURCE_EXHAUSTED,
                    C.FAILED_PRECONDITION, C.UNAVAILABLE},
    "CloseSession": {C.OK, C.NOT_FOUND, C.INVALID_ARGUMENT, C.RESOURCE_EXHAUSTED},
    "Reset": {C.OK, C.NOT_FOUND, C.INVALID_ARGUMENT, C.RESOURCE_EXHAUSTED},
    "Step": {C.OK, C.NOT_FOUND, C.INVALID_ARGUMENT, C.FAILED_PRECONDITION,
             C.RESOURCE_EXHAUSTED},
    # plus CANCELLED for the streams the fuzzer itself cancels
    "StepStream": {C.OK, C.NOT_FOUND, C.INVALID_ARGUMENT, C.FAILED_PRECONDITION,
                   C.RESOURCE_EXHAUSTED, C.CANCELLED},
}
FUZZ_REQUESTS = 10_000


# ------------------------------------------------------------------------------------------
# Fuzzing


@pytest.fixture(scope="module")
def fuzz_server():
    # --keep-sessions-on-cancel: the fuzzer cancels many streams; that a cancel frees the
    # session is tested on its own below.
    s = ServerProcess("--max-sessions", "16", "--max-message-bytes", str(1 << 20),
                      "--idle-timeout", "0", "--keep-sessions-on-cancel")
    yield s
    assert s.stop() == 0


# Lists are drawn as raw bytes read as float32 / uint32 words: one draw a list where a list of
# st.floats costs one (slow) draw an element, the fuzz's main cost. Random float32 words are in
# [-1, 1] about half the time, else out of bounds, huge, subnormal, inf or NaN; the edge values
# come from their own lists.
EDGE_FLOATS = [0.0, 1.0, -1.0, 1.0000001, -1.0000001, float("nan"), float("inf"), 3e38]


def _words(dtype: str, size: int):
    return st.binary(max_size=4 * size).map(
        lambda b: np.frombuffer(b[: len(b) // 4 * 4], dtype).tolist())


ids = _words("<u4", 6) | st.lists(st.integers(0, 4), max_size=6)
small_lists = _words("<f4", 20) | st.lists(st.sampled_from(EDGE_FLOATS), max_size=4)
# Placeholders the fuzzer replaces, at send time, with the id of a live reset session and of a
# live session never reset (re-opened whenever the fuzzing closed or reset them).
LIVE, FRESH = "<live>", "<fresh>"
_HUGE: dict[tuple[str, int], bytes] = {}


def huge_step(sid: str, n: int) -> bytes:
    """A serialized StepRequest with n actions (built once: big messages are slow to build).
    70,000 floats fit the fuzz server's 1 MiB limit; 300,000 do not."""
    if (sid, n) not in _HUGE:
        _HUGE[(sid, n)] = pb2.StepRequest(session_id=sid, actions=[0.25] * n).SerializeToString()
    return _HUGE[(sid, n)]


# The strategies `requests` draws from, built once (a strategy built inside a draw is analysed
# again by Hypothesis at every draw: a third of the fuzz test's time before, 2026-12-21).
_SID_TEXT = st.text(max_size=30)
_KIND = st.sampled_from(["step", "step", "step", "reset", "close", "open", "list", "raw", "stream"])
_HUGE_N = st.sampled_from([70_000] * 15 + [300_000])
_ACTS = small_lists | st.just([0.0] * 2) | st.just([])
_SEEDS = st.lists(st.integers(0, 2**64 - 1), max_size=4)
_TASK = st.sampled_from(["", "dmc/", "dmc/cheetah_rn", "metaworld/x", "gym/", "gym/NoSuchEnv-v0",
                         "\x00", "dmc/cartpole_balance"]) | st.text(max_size=40)
_U32 = st.integers(0, 2**32 - 1) | st.integers(0, 20)
_IMAGE_SIZE = st.integers(0, 2**32 - 1) | st.sampled_from([0, 8, 16, 9000])
_CAMERA = st.text(max_size=8)
_PREFIX = st.sampled_from(["nothing/", "zz", "gym/NoSuch"]) | st.text(min_size=1, max_size=5).map(
    lambda t: "~" + t)
_RAW_METHOD = st.sampled_from(["Step", "Reset", "OpenSession", "CloseSession", "ListTasks"])
_RAW = st.binary(max_size=200) | st.sampled_from(
    [b"\xff" * 10, b"\x1a\x05\x00", b"\x0a\xff\xff\xff\xff\x0f", b"\x08" * 9])
_SIDS: dict[tuple[str, ...], st.SearchStrategy] = {}


def _sid_strategy(sessions) -> st.SearchStrategy:
    key = tuple(sessions)
    if key not in _SIDS:
        known = st.sampled_from(sessions)
        _SIDS[key] = st.one_of(known, known, known, known, _SID_TEXT, st.just(""))
    return _SIDS[key]


@st.composite
def requests(draw, sessions):
    """One (method, request) pair: typed messages with odd values, or raw bytes."""
    sid = draw(_sid_strategy(sessions))
    kind = draw(_KIND)
    if kind == "step":
        if draw(st.integers(0, 9)) == 0:
            # over the limit rarely: the runtime takes 0.1 to 0.2 s to refuse each
            return "Step", ("huge", sid, draw(_HUGE_N))
        acts = draw(_ACTS)
        return "Step", pb2.StepRequest(session_id=sid, env_ids=draw(ids), actions=acts)
    if kind == "reset":
        seeds = draw(_SEEDS)
        return "Reset", pb2.ResetRequest(session_id=sid, env_ids=draw(ids), seeds=seeds)
    if kind == "close":
        return "CloseSession", pb2.CloseSessionRequest(session_id=draw(_SID_TEXT))
    if kind == "open":
        task = draw(_TASK)
        req = pb2.OpenSessionRequest(
            task=task, num_envs=draw(_U32), frame_stack=draw(_U32), action_repeat=draw(_U32),
            image_size=draw(_IMAGE_SIZE), camera=draw(_CAMERA),
            observations=draw(st.integers(0, 9)))
        if task == "dmc/cartpole_balance":  # a valid open now and then: keep it cheap
            req.observations = STATE
            req.num_envs = min(req.num_envs, 3)
            if draw(st.booleans()):  # the other options at their defaults: one that opens
                req.frame_stack = req.action_repeat = req.image_size = 0
                req.camera = ""
        return "OpenSession", req
    if kind == "list":
        return "ListTasks", pb2.ListTasksRequest(prefix=draw(_PREFIX))
    if kind == "stream":
        n = draw(st.integers(0, 4))
        reqs = [pb2.StepRequest(session_id=sid, actions=draw(small_lists)) for _ in range(n)]
        return "StepStream", (reqs, draw(st.booleans()))
    return draw(_RAW_METHOD), draw(_RAW)


class Fuzzer:
    def __init__(self, server: ServerProcess) -> None:
        self.channel = server.channel()
        self.stub = pb2_grpc.EnvServiceStub(self.channel)
        self.raw = {m: self.channel.unary_unary(SERVICE + m) for m in ALLOWED}
        self.codes: collections.Counter = collections.Counter()
        self.sent = 0
        self.bad: list[str] = []
        self.opened: list[str] = []
        self.seconds: collections.Counter = collections.Counter()
        self.live: str | None = None
        self.fresh: str | None = None
        self.fresh_used = False  # the "fresh" session was reset: it is fresh no more
        self.to_fresh = False  # the request being sent targets the "fresh" session
        self.reopened = 0
        self.examples = 0

    def ensure_sessions(self) -> None:
        """(Re)opens the live and the fresh session when the fuzzing closed or reset them."""
        self.examples += 1
        for attr in ("live", "fresh"):
            sid = getattr(self, attr, None)
            # the "fresh" session is replaced once a Reset of it succeeded, not after every
            # request to it (opening costs time; a refused request leaves it never reset)
            stale = attr == "fresh" and self.fresh_used
            ok = sid is not None and not stale
            if ok:
                try:
                    self.stub.Step(pb2.StepRequest(session_id=sid, actions=[0.0, 0.0]))
                except grpc.RpcError as e:
                    ok = e.code() != C.NOT_FOUND
            if not ok:
                if sid is not None:
                    with contextlib.suppress(grpc.RpcError):
                        self.stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))
                s = open_session(self.stub, "dmc/cartpole_balance", num_envs=2,
                                 observations=STATE)
                if attr == "live":
                    self.stub.Reset(pb2.ResetRequest(session_id=s.session_id))
                else:
                    self.fresh_used = False
                setattr(self, attr, s.session_id)
                self.reopened += 1

    def resolve(self, method: str, req):
        if isinstance(req, tuple) and req and req[0] == "huge":
            _, sid, n = req
            return huge_step(self.resolve_id(sid), n)
        if method == "StepStream":
            reqs, cancel = req
            for r in reqs:
                r.session_id = self.resolve_id(r.session_id)
            return reqs, cancel
        if hasattr(req, "session_id"):
            req.session_id = self.resolve_id(req.session_id)
        return req

    def resolve_id(self, sid: str) -> str:
        if sid == LIVE:
            return self.live
        if sid == FRESH:
            self.to_fresh = True
            return self.fresh
        return sid

    def send(self, method: str, req) -> None:
        self.to_fresh = False
        req = self.resolve(method, req)
        t0 = time.perf_counter()
        try:
            if method == "StepStream":
                reqs, cancel = req
                self.sent += max(1, len(reqs))
                it = self.stub.StepStream(iter(reqs))
                if cancel:
                    it.cancel()
                code = C.OK
                for _ in it:
                    pass
            elif isinstance(req, bytes):
                self.sent += 1
                self.raw[method](req, timeout=30)
                code = C.OK
            else:
                self.sent += 1
                resp = getattr(self.stub, method)(req, timeout=30)
                code = C.OK
                if method == "OpenSession":
                    self.opened.append(resp.session_id)
                    if len(self.opened) > 4:
                        self.stub.CloseSession(
                            pb2.CloseSessionRequest(session_id=self.opened.pop(0)))
        except grpc.RpcError as e:
            code = e.code()
        self.codes[(method, code)] += 1
        if self.to_fresh and method == "Reset" and code == C.OK:
            self.fresh_used = True
        self.seconds[method] += time.perf_counter() - t0
        if code not in ALLOWED[method]:
            self.bad.append(f"{method} -> {code}: {req!r:.200}")


def test_fuzz_10000_requests(fuzz_server):
    stub = fuzz_server.stub()
    # A well-formed session opened before the fuzzing...
    good = open_session(stub, "dmc/cheetah_run", num_envs=2, seed=5, observations=STATE)
    reset0 = stub.Reset(pb2.ResetRequest(session_id=good.session_id)).timesteps
    first = stub.Step(pb2.StepRequest(session_id=good.session_id, actions=[0.5] * 12))
    fz = Fuzzer(fuzz_server)

    targets = [LIVE] * 6 + [FRESH, "closed-session"]

    @settings(max_examples=FUZZ_REQUESTS // 20 + 10, deadline=None, derandomize=True,
              database=None, suppress_health_check=list(HealthCheck))
    @given(st.lists(requests(targets), min_size=20, max_size=20))
    def fuzz(batch):
        fz.ensure_sessions()
        for method, req in batch:
            fz.send(method, req)

    t0 = time.perf_counter()
    fuzz()
    print(f"fuzz: {time.perf_counter() - t0:.1f} s total, in calls {dict(fz.seconds)}")
    print(f"fuzz codes: {sorted((m, c.name, n) for (m, c), n in fz.codes.items())}")
    assert fz.sent >= FUZZ_REQUESTS, fz.sent
    assert not fz.bad, fz.bad[:10]
    assert fuzz_server.alive()
    # The good session still steps correctly: compare with a fresh reference session.
    after = stub.Step(pb2.StepRequest(session_id=good.session_id, actions=[0.5] * 12))
    ref = open_session(stub, "dmc/cheetah_run", num_envs=2, seed=5, observations=STATE)
    assert stub.Reset(pb2.ResetRequest(session_id=ref.session_id)).timesteps == reset0
    assert stub.Step(pb2.StepRequest(session_id=ref.session_id, actions=[0.5] * 12)) == first
    again = stub.Step(pb2.StepRequest(session_id=ref.session_id, actions=[0.5] * 12))
    assert again == after
    h = health_pb2_grpc.HealthStub(fuzz_server.channel())
    assert h.Check(health_pb2.HealthCheckRequest()).status == health_pb2.HealthCheckResponse.SERVING
    by_code = collections.Counter()
    for (_, code), n in fz.codes.items():
        by_code[code.name] += n
    summary = ", ".join(f"{k} {v}" for k, v in sorted(by_code.items()))
    record("fuzz", "Hypothesis fuzz: wrong shapes and counts, NaN/inf/out-of-bound actions, huge "
           "(280 KB and 1.2 MB, over the 1 MiB limit) and empty payloads, undecodable bytes, "
           "unknown ids and tasks, odd options, calls out of order, cancelled streams",
           f"{fz.sent} requests ({fz.reopened} target sessions re-opened)",
           f"only documented codes ({summary}); server up; a session opened before still "
           "steps byte-identically to a fresh reference")


# ------------------------------------------------------------------------------------------
# Resource bounds


def test_many_concurrent_sessions():
    n_sessions, steps = 40, 15
    srv = ServerProcess("--max-sessions", str(n_sessions))
    try:
        stub = srv.stub()
        ref = None
        results: dict[int, list] = {}
        errors: list[BaseException] = []
        sids = [open_session(stub, "dmc/cartpole_swingup", seed=3, observations=STATE).session_id
                for _ in range(n_sessions)]
        code, _ = code_of(lambda: open_session(stub, "dmc/cartpole_swingup",
                                               observations=STATE))
        assert code == C.RESOURCE_EXHAUSTED
        barrier = threading.Barrier(n_sessions, timeout=60)  # a lost thread fails, never hangs

        def client(k):
            try:
                s = pb2_grpc.EnvServiceStub(srv.channel())
                s.Reset(pb2.ResetRequest(session_id=sids[k]))
                barrier.wait()
                out = []
                for i in range(steps):
                    a = [np.sin(i)]
                    out.append(s.Step(pb2.StepRequest(session_id=sids[k], actions=a)))
                results[k] = [r.SerializeToString() for r in out]
            except BaseException as e:
                errors.append(e)

        threads = [threading.Thread(target=client, args=(k,)) for k in range(n_sessions)]
        t0 = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=max(1.0, 120 - (time.monotonic() - t0)))
        assert not any(t.is_alive() for t in threads), "client threads still running after 120 s"
        dt = time.monotonic() - t0
        assert not errors, errors[:3]
        assert len(results) == n_sessions
        ref = results[0]
        assert all(r == ref for r in results.values())  # same seed, same answers, all served
        record("sessions", f"{n_sessions} sessions on one server, stepped at once from "
               f"{n_sessions} client threads", f"{n_sessions} x {steps} steps",
               f"all served in {dt:.1f} s with identical results (same seed); one more open "
               "gets RESOURCE_EXHAUSTED")
    finally:
        assert srv.stop() == 0


def test_cancelled_stream_frees_its_session():
    srv = ServerProcess("--max-sessions", "1")
    try:
        stub = srv.stub()
        s = open_session(stub, "dmc/cartpole_balance", observations=STATE)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        gate = threading.Event()

        def reqs():
            for _ in range(3):
                yield pb2.StepRequest(session_id=s.session_id, actions=[0.0])
            gate.wait(30)  # keep the stream open, as a client that is still going

        call = stub.StepStream(reqs())
        got = [next(call) for _ in range(3)]
        assert len(got) == 3
        call.cancel()
        gate.set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                open_session(stub, "dmc/cartpole_balance", observations=STATE)
                break
            except grpc.RpcError as e:
                assert e.code() == C.RESOURCE_EXHAUSTED
                time.sleep(0.1)
        else:
            raise AssertionError("the cancelled stream's session was not freed")
        code, _ = code_of(lambda: stub.Step(pb2.StepRequest(session_id=s.session_id,
                                                            actions=[0.0])))
        assert code == C.NOT_FOUND
        record("cancel", "client cancels a StepStream mid-stream (3 steps in, stream open)", "1",
               "its session is closed at once: NOT_FOUND after, the --max-sessions slot reused")
    finally:
        assert srv.stop() == 0


CLIENT = textwrap.dedent("""
    import sys, time, grpc
    from cp3er_env_server.proto import load
    pb2, g = load()
    stub = g.EnvServiceStub(grpc.insecure_channel(sys.argv[1]))
    s = stub.OpenSession(pb2.OpenSessionRequest(task="dmc/cartpole_balance", observations=2))
    stub.Reset(pb2.ResetRequest(session_id=s.session_id))
    def reqs():
        while True:
            yield pb2.StepRequest(session_id=s.session_id, actions=[0.0])
            time.sleep(0.01)
    for i, _ in enumerate(stub.StepStream(reqs())):
        if i == 5:
            print(s.session_id, flush=True)
""")


def readline(proc: subprocess.Popen, timeout: float) -> str:
    """One line of the child's stdout, or "" once `timeout` passed (the child is killed then)."""
    import selectors

    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if sel.select(timeout):
            return proc.stdout.readline()
    proc.kill()
    return ""


def test_killed_client_frees_its_session():
    srv = ServerProcess("--max-sessions", "1")
    try:
        proc = subprocess.Popen([sys.executable, "-c", CLIENT, srv.address],
                                stdout=subprocess.PIPE, text=True)
        sid = readline(proc, timeout=60).strip()
        assert sid, "the client printed no session id within 60 s"
        proc.kill()  # no goodbye: the TCP connection just drops
        proc.wait()
        stub = srv.stub()
        deadline = time.monotonic() + 15
        while True:
            try:
                stub.Reset(pb2.ResetRequest(session_id=sid))
                code = C.OK
            except grpc.RpcError as e:
                code = e.code()
            if code == C.NOT_FOUND or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert code == C.NOT_FOUND
        open_session(stub, "dmc/cartpole_balance", observations=STATE)
        record("kill", "client process SIGKILLed while streaming", "1",
               "the server sees the stream end, closes the session, frees its slot")
    finally:
        assert srv.stop() == 0


MEMORY_BOUND_MB = 25.0


def test_memory_bound():
    srv = ServerProcess()
    try:
        stub = srv.stub()
        proc = psutil.Process(srv.proc.pid)
        s = open_session(stub, "dmc/cartpole_balance", num_envs=4, seed=1, action_repeat=1,
                         observations=STATE)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        req = pb2.StepRequest(session_id=s.session_id, actions=[0.1] * 4)

        def run(n):
            got = sum(1 for _ in stub.StepStream(iter([req] * n)))
            assert got == n

        def rss() -> float:  # the server's and its env worker processes' (--workers N)
            return sum(p.memory_info().rss for p in [proc, *proc.children()]) / 2**20

        run(1_000)
        rss_1k = rss()
        for _ in range(19):
            run(1_000)
        rss_20k = rss()
        growth = rss_20k - rss_1k
        assert growth < MEMORY_BOUND_MB, (rss_1k, rss_20k)
        record("memory", "server RSS after 20,000 steps (4 envs each, 80,000 env steps) vs "
               "after 1,000", "20,000 steps",
               f"{rss_1k:.1f} MiB -> {rss_20k:.1f} MiB ({growth:+.1f} MiB; bound "
               f"{MEMORY_BOUND_MB:g} MiB)")
    finally:
        assert srv.stop() == 0


# ------------------------------------------------------------------------------------------
# Security


def _non_loopback_ip() -> str:
    """An address of this machine that is not loopback (0.0.0.0 as a fallback bind)."""
    return "0.0.0.0"


def test_non_loopback_needs_tls_or_insecure():
    srv = ServerProcess("--listen", "0.0.0.0", wait=False)
    rc = srv.proc.wait(60)
    log = srv.log()
    assert rc == 2 and "refusing to listen on non-loopback address" in log
    srv.stop()
    record("loopback", "start on a non-loopback address (0.0.0.0) without TLS, token or "
           "--insecure", "1", "refused: exit code 2 and a message naming the flags")


def test_insecure_flag_warns_and_serves():
    srv = ServerProcess("--listen", _non_loopback_ip(), "--insecure")
    try:
        assert "INSECURE" in srv.log()
        tasks = srv.stub().ListTasks(pb2.ListTasksRequest(prefix="gym/")).tasks
        assert len(tasks) == 3
        record("insecure", "non-loopback address with --insecure", "1",
               "serves, and logs an INSECURE warning")
    finally:
        assert srv.stop() == 0


def _make_cert(tmp: Path) -> tuple[Path, Path]:
    key, cert = tmp / "key.pem", tmp / "cert.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True)
    return key, cert


def test_tls_and_token_on_every_call(tmp_path):
    key, cert = _make_cert(tmp_path)
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n")
    srv = ServerProcess("--listen", "0.0.0.0", "--tls-cert", str(cert), "--tls-key", str(key),
                        "--token-file", str(token_file))
    try:
        creds = grpc.ssl_channel_credentials(root_certificates=cert.read_bytes())
        ch = grpc.secure_channel(f"localhost:{srv.port}", creds)
        stub = pb2_grpc.EnvServiceStub(ch)
        health = health_pb2_grpc.HealthStub(ch)
        good = [("authorization", "Bearer s3cret-token")]
        counts = collections.Counter()

        def denied(call):
            code, msg = code_of(call)
            assert code == C.UNAUTHENTICATED and "token" in msg
            counts["denied"] += 1

        for md in (None, [("authorization", "Bearer wrong")], [("authorization", "s3cret-token")],
                   [("authorization", "Bearer s3cret-token ")]):
            denied(lambda md=md: stub.ListTasks(pb2.ListTasksRequest(prefix="gym/"), metadata=md))
            denied(lambda md=md: stub.OpenSession(pb2.OpenSessionRequest(task="dmc/cartpole_"
                                                                         "balance"), metadata=md))
            # health is exempt from the token (probes send none) and reveals no session data
            assert health.Check(health_pb2.HealthCheckRequest(), metadata=md).status == 1
            denied(lambda md=md: stub.GetServerInfo(pb2.GetServerInfoRequest(), metadata=md))
            denied(lambda md=md: list(stub.StepStream(iter([pb2.StepRequest()]), metadata=md)))
        s = stub.OpenSession(pb2.OpenSessionRequest(task="dmc/cartpole_balance",
                                                    observations=STATE), metadata=good)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id), metadata=good)
        ok = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0]), metadata=good)
        assert len(ok.timesteps) == 1
        # the token is checked on every call, not once per connection
        denied(lambda: stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0])))
        assert health.Check(health_pb2.HealthCheckRequest(), metadata=good).status == 1
        # plaintext to the TLS port fails at the transport
        plain = pb2_grpc.EnvServiceStub(grpc.insecure_channel(f"127.0.0.1:{srv.port}"))
        code, _ = code_of(lambda: plain.ListTasks(pb2.ListTasksRequest(), metadata=good,
                                                  timeout=5))
        assert code == C.UNAVAILABLE
        record("tls", "TLS + token server: calls with no, wrong, malformed or padded token "
               "(ListTasks, OpenSession, GetServerInfo, StepStream, Step)",
               str(counts["denied"]),
               "every one UNAUTHENTICATED; the right token works on every call; health answers "
               "without a token (for probes); plaintext connections fail")
    finally:
        assert srv.stop() == 0


def test_port_flag_zero_prints_bound_port():
    srv = ServerProcess()
    try:
        deadline = time.monotonic() + 10
        while f"listening on 127.0.0.1:{srv.port}" not in srv.log():
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with socket.create_connection(("127.0.0.1", srv.port), timeout=5):
            pass
    finally:
        assert srv.stop() == 0
