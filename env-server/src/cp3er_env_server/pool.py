"""Env worker processes (`--workers N`, N > 1): a session's envs stepped on several cores.

Stepping a MuJoCo env holds the GIL (docs/benchmarks.md, "Item 3"), so threads cannot use a
second core: the envs run in N worker processes instead. Each is this module run as
`python -m cp3er_env_server.pool` (a fresh interpreter started with fork+exec by `subprocess`,
never a fork of the server, whose gRPC threads a fork would break), talking to the server over
a Unix socket pair (`multiprocessing.connection.Connection`: length-prefixed pickles).

A session of K envs is split into min(K, N) contiguous shards; shard j is a `session.Session`
of its envs in one worker process, on a thread of its own there (`session.Worker`: its envs,
renderers and GL context live on that thread, as in the server with `--workers 1`). The
shard's `Options.env_offset` is the global index of its first env, so its env seeds, env ids
and messages are those of the whole session: observations are byte-identical at any N.

Messages, server -> worker: `(rid, op, args)`; worker -> server: `(rid, kind, payload,
envs_rebuilt)`, kind "ok", "err" (a SessionError's code and message) or "progress" (a build's
env k done; the server answers `(rid, "go", ok)`). A Step or Reset answers with the shard's
serialized `StepResponse` (or `ResetResponse`): the server concatenates the shards' bytes (a
concatenation of serialized messages merges their repeated fields) and sends them on without
parsing a pixel. A packed session's shards (`packed_timesteps`) answer with their `batch.Batch`
instead (lists and numpy arrays, pickled), which the server merges and writes into the one
`TimestepBatch` of the reply: a concatenation of serialized batches would keep only the last
shard's `bytes` fields. Replies also carry the state of the envs that are not plainly usable (not
started, or broken), which the server mirrors so that it can refuse a call before any shard
steps, as one in-process session does.

A worker that dies (killed, crashed) fails the calls in flight on it and the sessions it held
with UNAVAILABLE naming it, and is started again; the other sessions keep serving.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import logging
import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection

from .budget import Placement

log = logging.getLogger("cp3er_env_server.pool")


def _rss_of(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def usable_cpus(cgroup_root: str = "/sys/fs/cgroup") -> int:
    """The cores this process may use: its CPU affinity, capped by a cgroup CPU quota (a
    container limited to 2 CPUs on a 64-core host sees 64 in its affinity). The default of
    `--workers`."""
    n = len(os.sched_getaffinity(0))
    quota = None
    try:  # cgroup v2: "max 100000" or "200000 100000"
        with open(os.path.join(cgroup_root, "cpu.max")) as f:
            q, period = f.read().split()[:2]
            if q != "max":
                quota = int(q) / int(period)
    except (OSError, ValueError):
        try:  # cgroup v1
            with open(os.path.join(cgroup_root, "cpu", "cpu.cfs_quota_us")) as f:
                q1 = int(f.read())
            with open(os.path.join(cgroup_root, "cpu", "cpu.cfs_period_us")) as f:
                p1 = int(f.read())
            if q1 > 0 and p1 > 0:
                quota = q1 / p1
        except (OSError, ValueError):
            pass
    if quota is not None and quota > 0:
        n = min(n, max(1, -int(-quota // 1)))
    return max(1, n)


# -- the worker process ------------------------------------------------------------------------


class _AbandonedError(Exception):
    """The server abandoned a build (budget, deadline): raised inside `Session.build`."""


def _flags(session, env_ids: list[int]) -> list[tuple[int, bool, str | None]]:
    """(local env index, started, broken) of the given envs that are not plainly usable."""
    out = []
    for i in env_ids:
        slot = session.slots[i] if i < len(session.slots) else None
        if slot is None:
            continue
        if not slot.started or slot.broken is not None:
            out.append((i, slot.started, slot.broken))
    return out


def worker_main(argv: list[str] | None = None) -> int:
    """`python -m cp3er_env_server.pool --fd N ...`: one env worker process. Parse, build (the
    registry with the server's tasks modules), serve the server's calls until it is gone."""
    p = argparse.ArgumentParser(prog="cp3er_env_server.pool")
    p.add_argument("--fd", type=int, required=True)
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--gym-ids", default="")
    p.add_argument("--tasks-module", action="append", default=[])
    p.add_argument("--log-level", default="INFO")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=args.log_level,
        format=f"%(asctime)s %(levelname)s %(name)s[worker {args.index}]: %(message)s",
        stream=sys.stderr,
    )
    conn = Connection(args.fd)
    # The server drains and then closes this worker (EOF on the socket); a Ctrl-C or a SIGTERM
    # sent to the whole process group must not kill it under the calls still draining.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # The render backend: MUJOCO_GL / PYOPENGL_PLATFORM come from the server's environment
    # (render.configure_backend set them before starting this process).
    from . import taskmodules
    from .tasks import Registry

    registry = Registry(tuple(x for x in args.gym_ids.split(",") if x))
    taskmodules.load(registry, args.tasks_module)  # the server loaded them: they load here too
    _EnvWorker(conn, registry).serve()
    return 0


class _EnvWorker:
    """The sessions (shards) of one worker process and the server's calls on them: `serve`
    reads `(rid, op, args)` and answers each from the session's own thread."""

    def __init__(self, conn: Connection, registry) -> None:
        from .batch import Batch
        from .proto import load
        from .session import SessionError, envs_rebuilt
        from .tasks import TaskError

        self.pb2, _ = load()
        self._batch = Batch
        self._envs_rebuilt = envs_rebuilt
        self._errors = (SessionError, TaskError)  # answered as their status
        self.conn = conn
        self.registry = registry
        self.send_lock = threading.Lock()
        self.sessions: dict[str, tuple[object | None, object]] = {}  # sid -> (Session, Worker)
        self.builds: dict[int, tuple[threading.Event, list[bool]]] = {}

    def serve(self) -> None:
        self.send(0, "ready", os.getpid())
        while True:
            try:
                rid, op, a = pickle.loads(self.conn.recv_bytes())
            except (EOFError, OSError):
                os._exit(0)  # the server is gone (or closed us): nothing left to serve
            if op == "step" or op == "reset":
                self.do_job(rid, a[0], op, a[1], a[2])
            elif op == "go":
                b = self.builds.get(rid)
                if b is not None:
                    b[1].append(bool(a))
                    b[0].set()
            elif op == "open":
                self.do_open(rid, *a)
            elif op == "close":
                self.do_close(rid, a)

    def send(self, rid: int, kind: str, payload: object) -> None:
        data = pickle.dumps((rid, kind, payload, self._envs_rebuilt()),
                            protocol=pickle.HIGHEST_PROTOCOL)
        with self.send_lock:
            self.conn.send_bytes(data)

    def answer(self, rid: int, fn: Callable[[], object], env_ids_of=None) -> None:
        """Runs fn (on a session's thread) and sends its outcome."""
        try:
            self.send(rid, "ok", fn())
        except self._errors as e:
            self.send(rid, "err", (e.code, e.message, env_ids_of() if env_ids_of else None))
        except _AbandonedError:
            self.send(rid, "err", ("ABORTED", "abandoned", None))
        except Exception as e:
            log.exception("job %d failed", rid)
            self.send(rid, "err", ("INTERNAL", f"internal error: {type(e).__name__}: {e}", None))

    def do_open(self, rid: int, sid: str, task: str, opts) -> None:
        from .session import Session, Worker

        worker = Worker(f"session-{sid[:8]}")
        self.sessions[sid] = (None, worker)

        def after_env(k: int) -> None:
            ev, box = threading.Event(), []
            self.builds[rid] = (ev, box)
            self.send(rid, "progress", (opts.env_offset + k, _rss_of(os.getpid())))
            ev.wait()
            self.builds.pop(rid, None)
            if not box or not box[0]:
                raise _AbandonedError()

        def build():
            s = Session(sid, self.registry.entry(task), opts, self.pb2)
            try:
                s.build(after_env)
            except BaseException:
                self.sessions.pop(sid, None)
                worker.stop()
                raise
            self.sessions[sid] = (s, worker)
            return s.spec

        worker.submit(lambda: self.answer(rid, build))

    def do_close(self, rid: int, sid: str) -> None:
        from .budget import release_free_memory

        entry = self.sessions.pop(sid, None)
        if entry is None:
            self.send(rid, "ok", None)
            return
        s, worker = entry

        def close():
            if s is not None:
                s.close()
            release_free_memory()

        worker.submit(lambda: self.answer(rid, close))
        worker.stop()

    def do_job(self, rid: int, sid: str, op: str, env_ids: list[int], extra) -> None:
        entry = self.sessions.get(sid)
        if entry is None or entry[0] is None:
            self.send(rid, "err", ("NOT_FOUND", f"session_id: session {sid!r} is closed", None))
            return
        s, worker = entry
        worker.submit(lambda: self.answer(rid, lambda: self._run(s, op, env_ids, extra),
                                          lambda: _flags(s, env_ids)))

    def _run(self, s, op: str, env_ids: list[int], extra):
        """A Step or Reset of a shard: its serialized reply, or (packed) the pieces the server
        builds the one TimestepBatch from; with the flags of its unusable envs."""
        if s.opts.packed:
            b = self._batch()
            if op == "step":
                s.step(env_ids, extra, b)
            else:
                s.reset(env_ids, extra, b)
            return b.compact(), _flags(s, env_ids)
        pb2 = self.pb2
        if op == "step":
            resp = pb2.StepResponse()
            s.step(env_ids, extra, resp.timesteps)
        else:
            resp = pb2.ResetResponse()
            s.reset(env_ids, extra, resp.timesteps)
        return resp.SerializeToString(), _flags(s, env_ids)


# -- the server side ---------------------------------------------------------------------------


class _Call:
    """One request in flight on a worker; `result()` waits for its reply."""

    __slots__ = ("_ev", "error", "payload", "progress")

    def __init__(self, progress: Callable[[object], bool] | None = None) -> None:
        self._ev = threading.Event()
        self.payload: object = None
        self.error: tuple | None = None  # (code, message, flags)
        self.progress = progress

    def set(self, payload: object, error: tuple | None) -> None:
        self.payload, self.error = payload, error
        self._ev.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._ev.wait(timeout)


class WorkerProcess:
    """One env worker process and its connection; restarted when it dies."""

    def __init__(self, index: int, argv: list[str], on_death: Callable[[WorkerProcess, str],
                                                                        None]) -> None:
        self.index = index
        self._argv = argv
        self._on_death = on_death
        self._lock = threading.Lock()  # sending, and the pending table
        self._pending: dict[int, _Call] = {}
        self._rids = itertools.count(1)
        self.generation = 0
        self.envs = 0  # envs of open shards on it (placement), under Pool's lock
        # The "<task>|pixels|state" kinds this process has built (their one-time costs paid).
        self.warm: set[str] = set()
        self._rebuilt_dead = 0  # envs_rebuilt of its earlier (dead) processes
        self._rebuilt = 0
        self._ready = threading.Event()
        self._stopping = False
        self.proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._sock: socket.socket | None = None
        self._start()

    def _start(self) -> None:
        ours, theirs = socket.socketpair()
        try:
            self.proc = subprocess.Popen(
                [*self._argv, "--fd", str(theirs.fileno()), "--index", str(self.index)],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, close_fds=True)
        finally:
            theirs.close()
        # The connection reads and writes a duplicate of the socket's descriptor; the socket
        # itself is kept to shut it down (which wakes a blocked reader; a close does not).
        self._sock = ours
        self._conn = Connection(os.dup(ours.fileno()))
        self.generation += 1
        self._ready.clear()
        threading.Thread(target=self._reader, args=(self._conn, self.generation, self.proc),
                         name=f"env-worker-{self.index}-reader", daemon=True).start()

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def wait_ready(self, timeout: float) -> bool:
        return self._ready.wait(timeout)

    def rebuilt(self) -> int:
        return self._rebuilt_dead + self._rebuilt

    def rss(self) -> int:
        pid = self.pid
        return _rss_of(pid) if pid else 0

    def call(self, op: str, args: object, progress: Callable[[object], bool] | None = None
             ) -> tuple[_Call, int]:
        """Sends a request; returns its call (wait on it) and the worker's generation it went
        to. A dead worker's call fails at once with UNAVAILABLE."""
        c = _Call(progress)
        rid = next(self._rids)  # (atomic under the GIL)
        data = pickle.dumps((rid, op, args), protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            gen = self.generation
            conn = self._conn
            if conn is None:
                c.set(None, ("UNAVAILABLE", f"env worker {self.index} is not running", None))
                return c, gen
            self._pending[rid] = c
            try:
                conn.send_bytes(data)
            except OSError as e:
                self._pending.pop(rid, None)
                c.set(None, ("UNAVAILABLE",
                             f"env worker {self.index} (pid {self.pid}) is not reachable: {e}",
                             None))
        return c, gen

    def _send_go(self, conn: Connection, rid: int, ok: bool) -> None:
        with self._lock, contextlib.suppress(OSError):
            conn.send_bytes(pickle.dumps((rid, "go", ok), protocol=pickle.HIGHEST_PROTOCOL))

    def _reader(self, conn: Connection, gen: int, proc: subprocess.Popen) -> None:
        while True:
            try:
                rid, kind, payload, rebuilt = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError, pickle.UnpicklingError):
                break
            self._rebuilt = rebuilt
            if kind == "ready":
                self._ready.set()
                continue
            if kind == "progress":
                c = self._pending.get(rid)
                ok = False
                if c is not None and c.progress is not None:
                    try:
                        ok = bool(c.progress(payload))
                    except Exception:
                        log.exception("build progress of worker %d", self.index)
                self._send_go(conn, rid, ok)
                continue
            with self._lock:
                c = self._pending.pop(rid, None)
            if c is not None:
                c.set(payload, payload if kind == "err" else None)
        self._died(conn, gen, proc)

    def _died(self, conn: Connection, gen: int, proc: subprocess.Popen) -> None:
        with contextlib.suppress(OSError):
            conn.close()
        with self._lock:
            sock = self._sock if gen == self.generation else None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()
        try:
            rc = proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
        why = f"env worker {self.index} (pid {proc.pid}) died ({how})"
        with self._lock:
            if gen != self.generation:
                return
            pending, self._pending = self._pending, {}
            self._conn = None
            self._rebuilt_dead += self._rebuilt
            self._rebuilt = 0
            self.warm = set()  # a new process pays them again
        for c in pending.values():
            c.set(None, ("UNAVAILABLE", f"{why} while running this call; the sessions it held "
                         "are lost: open a new session", None))
        if self._stopping:
            return
        log.error("%s; starting it again", why)
        try:
            self._on_death(self, why)
        except Exception:
            log.exception("closing the sessions of env worker %d", self.index)
        with self._lock:
            if self._stopping:
                return
            try:
                self._start()
            except OSError as e:
                log.error("could not start env worker %d again: %s", self.index, e)

    def stop(self, timeout: float = 10.0) -> None:
        with self._lock:
            self._stopping = True
            self._conn = None
            sock = self._sock
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)  # the worker reads EOF and exits
        if self.proc is not None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Pool:
    """N env worker processes; the server places sessions' shards on them."""

    def __init__(self, n: int, gym_ids: str, tasks_modules: list[str], log_level: str,
                 on_death: Callable[[WorkerProcess, str], None]) -> None:
        argv = [sys.executable, "-m", "cp3er_env_server.pool", "--gym-ids", gym_ids,
                "--log-level", log_level]
        for module in tasks_modules:  # absolute paths (taskmodules.resolve)
            argv += ["--tasks-module", module]
        self.lock = threading.Lock()
        self.workers = [WorkerProcess(j, argv, on_death) for j in range(n)]
        # cost key -> the most the first env of it grew a worker process that had not run it
        # (imports, a GL context): charged once per such worker at admission (`place`).
        self.first_growth: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self.workers)

    def wait_ready(self, timeout: float = 120.0) -> bool:
        deadline = time.monotonic() + timeout
        return all(w.wait_ready(max(0.0, deadline - time.monotonic())) for w in self.workers)

    def ring(self) -> list[WorkerProcess]:
        """Every worker, from the least loaded one on: a session's shards go on the first ones
        (budget.place)."""
        with self.lock:
            start = min(range(len(self.workers)), key=lambda j: (self.workers[j].envs, j))
        n = len(self.workers)
        return [self.workers[(start + j) % n] for j in range(n)]

    def pids(self) -> list[int]:
        return [pid for w in self.workers if (pid := w.pid) is not None]

    def rss(self) -> int:
        return sum(w.rss() for w in self.workers)

    def rebuilt(self) -> int:
        return sum(w.rebuilt() for w in self.workers)

    def stop(self) -> None:
        for w in self.workers:
            w.stop()


