#!/usr/bin/env python3
"""Measurements behind the env server's admission of tasks whose cost is not known yet.

    # the lower bound (one bare env's MuJoCo model + data) vs the RSS growth per env after the
    # first, 7 envs built in this process, pixels (84 px) and state
    .venv/bin/python scripts/budget_bench.py floors metaworld/hammer-v3 dmc/cheetah_run
    # the cold OpenSession(metaworld/hammer-v3, num_envs=256, 84 px) refusal on fresh servers
    # (fresh cache each) with --memory-budget 2G, and each server's start-up time
    .venv/bin/python scripts/budget_bench.py cold --reps 3

The code measured is whatever `cp3er_env_server` PYTHONPATH imports: to time an older tree,
extract it (`git archive REV env-server/src | tar -x -C DIR`, with the generated proto code
copied in) and put DIR/env-server/src first on PYTHONPATH.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MiB = 1 << 20


def floors(tasks: list[str], n: int) -> None:
    from cp3er_env_server.render import configure_backend

    configure_backend("auto")
    from cp3er_env_server.budget import release_free_memory, rss_bytes
    from cp3er_env_server.render import ThreadGLContext
    from cp3er_env_server.tasks import Registry

    reg = Registry()

    def one(task: str, pixels: bool) -> None:
        release_free_memory()
        t0 = time.perf_counter()
        reg._floors.pop(task, None)
        floor = reg.env_floor(task)
        dt = time.perf_counter() - t0
        release_free_memory()
        entry = reg.entry(task)
        envs, gl, rss = [], None, [rss_bytes()]
        for _ in range(n):
            e = entry.factory(84 if pixels else None, "")
            if pixels:
                if e.uses_gl_context and gl is None:
                    gl = ThreadGLContext(84, 84)
                e.setup_render(gl, 84, e.spec.default_camera)
            envs.append(e)
            rss.append(rss_bytes())
        growth = [(rss[i + 1] - rss[i]) / MiB for i in range(1, n)]
        print(f"{task:26s} {'pixels' if pixels else 'state ':6s} lower bound "
              f"{floor / MiB:6.1f} MiB ({dt:.2f} s); growth per env after the first: "
              f"{' '.join(f'{g:.1f}' for g in growth)} (min {min(growth):.1f}, mean "
              f"{sum(growth) / len(growth):.1f})", flush=True)
        for e in envs:
            e.close()
        if gl is not None:
            gl.free()

    for task in tasks:
        for pixels in (True, False):
            t = threading.Thread(target=one, args=(task, pixels))  # GL on one thread, as served
            t.start()
            t.join()


def cold(reps: int) -> None:
    sys.path.insert(0, str(ROOT / "env-server" / "tests"))
    import cp3er_env_server
    from envserver_testlib import ServerProcess, code_of, open_session, pb2

    print(f"cp3er_env_server from {Path(cp3er_env_server.__file__).parent}")
    for i in range(reps):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.monotonic()
            srv = ServerProcess("--memory-budget", str(2 << 30), env={"XDG_CACHE_HOME": d})
            start = time.monotonic() - t0
            try:
                t0 = time.monotonic()
                code, msg = code_of(lambda: open_session(
                    srv.stub(), "metaworld/hammer-v3", num_envs=256, image_size=84,
                    observations=pb2.OBSERVATION_KIND_PIXELS))
                dt = time.monotonic() - t0
            finally:
                srv.stop()
        print(f"rep {i}: start-up to the port file {start:.2f} s; cold 256-env refusal "
              f"{dt:.2f} s ({code.name})", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("floors", help="lower bound vs measured growth per env")
    f.add_argument("tasks", nargs="+")
    f.add_argument("--envs", type=int, default=7)
    c = sub.add_parser("cold", help="time the cold 256-env Meta-World refusal")
    c.add_argument("--reps", type=int, default=3)
    args = p.parse_args()
    if args.cmd == "floors":
        floors(args.tasks, max(3, args.envs))
    else:
        cold(args.reps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
