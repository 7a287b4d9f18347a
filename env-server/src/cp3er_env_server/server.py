"""The gRPC server: `cp3er-env-server --help`.

Contract: proto/cp3er/env/v1/env.proto. This module is the process: its flags, the render
backend, the env worker processes, the task registry, the gRPC server and its health and
reflection services, and the drain on SIGTERM or SIGINT. The service's methods are
service.py's (the session table, OpenSession's admission in admission.py, Step and StepStream
in stream.py); how requests and responses cross the wire, and the token check, wire.py's.

`cp3er-env-server probe ...` is a health probe client (for Docker HEALTHCHECK and Kubernetes exec
probes): see `cp3er-env-server probe --help`.
"""

from __future__ import annotations

import argparse
import dataclasses
import ipaddress
import logging
import os
import signal
import sys
import threading
from concurrent import futures
from pathlib import Path
from typing import TYPE_CHECKING

from .wire import SERVICE, auth_interceptor, service_handler

if TYPE_CHECKING:
    from .service import Servicer

log = logging.getLogger("cp3er_env_server")

# The shortest interval between a client's keepalive pings that the server accepts (env.proto,
# "Keepalive").
MIN_PING_INTERVAL_MS = 5000


def parse_bytes(text: str) -> int:
    """`--memory-budget`: bytes, or with a suffix K, M, G, T (powers of 1024), e.g. 8G."""
    s = text.strip().upper().removesuffix("IB").removesuffix("B")
    mult = 1
    for i, suffix in enumerate("KMGT", start=1):
        if s.endswith(suffix):
            s, mult = s[:-1], 1024**i
            break
    try:
        v = float(s) * mult
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a byte count (e.g. 8000000000, 8G or 512M)"
        ) from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: a byte count is >= 0")
    return int(v)


def _is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cp3er-env-server",
        description="gRPC environment server (cp3er.env.v1.EnvService): DeepMind Control, "
        "Meta-World v3 and Gymnasium tasks with frame stacking and action repeat.",
    )
    p.add_argument("--listen", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1, loopback only). Any other "
                   "address needs --tls-cert/--tls-key with --token, or --insecure")
    p.add_argument("--port", type=int, default=50051, help="TCP port; 0 picks a free one")
    p.add_argument("--port-file", type=Path,
                   help="write the bound port (one line) to this file once serving")
    p.add_argument("--max-sessions", type=int, default=64,
                   help="sessions held at once; more get RESOURCE_EXHAUSTED")
    p.add_argument("--max-envs", type=int, default=1024,
                   help="envs held at once across all sessions (default 1024); an OpenSession "
                   "that would exceed it gets RESOURCE_EXHAUSTED")
    p.add_argument("--memory-budget", type=parse_bytes, default=None, metavar="BYTES",
                   help="resident memory the server may hold, in bytes or with a K/M/G suffix "
                   "(default: 0.75 x the memory the process may use: the smallest of physical "
                   "memory, the cgroup limit and RLIMIT_AS). OpenSession is admitted against "
                   "each task's measured memory per env (before it is measured: against a "
                   "lower bound, the MuJoCo model and data of one bare env of the task); what "
                   "would not fit gets RESOURCE_EXHAUSTED")
    p.add_argument("--render-backend", choices=("auto", "egl", "osmesa"), default="auto",
                   help="MuJoCo GL backend; auto tries egl then osmesa and logs the choice")
    p.add_argument("--render-quality", choices=("suite", "fast"), default="suite",
                   help="how sessions that do not choose (render_quality UNSPECIFIED) draw their "
                        "frames: suite (the model's shadows and multisampling, as the suite "
                        "renders) or fast (neither: 8-18x cheaper on a software renderer)")
    p.add_argument("--idle-timeout", type=float, default=600.0,
                   help="seconds without a call after which a session is closed (0: never)")
    p.add_argument("--max-message-bytes", type=int, default=64 << 20,
                   help="largest request or response message (default 64 MiB)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    p.add_argument("--gym-ids", default="HalfCheetah-v5,Hopper-v5,Walker2d-v5",
        help="comma-separated Gymnasium ids ListTasks advertises (any registered id opens)")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate chain for TLS")
    p.add_argument("--tls-key", type=Path, help="PEM private key for TLS")
    p.add_argument("--token-file", type=Path,
                   help="file holding the shared token (or set CP3ER_ENV_TOKEN); checked on "
                   "every call as metadata 'authorization: Bearer <token>'")
    p.add_argument("--insecure", action="store_true",
                   help="allow a non-loopback address without TLS and token (logs a warning)")
    p.add_argument("--drain-seconds", type=float, default=10.0,
                   help="on SIGTERM/SIGINT, how long in-flight calls may finish")
    p.add_argument("--workers", type=int, default=0,
                   help="env worker processes that step the sessions' envs (default 0: one per "
                   "core the process may use: its CPU affinity, capped by a cgroup CPU "
                   "quota). A session's envs are split over min(num_envs, N) of them; 1 steps "
                   "every env in the server process itself, one thread per session")
    p.add_argument("--handler-threads", type=int, default=0,
                   help="gRPC handler threads (0: 2 x max-sessions + 8)")
    p.add_argument("--keep-sessions-on-cancel", action="store_true",
                   help="do not close the sessions of a StepStream the client cancels")
    p.add_argument("--tasks-module", action="append", default=[], metavar="MODULE",
                   help="serve the tasks of MODULE too (repeatable): a dotted module name "
                   "(installed or on PYTHONPATH) or the path of a .py file, defining "
                   "register_tasks(registry), which calls registry.add_task(name, make_env) "
                   "for each task: make_env(render_size, camera) returns an EnvAdapter "
                   "(cp3er_env_server.adapter). The env worker processes load it too. See the "
                   "package README, 'Your own tasks'")
    return p