class Shard:
    """Envs offset..offset+count-1 of a session, a `Session` on `worker` (in `generation`)."""

    __slots__ = ("count", "generation", "offset", "worker")

    def __init__(self, worker: WorkerProcess, generation: int, offset: int, count: int) -> None:
        self.worker, self.generation, self.offset, self.count = worker, generation, offset, count


class RemoteSession:
    """The server's side of a session whose envs run in worker processes (its shards).

    Mirrors which envs are started and which are broken (from the workers' replies), so that
    a Step naming an env that is not usable is refused before any shard steps."""

    def __init__(self, sid: str, num_envs: int, shards: list[Shard], pb2, pool: Pool) -> None:
        from .session import SessionError, not_usable

        self.id = sid
        self.shards = shards
        self.pb2 = pb2
        self.pool = pool
        self._SessionError = SessionError
        self._not_usable = not_usable
        self.shard_of = [j for j, sh in enumerate(shards) for _ in range(sh.count)]
        self.started = [False] * num_envs
        self.broken: list[str | None] = [None] * num_envs
        self.closed = False
        self.spec = None  # the task's TaskSpec, set by the server once built

    def uses(self, worker: WorkerProcess) -> bool:
        return any(sh.worker is worker and sh.generation == worker.generation
                   for sh in self.shards)

    def where(self) -> str:
        """The worker processes of the shards and their envs, for the log."""
        return "worker processes " + ", ".join(
            f"{sh.worker.index} (envs {sh.offset}..{sh.offset + sh.count - 1})"
            for sh in self.shards)

    def error(self, code: str, message: str) -> Exception:
        """The SessionError that a shard's failure (`code`, `message`) is raised as."""
        return self._SessionError(code, message)

    def check_started(self, env_ids: list[int]) -> None:
        started, broken = self.started, self.broken
        for i in env_ids:
            if not started[i] or broken[i] is not None:
                raise self._not_usable(i, broken[i])

    def submit(self, op: str, env_ids: list[int], extra,
               on_error: Callable[[], None] | None = None) -> RemoteResult:
        """Sends `op` ("step" with actions [len(env_ids), dim], or "reset" with seeds, a list
        that is empty or one per env) to every shard that has envs in `env_ids`."""
        shard_of = self.shard_of
        parts: list[tuple[int, list[int]]] = []  # (shard, positions in env_ids), shard order
        in_order = True
        last = -1
        by_shard: dict[int, list[int]] = {}
        for pos, i in enumerate(env_ids):
            j = shard_of[i]
            if j != last:
                if j < last or j in by_shard:
                    in_order = False
                last = j
            by_shard.setdefault(j, []).append(pos)
        for j in sorted(by_shard):
            parts.append((j, by_shard[j]))
        calls = []
        for j, positions in parts:
            sh = self.shards[j]
            local = [env_ids[p] - sh.offset for p in positions]
            if op == "step":
                if len(positions) == len(env_ids):
                    arg = extra
                else:
                    arg = extra[positions[0]:positions[-1] + 1] if in_order else extra[positions]
            else:
                arg = [extra[p] for p in positions] if extra else []
            c, _ = sh.worker.call(op, (self.id, local, arg))
            calls.append((sh, local, c))
        return RemoteResult(self, calls, in_order, env_ids, op, on_error)

    def close(self, timeout: float = 30.0, wait: bool = True) -> None:
        if self.closed:
            return
        self.closed = True
        calls = []
        for sh in self.shards:
            with self.pool.lock:
                sh.worker.envs -= sh.count
            if sh.generation == sh.worker.generation:
                calls.append(sh.worker.call("close", self.id)[0])
        if wait:
            deadline = time.monotonic() + timeout
            for c in calls:
                if not c.wait(max(0.0, deadline - time.monotonic())):
                    log.warning("session %s: a worker did not confirm the close in %.0f s",
                                self.id, timeout)
                    return


