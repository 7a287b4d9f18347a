#!/usr/bin/env python3
"""Frames per second of whole training runs, ours against the authors' release, from the runs'
own logs: ours' `metrics.jsonl` (the `wall_time` of the last train row at or before `--frames`)
and the release's `train.csv` (its `total_time` there). Both clocks start before the first
frame and include evaluations and the seed and exploration frames. Given as many `--ours` as
`--release` runs, the i-th of each ran side by side, and each pair's ratio is printed too.

    python scripts/whole_run_fps.py --ours runs/v2check/.../cp3er-fp32-s1 \\
        --release runs/release64/cartpole_balance/cp3er-s1 [--frames 20000] [--write]

`--write` replaces the `whole-run` section of docs/benchmarks.md with the table, the machine
and the command.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "scripts")]
from jsonl_proc import write_doc_section  # noqa: E402

DOC = ROOT / "docs" / "benchmarks.md"


def ours_at(run: Path, frames: int) -> tuple[int, float]:
    """(frame, seconds) of the last train row at or before `frames` in one of our runs."""
    best = None
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("kind") == "train" and r.get("frame", 0) <= frames and "wall_time" in r:
            best = (int(r["frame"]), float(r["wall_time"]))
    if best is None:
        raise SystemExit(f"{run}: no train row at or before frame {frames}")
    return best


def release_at(run: Path, frames: int) -> tuple[int, float]:
    """(frame, seconds) of the last train.csv row at or before `frames` in a release run."""
    best = None
    with open(run / "train.csv") as f:
        for r in csv.DictReader(f):
            if int(float(r["frame"])) <= frames:
                best = (int(float(r["frame"])), float(r["total_time"]))
    if best is None:
        raise SystemExit(f"{run}: no train.csv row at or before frame {frames}")
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ours", type=Path, nargs="+", required=True)
    ap.add_argument("--release", type=Path, nargs="+", required=True)
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--note", default="", help="how the runs shared the machine (for the doc)")
    ap.add_argument("--write", action="store_true")
    a = ap.parse_args()
    rows = []
    for kind, runs, at in (("ours", a.ours, ours_at), ("release", a.release, release_at)):
        for run in runs:
            frame, sec = at(run, a.frames)
            rows.append((kind, run, frame, sec, frame / sec))
    fps = {k: statistics.median(r[4] for r in rows if r[0] == k) for k in ("ours", "release")}
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown CPU")
    args = shlex.join(x for x in sys.argv[1:] if x != "--write")
    lines = [
        "## Whole runs: ours against the authors' release (`scripts/whole_run_fps.py`)\n",
        f"Command: `python scripts/whole_run_fps.py {args} --write` "
        f"({time.strftime('%Y-%m-%d', time.gmtime())}).",
        f"Machine: {cpu}, {os.cpu_count()} CPUs, Linux {platform.release()}. {a.note}\n",
        "Frames per second from each run's own clock, up to the last logged frame at or before "
        f"{a.frames} (evaluations, seed and exploration frames included).\n",
        "| code | run | frames | seconds | frames/s |",
        "|---|---|---:|---:|---:|",
    ]
    for kind, run, frame, sec, f in rows:
        lines.append(f"| {kind} | `{run}` | {frame} | {sec:.0f} | {f:.1f} |")
    ours = [r for r in rows if r[0] == "ours"]
    rel = [r for r in rows if r[0] == "release"]
    if len(ours) == len(rel) and len(ours) > 1:
        lines.append("\nPairs (the i-th `--ours` run beside the i-th `--release` run):\n")
        for o, r in zip(ours, rel):
            lines.append(f"- `{o[1].name}` / `{r[1].parent.name}/{r[1].name}`: **{o[4] / r[4]:.2f}x**")
    lines.append(f"\nOurs / the release, frames per second (medians): **{fps['ours'] / fps['release']:.2f}x**.\n")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.write:
        write_doc_section(DOC, "<!-- BEGIN whole-run -->", "<!-- END whole-run -->", text,
                          "<!-- END fleet-pipelining -->")
        print(f"wrote {DOC}")


if __name__ == "__main__":
    sys.exit(main())
