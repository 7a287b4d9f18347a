#!/usr/bin/env python3
"""What glibc's default heap costs an update on a CPU: seconds per update with the C heap's
thresholds as `cp3er` sets them (`agent/core/src/heap.rs`) against glibc's defaults, and the
kernel's share (system CPU time over user + system) of each process.

    python scripts/bench_heap.py [--rounds 5] [--updates 20] [--shapes 32,16,128,128 64,16,256,128]
                                 [--cpu 1] [--write]

Each round runs `target/release/examples/update_time --only SHAPE --rounds UPDATES --heap H`
once per heap setting (order alternating per round), pinned to one CPU, one torch thread;
each process times UPDATES updates of both algorithms after a warm-up. Figures: median [min,
max] over the rounds of each process's median update time. Shapes are SIDE,CHANNELS,HIDDEN,
BATCH: the pixel learning test's and the dmc-cpu preset's (32x32, 16 channels, hidden 128,
batch 128) and a 64x64 candidate's (16 channels, hidden 256, batch 128) by default. --write
replaces the ``heap`` section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "scripts")]
from jsonl_proc import lscpu_model, write_doc_section  # noqa: E402

DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN heap -->", "<!-- END heap -->"
BIN = ROOT / "target" / "release" / "examples" / "update_time"
HEAPS = ("kept", "default")
ROW = re.compile(r"^\| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\w+) \| ([0-9.]+) ")


def one(shape: str, updates: int, heap: str, cpu: int) -> tuple[dict[str, float], float]:
    """Median s/update per algorithm of one process, and its system share of CPU time."""
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES" and not k.startswith("MALLOC_")}
    env["OMP_NUM_THREADS"] = "1"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(
        ["taskset", "-c", str(cpu), str(BIN), "--only", shape, "--rounds", str(updates), "--heap", heap],
        capture_output=True, text=True, env=env, timeout=3600, check=True,
    ).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    user, system = after.ru_utime - before.ru_utime, after.ru_stime - before.ru_stime
    times = {m.group(5): float(m.group(6)) for m in map(ROW.match, out.splitlines()) if m}
    if not times:
        raise SystemExit(f"no timing rows from {BIN}:\n{out}")
    return times, system / max(user + system, 1e-9)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=20, help="timed updates per process")
    ap.add_argument("--shapes", nargs="+", default=["32,16,128,128", "64,16,256,128"])
    ap.add_argument("--cpu", type=int, default=max(os.sched_getaffinity(0)))
    ap.add_argument("--write", action="store_true", help=f"rewrite the {BEGIN} section of {DOC}")
    a = ap.parse_args()
    if a.rounds < 1 or a.updates < 1:
        ap.error("--rounds and --updates must be >= 1")
    if not BIN.exists():
        ap.error(f"{BIN} missing: cargo build --release --example update_time")
    started, load0 = time.time(), os.getloadavg()[0]
    # (shape, heap) -> algo -> per-round medians; (shape, heap) -> per-round system shares
    times: dict[tuple[str, str], dict[str, list[float]]] = {}
    shares: dict[tuple[str, str], list[float]] = {}
    for shape in a.shapes:
        for r in range(a.rounds):
            for heap in HEAPS if r % 2 == 0 else HEAPS[::-1]:
                t, share = one(shape, a.updates, heap, a.cpu)
                for algo, s in t.items():
                    times.setdefault((shape, heap), {}).setdefault(algo, []).append(s)
                shares.setdefault((shape, heap), []).append(share)
                print(f"{shape} heap {heap} round {r + 1}: "
                      + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in t.items())
                      + f", system share {share:.2f}", flush=True)

    def fmt(xs: list[float]) -> str:
        return f"{statistics.median(xs) * 1e3:,.1f} [{min(xs) * 1e3:,.1f}, {max(xs) * 1e3:,.1f}]"

    lines = [
        "## The C heap: glibc's thresholds against the agent's (`agent/core/src/heap.rs`)",
        "",
        f"Command: `python scripts/bench_heap.py --rounds {a.rounds} --updates {a.updates} "
        f"--shapes {' '.join(a.shapes)} --write` ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
        f"{(time.time() - started) / 60:.1f} min).",
        f"Machine: {lscpu_model()}, {os.cpu_count()} CPUs, each process pinned to CPU {a.cpu}, one "
        f"torch thread; 1-min load average {load0:.2f} at the start, {os.getloadavg()[0]:.2f} at the "
        "end (the cores are shared with other work).",
        "",
        "Milliseconds per update (`update_time --only SHAPE`: 9xSIDExSIDE pixels, action dim 6), "
        f"median [min, max] over {a.rounds} processes per setting, each the median of "
        f"{a.updates} updates after a warm-up; `kept` is what `cp3er` and the benches set "
        "(allocations under 32 MiB from the heap, up to 512 MiB of free heap kept), `default` "
        "glibc's own. System share: the process's system CPU time over its user + system time.",
        "",
        "| image | channels | hidden | batch | algo | kept | default | kept / default | system share kept, default |",
        "|---:|---:|---:|---:|---|---:|---:|---:|---|",
    ]
    for shape in a.shapes:
        side, ch, hid, b = shape.split(",")
        kept, default = times[(shape, "kept")], times[(shape, "default")]
        sk, sd = statistics.median(shares[(shape, "kept")]), statistics.median(shares[(shape, "default")])
        for algo in kept:
            ratio = statistics.median(kept[algo]) / statistics.median(default[algo])
            lines.append(f"| {side} | {ch} | {hid} | {b} | {algo} | {fmt(kept[algo])} | "
                         f"{fmt(default[algo])} | **{ratio:.2f}** | {sk:.2f}, {sd:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.write:
        write_doc_section(DOC, BEGIN, END, text, "<!-- END agent -->")
        print(f"wrote the {BEGIN} section of {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
