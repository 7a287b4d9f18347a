#!/usr/bin/env python3
"""The update's time against an earlier commit's, in one run: both commits' `update_time`
examples, alternated round by round on the same cores, at one shape (default dmc-cpu at 64x64:
16 channels, hidden 128, batch 128), for each thread count and precision.

    python scripts/bench_speedup.py --base 9261dba [--rounds 5] [--updates 9] [--threads 1 2]
        [--states DIM] [--write]

`--states DIM` times the `dmc-states` preset's update on DIM-dimensional states instead (fp32
only: bf16 reaches no layer of it that matters), into a section of its own.

The base commit's example is built in a git worktree under .cache/bench-base/<commit>, with a
target directory of its own (.cache/bench-base/target: cargo names a workspace crate's artifacts
by its path inside the workspace, so two checkouts sharing one target directory overwrite each
other's), about ten minutes the first time; `--base-binary` takes an `update_time` built before.
Each round runs every setting once, in an order that alternates between rounds; a setting's
figure is the median [min, max] over rounds of each process's median update. One thread: both
pinned to the last CPU. `--write` replaces the `update-speedup` section of docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT / "scripts")]
from jsonl_proc import write_doc_section  # noqa: E402

DOC = ROOT / "docs" / "benchmarks.md"
ROW = re.compile(r"\| cp3er \| (?P<med>[0-9.]+) \(")


def build(commit: str | None) -> Path:
    """The `update_time` example of `commit` (None: the working tree), copied out of target/."""
    env = dict(os.environ)
    target = Path(env.get("CARGO_TARGET_DIR", ROOT / "target")).resolve()
    src = ROOT
    if commit is not None:
        target = ROOT / ".cache" / "bench-base" / "target"
        src = ROOT / ".cache" / "bench-base" / commit
        if not src.exists():
            subprocess.run(["git", "worktree", "add", "--detach", str(src), commit], cwd=ROOT,
                           check=True, capture_output=True)
    env["CARGO_TARGET_DIR"] = str(target)
    subprocess.run(["cargo", "build", "--release", "-q", "-p", "cp3er-agent", "--example",
                    "update_time"], cwd=src, env=env, check=True)
    out = ROOT / ".cache" / "bench-base" / f"update_time-{commit or 'tree'}"
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(target / "release" / "examples" / "update_time", out)
    return out


def run(binary: Path, case: list[str], threads: int, precision: str, updates: int) -> float:
    """Median seconds per update of one process; `case` is `--only SHAPE` or `--states DIM`."""
    cmd = [str(binary), *case, "--rounds", str(updates)]
    if precision != "fp32":
        cmd += ["--precision", precision]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    if threads == 1:
        cmd = ["taskset", "-c", str((os.cpu_count() or 1) - 1)] + cmd
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    m = ROW.search(out)
    if m is None:
        raise SystemExit(f"no cp3er row in the output of {' '.join(cmd)}:\n{out}")
    return float(m["med"])


def machine() -> str:
    cpu = "unknown CPU"
    flags = ""
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name") and cpu == "unknown CPU":
            cpu = line.split(":", 1)[1].strip()
        if line.startswith("flags") and not flags:
            flags = line
    have = [f for f in ("avx512_bf16", "amx_bf16") if f in flags.split()]
    bf16 = f"with {' and '.join(have)}" if have else "without avx512_bf16 or amx_bf16"
    return f"{cpu}, {os.cpu_count()} CPUs, Linux {platform.release()}, {bf16}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="the commit to compare with (e.g. 9261dba)")
    ap.add_argument("--base-binary", type=Path,
                    help="an update_time example built at --base (skips building it)")
    ap.add_argument("--shape", default="64,16,128,128", help="SIDE,CHANNELS,HIDDEN,BATCH")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=9, help="timed updates per process")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--states", type=int, metavar="DIM",
                    help="time dmc-states on DIM-dimensional states instead of --shape")
    ap.add_argument("--write", action="store_true", help="rewrite docs/benchmarks.md's section")
    a = ap.parse_args()
    base_commit = subprocess.run(["git", "rev-parse", "--short", a.base], cwd=ROOT, check=True,
                                 capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                           capture_output=True, text=True).stdout.strip()
    tree = f"{head}{' + uncommitted changes' if dirty else ''}"
    print(f"building {base_commit} and the working tree ({tree}) ...", flush=True)
    base = a.base_binary or build(base_commit)
    new = build(None)
    settings = [("base", t, "fp32") for t in a.threads]
    precisions = ("fp32",) if a.states else ("fp32", "bf16")
    settings += [("new", t, p) for t in a.threads for p in precisions]
    case = ["--states", str(a.states)] if a.states else ["--only", a.shape]
    times: dict[tuple[str, int, str], list[float]] = {s: [] for s in settings}
    started, load0 = time.time(), os.getloadavg()[0]
    for r in range(a.rounds):
        order = settings if r % 2 == 0 else list(reversed(settings))
        for s in order:
            times[s].append(run(base if s[0] == "base" else new, case, s[1], s[2], a.updates))
        print(f"round {r + 1}/{a.rounds}: " + ", ".join(
            f"{w} {t}t {p} {times[(w, t, p)][-1] * 1e3:.1f} ms" for w, t, p in settings), flush=True)
    load1 = os.getloadavg()[0]
    ref = statistics.median(times[("base", min(a.threads), "fp32")])
    side, ch, hid, batch = a.shape.split(",")
    if a.states:
        title = "## The `dmc-states` update against an earlier commit (`scripts/bench_speedup.py`)"
        what = (f"`update_time --states {a.states}`: the `dmc-states` preset's update (hidden "
                f"256, batch 256) on {a.states}-dimensional states, action dim 6, CP3ER")
        marks = ("<!-- BEGIN update-speedup-states -->", "<!-- END update-speedup-states -->",
                 "<!-- END update-speedup -->")
    else:
        title = "## Update time against the commit before issue 39 (`scripts/bench_speedup.py`)"
        what = (f"`update_time --only {a.shape}`: {side}x{side} pixels, {ch} conv channels, "
                f"hidden {hid}, batch {batch}, action dim 6, CP3ER")
        marks = ("<!-- BEGIN update-speedup -->", "<!-- END update-speedup -->",
                 "<!-- END update-vs-pytorch -->")
    lines = [
        title + "\n",
        f"Command: `python scripts/bench_speedup.py --base {a.base}"
        f"{' --base-binary ' + str(a.base_binary) if a.base_binary else ''} --rounds {a.rounds} "
        f"--updates {a.updates} --threads {' '.join(map(str, a.threads))}"
        f"{f' --states {a.states}' if a.states else ''} --write` "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(started))}, "
        f"{(time.time() - started) / 60:.1f} min).",
        f"Machine: {machine()}; 1-min load average {load0:.2f} at the start, {load1:.2f} at the "
        "end (the cores are shared with other work). One thread: pinned to the last CPU; two: "
        "unpinned.\n",
        f"{what}. Base: {base_commit}; new: {tree}. Each figure: the "
        f"median [min, max] over {a.rounds} rounds of one process's median of {a.updates} "
        "updates; the settings alternate within each round.\n",
        f"| code | threads | precision | ms per update | / base at {min(a.threads)} thread, fp32 "
        "| / base at the same threads |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for s in settings:
        v = times[s]
        med = statistics.median(v)
        same = statistics.median(times[("base", s[1], "fp32")])
        lines.append(f"| {s[0]} | {s[1]} | {s[2]} | {med * 1e3:.1f} [{min(v) * 1e3:.1f}, "
                     f"{max(v) * 1e3:.1f}] | **{med / ref:.2f}** | {med / same:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.write:
        write_doc_section(DOC, *marks[:2], text, marks[2])
        print(f"wrote {DOC}")


if __name__ == "__main__":
    sys.exit(main())
