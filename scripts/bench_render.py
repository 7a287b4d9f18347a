#!/usr/bin/env python3
"""What a frame costs to draw, SUITE against FAST (env.proto, RenderQuality), on this machine's
renderer (llvmpipe without a GPU): milliseconds per frame of the server's own renderer
(`MjRenderer`, as a session draws), in this process, pinned to one CPU, LP_NUM_THREADS=1.

    python scripts/bench_render.py [--rounds 5] [--frames 20] [--sizes 32,64,84]
                                   [--tasks dmc/cartpole_balance,dmc/cheetah_run,metaworld/reach-v3]
                                   [--write]

For each task and image size, two envs of the task with the same seed and actions, one drawn
SUITE and one FAST, step together; every round times `--frames` frames of each (the env steps
are not timed; three untimed frames first), the rounds interleaved. Figures: median [min, max] over the rounds. The mean
absolute difference of the two envs' frames (of 255, over all their pixels) says how far FAST
frames are from SUITE's. --write replaces the ``rendering`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # before Mesa loads: one llvmpipe thread

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "env-server" / "src")]
DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN rendering -->", "<!-- END rendering -->"
from jsonl_proc import lscpu_model, write_doc_section  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=20, help="frames timed per round and quality")
    ap.add_argument("--sizes", default="32,64,84")
    ap.add_argument("--tasks", default="dmc/cartpole_balance,dmc/cheetah_run,metaworld/reach-v3")
    ap.add_argument("--write", action="store_true", help=f"rewrite the {BEGIN} section of {DOC}")
    args = ap.parse_args()
    if args.rounds < 1 or args.frames < 1:
        ap.error("--rounds and --frames must be >= 1")
    pinned = "not pinned"
    if hasattr(os, "sched_setaffinity"):
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        pinned = f"pinned to CPU {cpu}"

    from cp3er_env_server.render import ThreadGLContext, configure_backend
    from cp3er_env_server.tasks import Registry

    backend, how = configure_backend("auto")
    if backend is None:
        print(f"no render backend: {how}", file=sys.stderr)
        return 1
    registry = Registry()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    tasks = [t for t in args.tasks.split(",") if t]
    gl = ThreadGLContext(max(sizes), max(sizes))
    rows = []
    started = time.time()
    for task in tasks:
        entry = registry.entry(task)
        for size in sizes:
            envs = []
            for fast in (False, True):
                env = entry.factory(size, "")
                env.setup_render(gl, size, env.spec.default_camera, fast)
                env.reset(7)
                for _ in range(3):  # warm-up: the first frames upload the model's textures
                    env.render()
                envs.append(env)
            rng = np.random.default_rng(0)
            low, high = np.array(envs[0].spec.action_low), np.array(envs[0].spec.action_high)
            times: list[list[float]] = [[], []]
            diffs = []
            for _ in range(args.rounds):
                for q in ((0, 1), (1, 0))[len(times[0]) % 2]:  # alternate which goes first
                    elapsed = 0.0
                    for _ in range(args.frames):
                        t = time.perf_counter()
                        envs[q].render()
                        elapsed += time.perf_counter() - t
                    times[q].append(elapsed / args.frames * 1e3)
                a = rng.uniform(low, high).astype(np.float32)
                for env in envs:
                    env.step(a)
                frames = [env.render().astype(np.int16) for env in envs]
                diffs.append(float(np.abs(frames[0] - frames[1]).mean()))
            for env in envs:
                env.close()
            suite, fast = statistics.median(times[0]), statistics.median(times[1])
            rows.append((task, size, times[0], times[1], suite / fast, statistics.mean(diffs)))
            print(f"{task} {size}x{size}: suite {suite:.1f} ms, fast {fast:.1f} ms per frame "
                  f"({suite / fast:.1f}x), mean |suite - fast| {rows[-1][5]:.2f} of 255", flush=True)

    gl.free()

    def fmt(xs: list[float]) -> str:
        return f"{statistics.median(xs):.1f} [{min(xs):.1f}, {max(xs):.1f}]"

    load = os.getloadavg()
    lines = [
        "## Rendering: SUITE against FAST frames (`render_quality`)",
        "",
        f"Command: `python scripts/bench_render.py --rounds {args.rounds} --frames {args.frames}"
        f"{'' if args.sizes == '32,64,84' else ' --sizes ' + args.sizes}"
        f"{'' if args.tasks == ap.get_default('tasks') else ' --tasks ' + args.tasks} --write` "
        f"({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, {time.time() - started:.0f} s).",
        f"Machine: {lscpu_model()}, {os.cpu_count()} CPUs, {how}, LP_NUM_THREADS="
        f"{os.environ['LP_NUM_THREADS']}, this process {pinned}; load average "
        f"{load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f} at the end.",
        "",
        "Milliseconds per frame of the server's renderer (`MjRenderer`), median [min, max] over "
        f"{args.rounds} rounds of {args.frames} frames; SUITE draws the model's shadow maps and "
        "4x multisampling, FAST neither. The difference is the mean absolute difference of "
        "the two envs' frames (same seed and actions), of 255.",
        "",
        "| task | image | SUITE ms/frame | FAST ms/frame | SUITE / FAST | mean difference |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for task, size, s, f, ratio, diff in rows:
        lines.append(f"| {task} | {size}x{size} | {fmt(s)} | {fmt(f)} | {ratio:.1f} | {diff:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.write:
        write_doc_section(DOC, BEGIN, END, text, "<!-- END env-data-path -->")
        print(f"wrote the {BEGIN} section of {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
