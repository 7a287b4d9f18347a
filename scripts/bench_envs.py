#!/usr/bin/env python3
"""The env data path against an in-process loop and EnvPool (issue 13, item 5), in one command.

dmc/cheetah_run with action repeat 2, from states and from pixels (84x84 and the agent's 64x64
CPU default, frame stack 3), agent steps per second summed over the envs of one session, for:

* ``dm_control``: dm_control's own env in this process, one Python thread (each agent step: two
  ``env.step`` calls, the observation flattened, or one frame rendered and the 3-frame stack
  concatenated; a new episode when one ends);
* ``session``: the server's own ``Session`` stepped directly (its frame stacking, autoreset and
  Timestep messages), no gRPC: what the server costs beyond the simulator;
* ``grpc``: our server over unary ``Step`` with a raw grpcio stub (one call in flight), with
  ``--workers 1`` (every env steps in the server process);
* ``grpc_newest``: the same, pixels only, the session opened with ``newest_frame_only`` (one
  frame per env step on the wire; the client would rebuild the stacks);
* ``grpc_packed``: the same, states only, the session opened with ``packed_timesteps`` (one
  ``TimestepBatch`` per reply: packed arrays, no message per env; the agent's default);
* ``grpc_workers``: the same against a second server with ``--workers N`` (N env worker
  processes, N the CPUs the run may use, 2 here; a session's envs split over them), pinned to
  those N CPUs (the gRPC client shares the first), for states at ``--worker-envs`` (8, 64) and
  84x84 pixels at ``--worker-pixel-envs`` (8);
* ``grpc_workers_packed``: the same ``--workers N`` server, states at ``--worker-envs``, the
  session packed (each worker sends its shard's ``Batch``, compacted and pickled, and the server
  merges them into the one ``TimestepBatch``);
* ``client``: the same through ``cp3er_client.RemoteVectorEnv`` (the Python client path:
  the request built from a numpy array, the replies decoded and batched);
* ``envpool``: EnvPool 1.2.5 ``make_dm("CheetahRun-v1", frame_skip=2, num_threads=C)``, C the
  cores given to it, states only (its DMC tasks have no pixel observation, and its ``render``
  needs a display here), installed on demand with pip into its own folder
  (``.cache/envpool-1.2.5``; never by scripts/setup.sh). Without a wheel for this Python the run
  says so and reports without it.

and the empty call: the median time of ``ListTasks(prefix=<no task has it>)`` on our server,
beside a plain grpcio server with one generic echo method (the floor of a sync grpcio server
answering the same client on this machine).

Every measurement runs in a long-lived worker process (built once, measured every round);
rounds interleave the paths, in an order that rotates from round to round, and each figure is
the median with min and max over the rounds. With 2 or more CPUs, ``taskset`` pins the env work
to the second CPU the run may use (our server, the echo server and the in-process loops, so that
in-process and served envs step on the same core) and the gRPC clients to the first; EnvPool and
the ``--workers N`` server get both. ``LP_NUM_THREADS=1`` for every process (llvmpipe
would start a render thread per core). The machine (lscpu model, CPUs, load averages) is
printed and written.

    python scripts/bench_envs.py [--rounds 5] [--seconds 1.0] [--write] [--no-envpool]
                                 [--envs 1,8,64] [--pixel-envs 1,8] [--sizes 84,64]
                                 [--worker-envs 8,64] [--worker-pixel-envs 8]

--write replaces the ``env-data-path`` section of docs/benchmarks.md (and nothing else).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections import deque
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from cp3er_env_server.launch import PYTHON_COMMAND, LocalServer

from jsonl_proc import JsonLinesProcess, lscpu_model, write_doc_section

ROOT = Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN env-data-path -->", "<!-- END env-data-path -->"
TASK = "dmc/cheetah_run"
ENVPOOL_VERSION = "1.2.5"
ENVPOOL_DIR = ROOT / ".cache" / f"envpool-{ENVPOOL_VERSION}"
REPEAT = 2
STACK = 3
ACTION_DIM = 6
PATHS = ("dm_control", "session", "grpc", "grpc_newest", "grpc_packed", "grpc_workers",
         "grpc_workers_packed", "client", "envpool")
LABELS = {
    "dm_control": "dm_control in-process, one Python thread",
    "session": "our `Session` in-process (no gRPC)",
    "grpc": "our server, unary `Step`, raw grpcio stub",
    "grpc_newest": "the same, newest frame only (`newest_frame_only`)",
    "grpc_packed": "the same, packed timesteps (`packed_timesteps`)",
    "grpc_workers": "our server, {w} env worker processes (`--workers {w}`), unary `Step`, raw "
                    "grpcio stub",
    "grpc_workers_packed": "the same, {w} env worker processes, packed timesteps",
    "client": "our server through `RemoteVectorEnv` (packed, its default)",
    "envpool": f"EnvPool {ENVPOOL_VERSION} `make_dm`, frame_skip 2",
}
# The source trees of this checkout come first (the venv may point at another checkout).
SRC_PATHS = [str(ROOT / "env-server" / "src"), str(ROOT / "clients" / "python" / "src")]


# -- workers ---------------------------------------------------------------------------------


def _timed(step, seconds: float, min_steps: int) -> tuple[int, float]:
    step()  # warm-up
    n, t0 = 0, time.perf_counter()
    while n < min_steps or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n, time.perf_counter() - t0


class _Dmc:
    """dm_control's own envs stepped in this thread."""

    def __init__(self, n: int, pixels: bool, size: int) -> None:
        import numpy as np
        from dm_control import suite

        self.np = np
        self.envs = [suite.load("cheetah", "run", task_kwargs={"random": k}) for k in range(n)]
        self.pixels, self.size = pixels, size
        self.stacks: list[deque] = []
        for env in self.envs:
            env.reset()
            self.stacks.append(deque([self._frame(env)] * STACK, maxlen=STACK))
        self.rng = np.random.default_rng(0)

    def _frame(self, env):
        if not self.pixels:
            return None
        return env.physics.render(self.size, self.size, camera_id=0).transpose(2, 0, 1)

    def step(self) -> None:
        np = self.np
        actions = self.rng.uniform(-1, 1, (len(self.envs), ACTION_DIM)).astype(np.float32)
        for env, stack, a in zip(self.envs, self.stacks, actions):
            for _ in range(REPEAT):
                ts = env.step(a)
                if ts.last():
                    break
            if ts.last():
                ts = env.reset()
            if self.pixels:
                stack.append(self._frame(env))
                np.concatenate(stack, axis=0)
            else:
                np.concatenate([np.ravel(v) for v in ts.observation.values()])