class RemoteResult:
    """The calls of one Step or Reset on a session's shards; `result()` merges their replies
    (serialized response bytes, timesteps in the order of the request's env ids)."""

    __slots__ = ("_calls", "_env_ids", "_in_order", "_on_error", "_op", "_session")

    def __init__(self, session: RemoteSession, calls: list, in_order: bool, env_ids: list[int],
                 op: str, on_error: Callable[[], None] | None) -> None:
        self._session, self._calls, self._in_order = session, calls, in_order
        self._env_ids, self._op, self._on_error = env_ids, op, on_error

    def result(self, timeout: float | None = None) -> bytes | object:
        s = self._session
        started, broken = s.started, s.broken
        parts: list = []
        error: tuple | None = None
        for sh, local, c in self._calls:
            c.wait()
            flags = None
            if c.error is not None:
                flags = c.error[2]
                if error is None:
                    error = c.error
            else:
                data, flags = c.payload
                parts.append(data)
            if flags is not None:
                off = sh.offset
                for i in local:
                    started[off + i] = True
                    broken[off + i] = None
                for i, st, br in flags:
                    started[off + i] = st
                    broken[off + i] = br
        if error is not None:
            if self._on_error is not None:
                self._on_error()
            raise s.error(error[0], error[1])
        if parts and type(parts[0]) is not bytes:  # packed: the shards' Batch objects
            from .batch import Batch

            resp = s.pb2.StepResponse() if self._op == "step" else s.pb2.ResetResponse()
            Batch.merge(parts, None if self._in_order else self._env_ids).fill(resp.batch)
            return resp
        if self._in_order:
            return b"".join(parts)
        # Rare: env_ids interleave shards. Put the timesteps back in the request's order.
        cls = s.pb2.StepResponse if self._op == "step" else s.pb2.ResetResponse
        by_id = {}
        for data in parts:
            for ts in cls.FromString(data).timesteps:
                by_id[ts.env_id] = ts
        out = cls()
        for i in self._env_ids:
            out.timesteps.add().CopyFrom(by_id[i])
        return out.SerializeToString()


