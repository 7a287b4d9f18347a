"""Training throughput of `cp3er train` on dmc/cheetah_run with the paper's config (dmc-medium,
84x84 pixels, batch 256): frames per second with 1 and 2 local env servers, and the share of wall
time spent waiting for envs versus updating. Rewrites its section of docs/benchmarks.md.

    .venv/bin/python scripts/bench_train.py [--frames 700] [--seed-frames 600]

Updates start after --seed-frames (the paper: 4000) so a short run measures both phases.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cp3er_env_server.launch import LocalServer

ROOT = Path(__file__).resolve().parents[1]
BINARY = ROOT / "target" / "release" / "cp3er"
SERVER = ROOT / ".venv" / "bin" / "cp3er-env-server"
DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN training -->", "<!-- END training -->"


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = ""
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}" + (f", GPU {gpu}" if gpu else ", no GPU")


def start_server(tmp: Path, i: int) -> tuple[subprocess.Popen[bytes], str]:
    try:
        server = LocalServer(command=[str(SERVER)], log_path=tmp / f"server{i}.log")
    except (RuntimeError, TimeoutError) as e:
        raise SystemExit(f"env server {i} did not start: {e}") from e
    return server.proc, server.address


def one(n_servers: int, frames: int, seed_frames: int, device: str, tmp: Path) -> dict[str, float]:
    procs = [start_server(tmp, i) for i in range(n_servers)]
    out = tmp / f"run{n_servers}"
    cmd = [str(BINARY), "train", "--task", "dmc/cheetah_run", "--preset", "dmc-medium", "--frames", str(frames),
           "--device", device, "--out", str(out), "--servers", ",".join(a for _, a in procs),
           "--set", f"seed_frames={seed_frames}", "--set", f"exploration_frames={seed_frames}",
           "--set", "eval_episodes=0", "--set", "replay_capacity=100000"]
    t0 = time.time()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.time() - t0
    for proc, _ in procs:
        proc.terminate()
        proc.wait(30)
    if p.returncode != 0:
        raise SystemExit(f"cp3er train failed:\n{p.stderr[-3000:]}")
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x]
    train = [r for r in rows if r["kind"] == "train"]
    wait = sum(r.get("env_wait_s", 0.0) for r in train)
    upd = sum(r.get("update_s", 0.0) for r in train)
    updates = sum(r.get("updates_in_row", 0) for r in train)
    loop = max(r["wall_time"] for r in train)
    return {"servers": n_servers, "frames": frames, "fps": frames / loop, "loop_s": loop, "process_s": wall,
            "env_wait_share": wait / loop, "update_share": upd / loop, "updates": updates,
            "s_per_update": upd / max(updates, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=700, help="training budget of each run, in frames")
    ap.add_argument("--seed-frames", type=int, default=600,
                    help="frames before the first update (at least 2 x batch 256 at action repeat 2)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--no-write", action="store_true", help="print only; leave docs/benchmarks.md alone")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        results = [one(n, a.frames, a.seed_frames, a.device, Path(d)) for n in (1, 2)]
    lines = ["| env servers | frames | frames/s | env wait share | update share | updates | s/update |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['servers']} | {r['frames']} | {r['fps']:.1f} | {r['env_wait_share']:.2f} | "
                     f"{r['update_share']:.2f} | {r['updates']} | {r['s_per_update']:.2f} |")
    ratio = results[1]["fps"] / results[0]["fps"]
    lines.append("")
    lines.append(f"2 servers / 1 server frames/s: **{ratio:.2f}x**")
    table = "\n".join(lines)
    print(table)
    cmd = " ".join(["python", "scripts/bench_train.py", *sys.argv[1:]])
    section = (f"{BEGIN}\n## Training throughput (`cp3er train`, dmc/cheetah_run, dmc-medium, 84x84 pixels)\n\n"
               f"Command: `{cmd}` (updates start after {a.seed_frames} frames; one update per 2 agent steps; "
               f"one env per server; no evaluation).\nMachine: {machine()}. Measured {time.strftime('%Y-%m-%d')}.\n\n"
               f"{table}\n\nThe wait share is the time the learner blocked on env replies after its updates; "
               f"the update share is the time in updates (env steps run during it).\n{END}")
    if not a.no_write:
        DOC.parent.mkdir(exist_ok=True)
        text = DOC.read_text() if DOC.exists() else "# Benchmarks\n\nEvery figure here is printed by the command beside it.\n"
        if BEGIN in text:
            text = re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _: section, text, flags=re.S)
        else:
            text = text.rstrip() + "\n\n" + section + "\n"
        DOC.write_text(text)
        print(f"wrote {DOC}")


if __name__ == "__main__":
    main()