class _Session:
    """The server's Session stepped directly."""

    def __init__(self, n: int, pixels: bool, size: int) -> None:
        import numpy as np
        from cp3er_env_server.proto import load
        from cp3er_env_server.render import configure_backend
        from cp3er_env_server.session import Options, Session
        from cp3er_env_server.tasks import Registry

        if pixels:
            configure_backend("auto")
        pb2, _ = load()
        opts = Options(n, 0, STACK, REPEAT, size, "", pixels, not pixels)
        self.s = Session("bench", Registry().entry(TASK), opts, pb2)
        self.s.build()
        self.ids = list(range(n))
        self.s.reset(self.ids, [])
        self.np, self.rng, self.n = np, np.random.default_rng(0), n

    def step(self) -> None:
        a = self.rng.uniform(-1, 1, (self.n, ACTION_DIM)).astype(self.np.float32)
        self.s.step(self.ids, a)


class _Grpc:
    """Our server over unary Step with a raw grpcio stub."""

    def __init__(self, port: int, n: int, pixels: bool, size: int, newest: bool = False,
                 packed: bool = False) -> None:
        import grpc
        import numpy as np
        from cp3er_env_server.proto import load

        pb2, pb2_grpc = load()
        self.ch = grpc.insecure_channel(
            f"127.0.0.1:{port}", options=[("grpc.max_receive_message_length", 64 << 20)]
        )
        self.stub = pb2_grpc.EnvServiceStub(self.ch)
        kind = pb2.OBSERVATION_KIND_PIXELS if pixels else pb2.OBSERVATION_KIND_STATE
        self.sid = self.stub.OpenSession(pb2.OpenSessionRequest(
            task=TASK, num_envs=n, seed=0, image_size=size, frame_stack=STACK,
            action_repeat=REPEAT, observations=kind, newest_frame_only=newest,
            packed_timesteps=packed)).session_id
        self.stub.Reset(pb2.ResetRequest(session_id=self.sid))
        self.pb2, self.np, self.rng, self.n = pb2, np, np.random.default_rng(0), n
        self.bytes = 0

    def step(self) -> None:
        a = self.rng.uniform(-1, 1, self.n * ACTION_DIM).astype(self.np.float32)
        resp = self.stub.Step(self.pb2.StepRequest(session_id=self.sid, actions=a), timeout=60)
        self.last = resp

    def bytes_per_env_step(self) -> float:
        return self.last.ByteSize() / self.n


