"""Env steps per second, in-process versus over gRPC: `cp3er-env-server-bench --help`.

For each task and envs-per-session count it measures, at the same options (84x84, frame stack
3, action repeat 2, pixels only):

* in-process: the server's own `Session` (same frame stacking, action repeat, autoreset and
  renderer) stepped directly on this thread;
* gRPC, 1 server: one server process, one client session, unary `Step` calls;
* gRPC, 2 servers: two server processes, one session and one client thread each.

Throughput counts agent steps summed over envs (each is `action_repeat` simulator steps and one
rendered frame). It prints the table and the ratios and rewrites only the section between
`<!-- BEGIN env-server -->` and `<!-- END env-server -->` of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

BEGIN, END = "<!-- BEGIN env-server -->", "<!-- END env-server -->"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


class _Server:
    def __init__(self, backend: str) -> None:
        self.tmp = tempfile.TemporaryDirectory()
        pf = Path(self.tmp.name) / "port"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cp3er_env_server.server", "--port", "0", "--port-file",
             str(pf), "--render-backend", backend, "--log-level", "WARNING"],
            stdout=subprocess.DEVNULL,
        )
        deadline = time.monotonic() + 120
        while not pf.is_file():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("benchmark server did not start")
            time.sleep(0.05)
        self.port = int(pf.read_text())

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.tmp.cleanup()


def _timed(step, seconds: float, min_steps: int) -> tuple[int, float]:
    step()  # warm-up (first frames, caches)
    n, t0 = 0, time.perf_counter()
    while n < min_steps or time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n, time.perf_counter() - t0


def _in_process(task: str, num_envs: int, args) -> float:
    from .proto import load
    from .session import Options, Session
    from .tasks import Registry

    pb2, _ = load()
    registry = _in_process.registry = getattr(_in_process, "registry", None) or Registry()
    opts = Options(num_envs, 0, 3, 2, args.size, "", True, False)
    s = Session("bench", registry.entry(task), opts, pb2)
    s.build()
    ids = list(range(num_envs))
    s.reset(ids, [])
    rng = np.random.default_rng(0)
    dim = len(s.spec.action_low)

    def step():
        s.step(ids, rng.uniform(-1, 1, (num_envs, dim)).astype(np.float32))

    n, dt = _timed(step, args.seconds, args.min_steps)
    s.close()
    return n * num_envs / dt


def _grpc(task: str, num_envs: int, ports: list[int], args) -> float:
    import grpc

    from .proto import load

    pb2, pb2_grpc = load()
    results: list[tuple[int, float]] = [(0, 1.0)] * len(ports)
    barrier = threading.Barrier(len(ports))

    def client(k: int, port: int) -> None:
        ch = grpc.insecure_channel(
            f"127.0.0.1:{port}", options=[("grpc.max_receive_message_length", 64 << 20)]
        )
        stub = pb2_grpc.EnvServiceStub(ch)
        sid = stub.OpenSession(pb2.OpenSessionRequest(
            task=task, num_envs=num_envs, seed=k, image_size=args.size)).session_id
        stub.Reset(pb2.ResetRequest(session_id=sid))
        rng = np.random.default_rng(k)
        dim = 6 if task.startswith("dmc/cheetah") else 4
        barrier.wait()

        def step():
            a = rng.uniform(-1, 1, num_envs * dim).astype(np.float32)
            stub.Step(pb2.StepRequest(session_id=sid, actions=a))

        results[k] = _timed(step, args.seconds, args.min_steps)
        stub.CloseSession(pb2.CloseSessionRequest(session_id=sid))
        ch.close()

    threads = [threading.Thread(target=client, args=(k, p)) for k, p in enumerate(ports)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(n * num_envs / dt for n, dt in results)


def _write_docs(path: Path, section: str) -> None:
    text = path.read_text() if path.is_file() else "# Benchmarks\n"
    block = f"{BEGIN}\n{section.rstrip()}\n{END}"
    if BEGIN in text and END in text:
        head, rest = text.split(BEGIN, 1)
        _, tail = rest.split(END, 1)
        text = head + block + tail
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cp3er-env-server-bench", description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="dmc/cheetah_run,metaworld/hammer-v3")
    p.add_argument("--envs", default="1,8", help="envs per session, comma-separated")
    p.add_argument("--size", type=int, default=84)
    p.add_argument("--seconds", type=float, default=2.0, help="timed seconds per measurement")
    p.add_argument("--rounds", type=int, default=2,
                   help="rounds of the three measurements, interleaved; the best of each is kept")
    p.add_argument("--min-steps", type=int, default=2, help="fewest timed steps per measurement")
    p.add_argument("--render-backend", default="auto", choices=("auto", "egl", "osmesa"))
    p.add_argument("--docs", type=Path, default=None,
                   help="benchmarks file to update (default: docs/benchmarks.md of the checkout)")
    p.add_argument("--no-docs", action="store_true", help="print only")
    args = p.parse_args(argv)

    from .render import configure_backend

    backend, how = configure_backend(args.render_backend)
    if backend is None:
        print(f"no render backend: {how}", file=sys.stderr)
        return 1
    load0 = os.getloadavg()[0]
    tasks = [t for t in args.tasks.split(",") if t]
    envs = [int(x) for x in args.envs.split(",") if x]
    servers = [_Server(backend), _Server(backend)]
    rows = []
    try:
        for task in tasks:
            for n in envs:
                inproc = one = two = 0.0
                for _ in range(args.rounds):  # interleaved, best of: the least disturbed
                    inproc = max(inproc, _in_process(task, n, args))
                    one = max(one, _grpc(task, n, [servers[0].port], args))
                    two = max(two, _grpc(task, n, [s.port for s in servers], args))
                rows.append((task, n, inproc, one, two))
                print(f"{task:22s} envs={n}: in-process {inproc:8.1f}/s  gRPC 1 server "
                      f"{one:8.1f}/s ({one / inproc:.3f}x)  2 servers {two:8.1f}/s "
                      f"({two / one:.2f}x of 1)", flush=True)
    finally:
        for s in servers:
            s.stop()
    load1 = os.getloadavg()[0]
    cmd = "cp3er-env-server-bench " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    lines = [
        "## Environment server: in-process vs gRPC",
        "",
        f"Machine: {_cpu_model()}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}; render backend {how}. "
        f"Load average (1 min) {load0:.2f} at start, {load1:.2f} at end (the machine is shared).",
        "",
        f"Command: `{cmd.strip()}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
        f"Options: {args.size}x{args.size} pixels, frame stack 3, action repeat 2; "
        f"{args.seconds:g} s timed per measurement, best of {args.rounds} interleaved rounds.",
        "Throughput: agent steps per second summed over the session's envs (each agent step is "
        "2 simulator steps and 1 rendered frame). gRPC: unary `Step`, client in one process.",
        "",
        "| task | envs/session | in-process steps/s | gRPC 1 server steps/s | gRPC / in-process "
        "(target >= 0.95) | gRPC 2 servers steps/s | 2 servers / 1 (target >= 1.8) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for task, n, inproc, one, two in rows:
        lines.append(f"| {task} | {n} | {inproc:.1f} | {one:.1f} | {one / inproc:.3f} | "
                     f"{two:.1f} | {two / one:.2f} |")
    cores = os.cpu_count() or 1
    worst = min(one / inproc for *_, inproc, one, _ in rows) if rows else 0.0
    scale = min(two / one for *_, one, two in rows) if rows else 0.0
    lines += [
        "",
        f"Targets: gRPC / in-process >= 0.95 {'met' if worst >= 0.95 else 'missed'} "
        f"(lowest {worst:.3f}); 2 servers >= 1.8x one {'met' if scale >= 1.8 else 'missed'} "
        f"(lowest {scale:.2f}).",
    ]
    if max(load0, load1) > cores:
        lines.append(
            f"The load average ({max(load0, load1):.1f}) was above the {cores} cores during the "
            "run: other processes took CPU time, so cells differ by contention as much as by "
            "path, and a second server process has no free core to run on. With llvmpipe the "
            "render (all of an env step's cost here) already uses every core, so two servers "
            "can only scale on a machine with idle cores or a GPU."
        )
    section = "\n".join(lines) + "\n"
    if not args.no_docs:
        docs = args.docs
        if docs is None:
            here = Path(__file__).resolve()
            root = next((q for q in here.parents if (q / "proto" / "cp3er").is_dir()),
                        Path.cwd())
            docs = root / "docs" / "benchmarks.md"
        _write_docs(docs, section)
        print(f"wrote {docs}")
    print(section)
    return 0


if __name__ == "__main__":
    sys.exit(main())