def build_shards(pool: Pool, sid: str, task: str, cost_key: str, opts, placement: Placement,
                 after_env: Callable[[int], None], pb2) -> RemoteSession:
    """Opens the shards of a session on their worker processes, one after the other (so that
    `after_env`, called with each env's session-wide index, measures one env's memory at a
    time); returns the RemoteSession. On any failure the shards opened are closed and the
    error raised (`after_env`'s own, or the worker's as a SessionError)."""
    for w in placement.workers:  # what a build leaves in a worker stays there, even if it fails
        w.warm.add(cost_key)
    shards: list[Shard] = []
    try:
        offset = 0
        for w, count in zip(placement.workers, placement.sizes, strict=True):
            shard_opts = dataclasses.replace(opts, num_envs=count, env_offset=offset)
            gen, spec = _open_shard(w, sid, task, shard_opts, after_env)
            with pool.lock:
                w.envs += count
            shards.append(Shard(w, gen, offset, count))
            offset += count
    except BaseException:
        if shards:
            RemoteSession(sid, opts.num_envs, shards, pb2, pool).close()
        raise
    remote = RemoteSession(sid, opts.num_envs, shards, pb2, pool)
    remote.spec = spec
    return remote


def _open_shard(w: WorkerProcess, sid: str, task: str, shard_opts,
                after_env: Callable[[int], None]) -> tuple[int, object]:
    """Opens one shard on worker process `w`, calling `after_env` after each of its envs;
    returns (the worker's generation, the task's spec)."""
    from .session import SessionError

    failure: list[BaseException] = []

    def progress(payload) -> bool:
        try:
            after_env(payload[0])
            return True
        except BaseException as e:  # raised again below, on the handler thread
            failure.append(e)
            return False

    call, gen = w.call("open", (sid, task, shard_opts), progress)
    call.wait()
    if call.error is not None:
        if failure:
            raise failure[0]
        raise SessionError(call.error[0], call.error[1])
    return gen, call.payload


if __name__ == "__main__":
    sys.exit(worker_main())