class _Client:
    """Our server through cp3er_client.RemoteVectorEnv."""

    def __init__(self, port: int, n: int, pixels: bool, size: int) -> None:
        import numpy as np
        from cp3er_client import RemoteVectorEnv

        self.env = RemoteVectorEnv(
            f"127.0.0.1:{port}", TASK, n, observations="pixels" if pixels else "state",
            frame_stack=STACK, action_repeat=REPEAT, image_size=size, seed=0)
        self.env.reset(seed=0)
        self.np, self.rng, self.n = np, np.random.default_rng(0), n

    def step(self) -> None:
        a = self.rng.uniform(-1, 1, (self.n, ACTION_DIM)).astype(self.np.float32)
        self.env.step(a)


class _EnvPool:
    def __init__(self, n: int, pixels: bool, size: int) -> None:
        import envpool
        import numpy as np

        if pixels:
            raise ValueError("EnvPool's DMC tasks have no pixel observation")
        threads = max(1, min(n, len(os.sched_getaffinity(0))))
        self.env = envpool.make_dm("CheetahRun-v1", num_envs=n, batch_size=n, frame_skip=REPEAT,
                                   num_threads=threads, seed=0)
        self.env.reset()
        self.np, self.rng, self.n = np, np.random.default_rng(0), n

    def step(self) -> None:
        a = self.rng.uniform(-1, 1, (self.n, ACTION_DIM)).astype(self.np.float32)
        self.env.step(a)


def _latency(port: int, method: str, request: bytes, calls: int) -> float:
    import grpc

    ch = grpc.insecure_channel(f"127.0.0.1:{port}")
    call = ch.unary_unary(method)
    for _ in range(200):
        call(request, timeout=10)
    ts = []
    for _ in range(calls):
        t = time.perf_counter()
        call(request, timeout=10)
        ts.append(time.perf_counter() - t)
    ch.close()
    return statistics.median(ts) * 1e3


def worker() -> int:
    """JSON lines on stdin: one measurement each, answered on stdout."""
    made: dict[str, Any] = {}
    for line in sys.stdin:
        cmd = json.loads(line)
        op = cmd["op"]
        try:
            if op == "quit":
                return 0
            if op == "latency":
                if cmd["method"].startswith("/cp3er."):
                    from cp3er_env_server.proto import load

                    req = load()[0].ListTasksRequest(prefix="zzz-no-such-task").SerializeToString()
                else:
                    req = b""
                out = {"ms": _latency(cmd["port"], cmd["method"], req, cmd["calls"])}
            else:
                key = json.dumps(cmd["case"], sort_keys=True)
                if key not in made:
                    c = cmd["case"]
                    pix, size, n = c["obs"] == "pixels", c["size"], c["n"]
                    path = c["path"]
                    if path == "dm_control":
                        made[key] = _Dmc(n, pix, size)
                    elif path == "session":
                        made[key] = _Session(n, pix, size)
                    elif path.startswith("grpc"):
                        made[key] = _Grpc(cmd["port"], n, pix, size, path == "grpc_newest",
                                          path.endswith("_packed"))
                    elif path == "client":
                        made[key] = _Client(cmd["port"], n, pix, size)
                    elif path == "envpool":
                        made[key] = _EnvPool(n, pix, size)
                    else:
                        raise ValueError(f"path: unknown {path!r}; allowed {PATHS}")
                m = made[key]
                steps, dt = _timed(m.step, cmd["seconds"], cmd["min_steps"])
                out = {"steps_per_s": steps * cmd["case"]["n"] / dt, "calls": steps}
                if hasattr(m, "bytes_per_env_step"):
                    out["bytes_per_env_step"] = m.bytes_per_env_step()
        except Exception as e:  # reported to the orchestrator, which says so
            out = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(out), flush=True)
    return 0