def main(argv: list[str] | None = None) -> int:
    """`cp3er-env-server`: parse the flags, build the server, serve until SIGTERM or SIGINT
    (then drain). `cp3er-env-server probe ...` is the health probe (probe.py)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "probe":
        from .probe import main as probe_main

        return probe_main(argv[1:])
    args = build_parser().parse_args(argv)
    auth = _check_flags(args)
    if auth is None:
        return 2
    built = _build_servicer(args)
    if built is None:
        return 2
    servicer, pb2 = built
    server = _grpc_server(args, servicer, pb2, auth)
    if server is None:
        return 2
    return _serve(args, servicer, auth, *server)


@dataclasses.dataclass
class _Auth:
    """How callers are checked: the shared token ("" for none) and whether TLS is on."""

    token: str
    tls: bool


def _check_flags(args: argparse.Namespace) -> _Auth | None:
    """Checks the flags that go together, sets up logging and resolves --workers 0; returns
    the server's auth, or None (logged) when the flags cannot run."""
    if args.max_envs < 1:
        log.error("--max-envs must be >= 1")
        return None
    if args.workers < 0 or args.handler_threads < 0:
        log.error("--workers and --handler-threads must be >= 0 (0: the default)")
        return None
    from .pool import usable_cpus

    args.cores = usable_cpus()
    if args.workers > 256:
        log.error("--workers %d: at most 256 env worker processes (this process may use %d "
                  "cores); the gRPC handler threads are --handler-threads", args.workers,
                  args.cores)
        return None
    args.workers = args.workers or args.cores
    logging.basicConfig(
        level=args.log_level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    token = os.environ.get("CP3ER_ENV_TOKEN", "")
    if args.token_file:
        token = args.token_file.read_text().strip()
    tls = args.tls_cert is not None or args.tls_key is not None
    if tls and (args.tls_cert is None or args.tls_key is None):
        log.error("--tls-cert and --tls-key go together")
        return None
    if tls and not token:
        log.error("TLS needs a shared token: --token-file or CP3ER_ENV_TOKEN")
        return None
    if not _is_loopback(args.listen):
        if not (tls and token) and not args.insecure:
            log.error(
                "refusing to listen on non-loopback address %s without TLS and a token; give "
                "--tls-cert, --tls-key and --token-file, or --insecure", args.listen)
            return None
        if not (tls and token):
            log.warning(
                "INSECURE: listening on %s with no TLS and no token; anyone who reaches this "
                "port can drive the server", args.listen)
    if token and not tls:
        log.warning("a token without TLS travels in clear text; give --tls-cert/--tls-key")
    return _Auth(token, tls)


def _build_servicer(args: argparse.Namespace):
    """The render backend, the env worker processes (started first, so that they import
    meanwhile), the task registry with the tasks modules, and the Servicer; returns
    (servicer, pb2), or None (logged) when a tasks module cannot be loaded."""
    from . import taskmodules
    from .proto import load
    from .render import configure_backend, last_gl_renderer

    backend, how = configure_backend(args.render_backend)
    if backend is None:
        log.warning("render backend: %s", how)
    else:
        log.info("render backend: %s", how)
    # gRPC's modules (_grpc_server's) are imported before the env worker processes start, so
    # that this process is done with them while the workers import their simulators.
    import grpc  # noqa: F401
    from grpc_health.v1 import health  # noqa: F401
    from grpc_reflection.v1alpha import reflection  # noqa: F401

    from .service import Servicer
    from .tasks import Registry

    args.tasks_module = [taskmodules.resolve(m) for m in args.tasks_module]
    pb2, _ = load()
    pool = None
    box: list[Servicer] = []
    if args.workers > 1:
        from .pool import Pool

        def on_death(worker, why: str) -> None:
            if box:
                box[0].worker_died(worker, why)

        pool = Pool(args.workers, args.gym_ids, args.tasks_module, args.log_level, on_death)
    registry = Registry(tuple(x for x in args.gym_ids.split(",") if x))
    try:
        taskmodules.load(registry, args.tasks_module)
    except taskmodules.TasksModuleError as e:
        log.error("%s", e)
        if pool is not None:
            pool.stop()
        return None
    servicer = Servicer(args, pb2, registry, backend is not None,
                        render_backend=backend or "", gl_renderer=last_gl_renderer(), pool=pool)
    box.append(servicer)
    if pool is not None:
        log.info("env worker processes: %d (pids %s)", len(pool),
                 ", ".join(str(p) for p in pool.pids()))
        if len(pool) > args.cores:
            log.warning("--workers %d is more than the %d cores this process may use",
                        len(pool), args.cores)
    else:
        log.info("env worker processes: none (--workers 1): envs step in this process")
    b = servicer.budget
    log.info("budget: %d envs (--max-envs), memory %d bytes (%s; resident at start %d)",
             b.max_envs, b.budget_bytes, b.source, b.base_rss)
    return servicer, pb2


def _grpc_server(args: argparse.Namespace, servicer: Servicer, pb2, auth: _Auth):
    """The gRPC server with the service, health and reflection, bound to --listen:--port;
    returns (server, health servicer, health_pb2, shown host, port), or None (logged) when it
    cannot listen."""
    import grpc
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection

    workers = args.handler_threads or 2 * args.max_sessions + 8
    interceptors = [auth_interceptor(auth.token)] if auth.token else []
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="grpc"),
        interceptors=interceptors,
        options=[
            ("grpc.max_receive_message_length", args.max_message_bytes),
            ("grpc.max_send_message_length", args.max_message_bytes),
            ("grpc.so_reuseport", 0),
            # Clients keep idle connections alive with pings (the agent every 20 s, while its
            # stream waits out an evaluation): accept one every 5 s, calls in flight or not.
            # With gRPC's default (one every 5 minutes, then GOAWAY too_many_pings) the agent's
            # training stream would drop during any evaluation longer than a minute.
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.min_ping_interval_without_data_ms", MIN_PING_INTERVAL_MS),
        ],
        maximum_concurrent_rpcs=workers,
    )
    server.add_generic_rpc_handlers((service_handler(servicer, pb2),))
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    reflection.enable_server_reflection(
        (SERVICE, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME),
        server,
    )
    host = args.listen
    addr = f"[{host}]:{args.port}" if ":" in host and not host.startswith("[") else \
        f"{host}:{args.port}"
    try:
        if auth.tls:
            creds = grpc.ssl_server_credentials(
                [(args.tls_key.read_bytes(), args.tls_cert.read_bytes())]
            )
            port = server.add_secure_port(addr, creds)
        else:
            port = server.add_insecure_port(addr)
    except RuntimeError as e:
        log.error("cannot listen on %s: %s", addr, e)
        return None
    if port == 0:
        log.error("cannot listen on %s", addr)
        return None
    return server, health_servicer, health_pb2, addr.rsplit(":", 1)[0], port