def echo_server() -> int:
    """A plain grpcio server with one generic method that answers empty bytes."""
    from concurrent import futures

    import grpc

    def echo(request: bytes, context: Any) -> bytes:
        return b""

    handler = grpc.method_handlers_generic_handler(
        "bench.Echo", {"Call": grpc.unary_unary_rpc_method_handler(echo)})
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=8))
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(port, flush=True)
    sys.stdin.read()  # until the orchestrator closes stdin
    server.stop(0)
    return 0


# -- orchestration ---------------------------------------------------------------------------


def _pin(cpus: str | None) -> list[str]:
    return ["taskset", "-c", cpus] if cpus else []


def _env(extra_path: list[str]) -> dict[str, str]:
    env = dict(os.environ, LP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(
        [*extra_path, *SRC_PATHS, *filter(None, [os.environ.get("PYTHONPATH")])])
    env.setdefault("MUJOCO_GL", "egl")
    return env


class Worker(JsonLinesProcess):
    """This script in `--worker` mode, pinned to `cpus`, with `extra_path` on its PYTHONPATH."""

    def __init__(self, name: str, cpus: str | None, extra_path: list[str], timeout: float):
        super().__init__(f"worker {name}",
                         [*_pin(cpus), sys.executable, str(Path(__file__).resolve()), "--worker"],
                         ROOT, _env(extra_path), timeout, {"op": "quit"})


class Server:
    """Our server, pinned, on a free port (the server package's launcher)."""

    def __init__(self, cpus: str | None, extra: list[str]) -> None:
        try:
            self.server = LocalServer("--log-level", "WARNING", "--idle-timeout", "0", *extra,
                                      command=[*_pin(cpus), *PYTHON_COMMAND], base_env=_env([]),
                                      cwd=ROOT)
        except (RuntimeError, TimeoutError) as e:
            raise SystemExit(f"bench_envs: our server did not start: {e}") from e
        self.p = self.server.proc
        self.port = self.server.port

    def stop(self) -> None:
        self.server.stop()


class Echo:
    def __init__(self, cpus: str | None) -> None:
        self.p = subprocess.Popen(
            [*_pin(cpus), sys.executable, str(Path(__file__).resolve()), "--echo-server"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=_env([]), cwd=ROOT)
        assert self.p.stdout is not None
        self.port = int(self.p.stdout.readline())

    def stop(self) -> None:
        assert self.p.stdin is not None
        self.p.stdin.close()
        try:
            self.p.wait(30)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()


def ensure_envpool(log) -> tuple[bool, str]:
    """EnvPool importable from its own folder (pip-installed there on first use)."""
    probe = [sys.executable, "-c", "import envpool; print(envpool.__version__)"]
    env = dict(os.environ, PYTHONPATH=str(ENVPOOL_DIR))

    def version() -> str | None:
        r = subprocess.run(probe, env=env, capture_output=True, text=True, timeout=120)
        return r.stdout.strip() if r.returncode == 0 else None

    if ENVPOOL_DIR.is_dir() and version() == ENVPOOL_VERSION:
        return True, f"EnvPool {ENVPOOL_VERSION} from {ENVPOOL_DIR.relative_to(ROOT)}"
    log(f"installing EnvPool {ENVPOOL_VERSION} into {ENVPOOL_DIR} (pip, once)")
    r = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--target", str(ENVPOOL_DIR),
         f"envpool=={ENVPOOL_VERSION}"], capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        tail = " ".join((r.stderr or r.stdout).split())[-300:]
        return False, (f"EnvPool {ENVPOOL_VERSION} could not be installed for Python "
                       f"{platform.python_version()} ({tail})")
    v = version()
    if v != ENVPOOL_VERSION:
        return False, f"EnvPool {ENVPOOL_VERSION} installed but does not import (got {v!r})"
    return True, f"EnvPool {ENVPOOL_VERSION} installed into {ENVPOOL_DIR.relative_to(ROOT)}"


def fmt(xs: list[float], digits: int = 0) -> str:
    med = statistics.median(xs)
    return f"{med:,.{digits}f} [{min(xs):,.{digits}f}, {max(xs):,.{digits}f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5, help="rounds (>= 5 for the doc's figures)")
    ap.add_argument("--seconds", type=float, default=1.0, help="timed seconds per measurement")
    ap.add_argument("--min-steps", type=int, default=3, help="fewest timed calls per measurement")
    ap.add_argument("--envs", default="1,8,64", help="envs per session, states")
    ap.add_argument("--pixel-envs", default="1,8", help="envs per session, pixels")
    ap.add_argument("--sizes", default="84,64", help="pixel sizes ('' for none)")
    ap.add_argument("--worker-envs", default="8,64",
                    help="envs per session, states, on the --workers N server ('' for none)")
    ap.add_argument("--worker-pixel-envs", default="8",
                    help="envs per session, 84x84 pixels, on the --workers N server")
    ap.add_argument("--calls", type=int, default=1000, help="empty calls per round")
    ap.add_argument("--no-envpool", action="store_true", help="leave the anchor out")
    ap.add_argument("--server-args", default="", help="extra flags for our server")
    ap.add_argument("--write", action="store_true", help=f"rewrite the {BEGIN} section of {DOC}")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--echo-server", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        return worker()
    if args.echo_server:
        return echo_server()
    if args.rounds < 1:
        ap.error("--rounds: at least 1")

    def log(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    started = time.monotonic()
    date = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load0 = os.getloadavg()
    allowed = sorted(os.sched_getaffinity(0))
    can_pin = len(allowed) >= 2 and subprocess.run(
        ["taskset", "-c", str(allowed[0]), "true"], capture_output=True).returncode == 0
    client_cpu = str(allowed[0]) if can_pin else None
    server_cpu = str(allowed[1]) if can_pin else None
    both = ",".join(str(c) for c in allowed[:2]) if can_pin else None
    pin_note = (f"env work (our server with `--workers 1`, the echo server, the in-process "
                f"loops) pinned to CPU {server_cpu}, the gRPC clients to CPU {client_cpu}, "
                f"EnvPool and our server with `--workers {len(allowed)}` to CPUs "
                f"{','.join(str(c) for c in allowed)} (taskset)"
                if can_pin else "no pinning (fewer than 2 CPUs or no taskset)")

    envpool_ok, envpool_note = (False, "EnvPool left out (--no-envpool)")
    if not args.no_envpool:
        envpool_ok, envpool_note = ensure_envpool(log)
    log(envpool_note)

    n_workers = len(allowed)
    worker_envs = {int(x) for x in args.worker_envs.split(",") if x}
    worker_pixel_envs = {int(x) for x in args.worker_pixel_envs.split(",") if x}
    all_cpus = ",".join(str(c) for c in allowed) if can_pin else None
    cases: list[dict] = []
    for n in [int(x) for x in args.envs.split(",") if x]:
        for path in PATHS:
            if path == "envpool" and not envpool_ok:
                continue
            if path.startswith("grpc_workers") and (n_workers < 2 or n not in worker_envs):
                continue
            if path == "grpc_newest":  # frames only: a state session has none
                continue
            cases.append({"path": path, "obs": "state", "size": 84, "n": n})
    for size in [int(x) for x in args.sizes.split(",") if x]:
        for n in [int(x) for x in args.pixel_envs.split(",") if x]:
            for path in PATHS[:-1]:
                if path.endswith("_packed"):  # the states rows show what packing saves
                    continue
                if path == "grpc_workers" and (
                        n_workers < 2 or size != 84 or n not in worker_pixel_envs):
                    continue
                cases.append({"path": path, "obs": "pixels", "size": size, "n": n})

    timeout = 600.0
    workers = {p: Worker(p, server_cpu, [], timeout) for p in ("dm_control", "session")}
    workers["client"] = Worker("client", client_cpu, [], timeout)
    workers["grpc"] = workers["client"]  # the gRPC clients in one process, one at a time
    workers["grpc_workers"] = workers["client"]
    workers["grpc_newest"] = workers["client"]
    workers["grpc_packed"] = workers["client"]
    workers["grpc_workers_packed"] = workers["client"]
    if envpool_ok:
        workers["envpool"] = Worker("envpool", both, [str(ENVPOOL_DIR)], timeout)
    server = Server(server_cpu, ["--workers", "1", *shlex.split(args.server_args)])
    server_w = (Server(all_cpus, ["--workers", str(n_workers), *shlex.split(args.server_args)])
                if any(c["path"] == "grpc_workers" for c in cases) else None)
    echo = Echo(server_cpu)
    results: dict[str, list[float]] = {}
    wire: dict[str, float] = {}
    errors: dict[str, str] = {}
    lat: dict[str, list[float]] = {"ours": [], "echo": []}

    def key(c: dict) -> str:
        return f"{c['path']}|{c['obs']}|{c['size']}|{c['n']}"

    try:
        for r in range(args.rounds):
            log(f"round {r + 1}/{args.rounds}")
            for name, port, method in (
                ("ours", server.port, "/cp3er.env.v1.EnvService/ListTasks"),
                ("echo", echo.port, "/bench.Echo/Call"),
            )[:: 1 if r % 2 == 0 else -1]:
                out = workers["client"].ask(
                    {"op": "latency", "port": port, "method": method, "calls": args.calls})
                lat[name].append(out["ms"])
            # Per round the paths of a case run back to back, in an order rotating per round.
            groups: dict[str, list[dict]] = {}
            for c in cases:
                groups.setdefault(f"{c['obs']}|{c['size']}|{c['n']}", []).append(c)
            for group in groups.values():
                shift = r % len(group)
                for c in group[shift:] + group[:shift]:
                    k = key(c)
                    if k in errors:
                        continue
                    port = server_w.port if c["path"].startswith("grpc_workers") else server.port
                    out = workers[c["path"]].ask({
                        "op": "measure", "case": c, "port": port,
                        "seconds": args.seconds, "min_steps": args.min_steps})
                    if "error" in out:
                        errors[k] = out["error"]
                        log(f"{k}: {out['error']}")
                        continue
                    results.setdefault(k, []).append(out["steps_per_s"])
                    if "bytes_per_env_step" in out:
                        wire[k] = out["bytes_per_env_step"]
    finally:
        for w in {id(w): w for w in workers.values()}.values():
            w.close()
        server.stop()
        if server_w is not None:
            server_w.stop()
        echo.stop()
    load1 = os.getloadavg()
    minutes = (time.monotonic() - started) / 60

    # -- report ------------------------------------------------------------------------------
    def med(k: str) -> float | None:
        xs = results.get(k)
        return statistics.median(xs) if xs else None

    def ratio(a: float | None, b: float | None) -> str:
        return f"{a / b:.2f}" if a and b else "-"

    cmd = "python scripts/bench_envs.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    lines = [
        "## Env data path: in-process, our server and EnvPool (issue 13)",
        "",
        f"Command: `{cmd.strip()}` ({date}, {minutes:.1f} min for the whole run).",
        f"Machine: {lscpu_model()}, {os.cpu_count()} CPUs ({len(allowed)} usable), "
        f"{platform.system()} {platform.release()}, Python {platform.python_version()}; "
        f"{pin_note}; LP_NUM_THREADS=1. Load average (1, 5, 15 min) "
        f"{load0[0]:.2f}, {load0[1]:.2f}, {load0[2]:.2f} at the start, "
        f"{load1[0]:.2f}, {load1[1]:.2f}, {load1[2]:.2f} at the end "
        "(the cores are shared with other work, so the figures carry its noise).",
        "",
        f"Task {TASK}, action repeat {REPEAT}, frame stack {STACK} for pixels. Figures: agent "
        "steps per second summed over the envs of one session (one agent step = 2 simulator "
        f"steps, and one rendered frame for pixels), median [min, max] over {args.rounds} "
        f"rounds of {args.seconds:g} s each, paths interleaved. Anchor: {envpool_note}; its "
        "DMC tasks have no pixel observation, so pixel rows have no anchor. Ratios are of "
        "medians. Wire bytes: the serialized StepResponse per env step. dm_control's own "
        "`physics.render` (a new camera per call) is slower than the server's renderer, so "
        "for pixels the in-process figure to compare with is our `Session`'s.",
        "",
    ]
    ours_ms, echo_ms = statistics.median(lat["ours"]), statistics.median(lat["echo"])
    lines += [
        "| empty call (median of the per-round medians of "
        f"{args.calls} calls) | ms [min, max] |",
        "|---|---:|",
        f"| our server, `ListTasks` with a prefix no task has | {fmt(lat['ours'], 3)} |",
        f"| plain grpcio server, one generic echo method | {fmt(lat['echo'], 3)} |",
        "",
    ]
    table_head = [
        "| observations | envs | path | steps/s median [min, max] | / dm_control | / `Session` "
        "| / EnvPool | wire bytes per env step |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    lines += table_head
    seen = []
    for c in cases:
        g = (c["obs"], c["size"], c["n"])
        if g not in seen:
            seen.append(g)
    for obs, size, n in seen:
        base = med(f"dm_control|{obs}|{size}|{n}")
        sess = med(f"session|{obs}|{size}|{n}")
        anchor = med(f"envpool|{obs}|{size}|{n}")
        what = "states" if obs == "state" else f"pixels {size}x{size}"
        for path in PATHS:
            k = f"{path}|{obs}|{size}|{n}"
            label = LABELS[path].format(w=n_workers)
            if k in errors:
                lines.append(f"| {what} | {n} | {label} | failed: {errors[k]} | | | | |")
                continue
            if k not in results:
                continue
            m = med(k)
            wb = f"{wire[k]:,.0f}" if k in wire else ""
            lines.append(f"| {what} | {n} | {label} | {fmt(results[k])} | "
                         f"{ratio(m, base)} | {ratio(m, sess)} | "
                         f"{ratio(m, anchor) if obs == 'state' else '-'} | "
                         f"{wb} |")
    # Goals of issue 13 that this run can judge.
    goals = [f"empty call <= 0.3 ms: {'met' if ours_ms <= 0.3 else 'missed'} "
             f"({ours_ms:.3f} ms; the echo server {echo_ms:.3f} ms)"]
    r8 = med("grpc_packed|state|84|8"), med("dm_control|state|84|8"), med("grpc|state|84|8")
    if r8[0] and r8[1]:
        x = r8[0] / r8[1]
        goals.append(f"states at 8 envs, one worker >= 0.8x in-process: "
                     f"{'met' if x >= 0.8 else 'missed'} ({x:.2f} packed, the agent's default; "
                     f"{ratio(r8[2], r8[1])} unpacked)")
    for size in [int(x) for x in args.sizes.split(",") if x]:
        worst = [g / b for n in [int(x) for x in args.pixel_envs.split(",") if x]
                 if (b := med(f"session|pixels|{size}|{n}")) and (g := med(f"grpc|pixels|{size}|{n}"))]
        if worst:
            goals.append(f"pixels {size}x{size}, one worker >= 0.97x in-process (our `Session`, "
                         "the same renderer): "
                         f"{'met' if min(worst) >= 0.97 else 'missed'} (lowest {min(worst):.2f})")
    one_w = f"{n_workers} workers"
    r64 = (med("grpc_workers|state|84|64"), med("dm_control|state|84|64"),
           med("envpool|state|84|64"), med("grpc|state|84|64"))
    if r64[0] and r64[1]:
        x = r64[0] / r64[1]
        goals.append(f"states at 64 envs, {one_w} >= 1.6x in-process: "
                     f"{'met' if x >= 1.6 else 'missed'} ({x:.2f}; "
                     f"{ratio(r64[0], r64[3])}x our server with one worker)")
    if r64[0] and r64[2]:
        x = r64[0] / r64[2]
        goals.append(f"states at 64 envs, {one_w} >= 0.5x EnvPool: "
                     f"{'met' if x >= 0.5 else 'missed'} ({x:.2f})")
    for n in sorted(worker_pixel_envs):
        px = med(f"grpc_workers|pixels|84|{n}"), med(f"grpc|pixels|84|{n}")
        if all(px):
            x = px[0] / px[1]
            goals.append(f"pixels 84x84 at {n} envs, {one_w} >= 1.6x one: "
                         f"{'met' if x >= 1.6 else 'missed'} ({x:.2f})")
    newest = [wire[k] / (3 * int(k.split("|")[2]) ** 2) for k in wire
              if k.startswith("grpc_newest|")]
    if newest:
        goals.append("wire bytes per env step, newest frame only, <= 1.05x one frame: "
                     f"{'met' if max(newest) <= 1.05 else 'missed'} (highest {max(newest):.4f})")
    lines += ["", "Goals (issue 13) this run judges: " + "; ".join(goals) + "."]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_doc_section(DOC, BEGIN, END, text, "<!-- END env-server -->")
        log(f"wrote the {BEGIN} section of {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