def _serve(args: argparse.Namespace, servicer: Servicer, auth: _Auth, server, health_servicer,
           health_pb2, shown: str, port: int) -> int:
    """Serves, announces the port (stdout, --port-file), and on SIGTERM/SIGINT drains for
    --drain-seconds and stops; returns 0."""
    server.start()
    health_servicer.set("", health_pb2.HealthCheckResponse.SERVING)
    servicer.health = (health_servicer, health_pb2)
    servicer.update_health()
    threading.Thread(target=servicer.monitor, name="health-monitor", daemon=True).start()
    print(f"listening on {shown}:{port}", flush=True)
    log.info(
        "listening on %s:%d (%s; max sessions %d, idle timeout %s s, max message %d bytes)",
        shown, port, "TLS + token" if auth.tls else ("token" if auth.token else "no auth"),
        args.max_sessions, args.idle_timeout, args.max_message_bytes)
    if args.port_file:
        tmp = args.port_file.with_name(args.port_file.name + ".tmp")
        tmp.write_text(f"{port}\n")
        os.replace(tmp, args.port_file)

    stop = threading.Event()

    def on_signal(signum, frame):
        log.info("got %s: draining", signal.Signals(signum).name)
        servicer.draining.set()
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not stop.wait(1.0):
        pass
    health_servicer.enter_graceful_shutdown()
    server.stop(args.drain_seconds).wait()
    servicer.shutdown()
    if servicer.pool is not None:
        servicer.pool.stop()
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
