#!/usr/bin/env python3
"""The CP3ER update against PyTorch at the same shapes (issue 16), in one command.

Runs the Rust agent's update (`target/release/examples/bench --serve`) and the PyTorch reference's
(`agent/core/tests/reference/reference.py bench`: torch.optim.Adam with its defaults, DrQ-v2's
augmentation and soft updates) side by side, interleaved: for each case, both build their
networks and batch, take one untimed warm-up update, then R rounds of N updates each, the order
of the two alternating from round to round. Cases: actor input raw/trunk x consistency target
online/ema x batch 256/32, at 9x84x84, action dim 6, hidden 1024, feature 50.

    python scripts/bench_update.py [--device cpu|cuda] [--rounds 3] [--updates 2] [--threads 1]
                                   [--cpus 1] [--cases raw-online-256,...] [--write]

Prints, per case, the median time per update of each with min and max, the ratio of medians
(ours / PyTorch), host syncs per update, and the median time of each phase. --write replaces the
`update-vs-pytorch` section of docs/benchmarks.md with the same tables. Build first:
`cargo build --release --example bench`.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from jsonl_proc import JsonLinesProcess, write_doc_section

ROOT = Path(__file__).resolve().parent.parent
REF_DIR = ROOT / "agent" / "core" / "tests" / "reference"
DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN update-vs-pytorch -->", "<!-- END update-vs-pytorch -->"
PHASES = ["upload", "augment", "encoder", "critic_target", "critic_forward", "critic_backward", "critic_step",
          "actor_forward", "actor_backward", "actor_step", "target_update", "readback"]
ALL_CASES = [f"{i}-{t}-{b}" for b in (256, 32) for i in ("raw", "trunk") for t in ("online", "ema")]
GOAL = 0.9


class Server(JsonLinesProcess):
    """One side of the benchmark: a process speaking the JSON-lines protocol."""

    def __init__(self, name: str, argv: list[str], cwd: Path, env: dict[str, str], timeout: float):
        super().__init__(name, argv, cwd, env, timeout, {"cmd": "quit"})


def machine(device: str, threads: int, cpus: str | None) -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    text = f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"
    if device.startswith("cuda") and shutil.which("nvidia-smi"):
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                             capture_output=True, text=True).stdout.strip().splitlines()
        text = f"{gpu[0] if gpu else 'CUDA GPU'}; host {text}"
    pin = f", both pinned to CPU {cpus} with taskset" if cpus else ""
    return f"{text}; {threads} torch thread(s) on each side{pin}"


def fmt(xs: list[float]) -> str:
    return f"{1e3 * statistics.median(xs):,.0f} ms [{1e3 * min(xs):,.0f}, {1e3 * max(xs):,.0f}]"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--updates", type=int, default=2, help="timed updates per side per round")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each side (0: torch's default)")
    ap.add_argument("--cpus", default=None, help="taskset CPU list for both sides (default: none)")
    ap.add_argument("--cases", default=",".join(ALL_CASES))
    ap.add_argument("--channels-last", action="store_true", default=None,
                    help="channels-last convs for ours (the agent's default on the CPU)")
    ap.add_argument("--no-channels-last", dest="channels_last", action="store_false",
                    help="NCHW convs for ours")
    ap.add_argument("--pytorch-channels-last", action="store_true",
                    help="channels-last input and conv weights for PyTorch (default NCHW, as users run it)")
    ap.add_argument("--bench-bin", default=str(ROOT / "target" / "release" / "examples" / "bench"))
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--timeout", type=float, default=600, help="seconds to wait for any one reply")
    ap.add_argument("--write", action="store_true", help=f"rewrite the {BEGIN} section of {DOC}")
    ap.add_argument("--json", default=None, help="also write every measurement to this file")
    a = ap.parse_args()
    cases = [c for c in a.cases.split(",") if c]
    for c in cases:
        if c not in ALL_CASES:
            ap.error(f"case {c!r}: one of {', '.join(ALL_CASES)}")
    if not Path(a.bench_bin).exists():
        ap.error(f"{a.bench_bin} missing: cargo build --release --example bench")

    env = dict(os.environ)
    if a.threads > 0:
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = str(a.threads)
    pin = ["taskset", "-c", a.cpus] if a.cpus else []
    threads = ["--threads", str(a.threads)] if a.threads > 0 else []
    t_start = time.time()
    load0 = os.getloadavg()[0]
    ours = Server("ours", pin + [a.bench_bin, "--serve", "--device", a.device] + threads, ROOT, env, a.timeout)
    # The same C heap thresholds on both sides: ours sets them itself (agent/core/src/heap.rs);
    # without them glibc hands each update's freed tensors back to the kernel.
    tunables = subprocess.run([a.bench_bin, "--heap-tunables"], capture_output=True, text=True,
                              check=True, timeout=60).stdout.strip()
    torch_env = {**env, "GLIBC_TUNABLES": tunables}
    torch_ = Server("pytorch", pin + [a.python, "reference.py", "bench", "--device", a.device] + threads,
                    REF_DIR, torch_env, a.timeout)
    results = []
    try:
        for case in cases:
            actor_input, target, batch = case.split("-")
            spec = {"cmd": "case", "actor_input": actor_input, "target": target, "batch": int(batch)}
            r = {"case": case, "times": {"ours": [], "pytorch": []}, "phases": {"ours": [], "pytorch": []},
                 "syncs": {}}
            for side in (ours, torch_):
                cl = a.channels_last if side is ours else a.pytorch_channels_last
                side.ask(dict(spec) if cl is None else dict(spec, channels_last=cl))
                side.ask({"cmd": "run", "updates": 1})  # warm-up, not counted
            for rnd in range(a.rounds):
                for side in ((ours, torch_) if rnd % 2 == 0 else (torch_, ours)):
                    rep = side.ask({"cmd": "run", "updates": a.updates})
                    r["times"][side.name] += rep["times"]
                    # Ours times the next observations' encoder pass apart (`encoder_next`);
                    # PyTorch's `encoder` phase holds both passes.
                    r["phases"][side.name] += [
                        {k: v + (p.get("encoder_next", 0.0) if k == "encoder" else 0.0)
                         for k, v in p.items() if k != "encoder_next"}
                        for p in rep["phases"]]
                    r["syncs"][side.name] = rep["host_syncs_per_update"]
            med = {k: statistics.median(v) for k, v in r["times"].items()}
            r["ratio"] = med["ours"] / med["pytorch"]
            print(f"{case}: ours {fmt(r['times']['ours'])}, pytorch {fmt(r['times']['pytorch'])}, "
                  f"ours/pytorch {r['ratio']:.2f}, host syncs per update: ours {r['syncs']['ours']}, "
                  f"pytorch {r['syncs']['pytorch']}", flush=True)
            results.append(r)
    finally:
        ours.close()
        torch_.close()
    wall = time.time() - t_start
    load1 = os.getloadavg()[0]

    shown, skip = [], False
    for x in sys.argv[1:]:  # the command as run, less the output options
        if skip or x == "--write" or x.startswith("--json="):
            skip = False
        elif x == "--json":
            skip = True
        else:
            shown.append(x)
    cmd = "python scripts/bench_update.py " + " ".join(shown)
    lines = [
        "## Update step: ours against PyTorch at the same shapes",
        "",
        f"Command: `{cmd.strip()}` ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
        f"{wall / 60:.1f} min for the whole run).",
        f"Machine: {machine(a.device, a.threads, a.cpus)}; device {a.device}. 1-min load average "
        f"{load0:.2f} at the start, {load1:.2f} at the end (the cores are shared with other work).",
        "",
        "Ours: `cp3er-agent`'s `Agent::update` (fused Adam, one metrics read-back, "
        f"{'the agent default conv layout (channels-last on the CPU)' if a.channels_last is None else ('channels-last' if a.channels_last else 'NCHW') + ' convs'}). "
        f"PyTorch ({'channels-last' if a.pytorch_channels_last else 'NCHW'} convs): "
        "`agent/core/tests/reference/reference.py bench`, the same update written from the spec, "
        "run as users run it (torch.optim.Adam defaults, zero_grad/backward/step, DrQ-v2's "
        "grid_sample shift and soft_update_params, `.item()` per metric). Both in float32 on the "
        "same batch shapes: 9x84x84 pixels, action dim 6, hidden 1024, feature 50, and the same C "
        "heap thresholds (ours sets them, `agent/core/src/heap.rs`; PyTorch gets them as "
        "`GLIBC_TUNABLES`). "
        f"Per case: one warm-up update each, then {a.rounds} rounds of {a.updates} updates each, "
        "the two interleaved (order alternating per round). Times are medians [min, max] over the "
        f"{a.rounds * a.updates} timed updates per side. Goal: ours / PyTorch <= {GOAL}.",
        "",
        "| actor input | consistency target | batch | ours | PyTorch | ours / PyTorch | host syncs per update (ours, PyTorch) |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for r in results:
        i, t, b = r["case"].split("-")
        sy = r["syncs"]
        syncs = f"{sy['ours']:g}, {'n/a (CPU)' if sy['pytorch'] is None else format(sy['pytorch'], 'g')}"
        lines.append(f"| {i} | {t} | {b} | {fmt(r['times']['ours'])} | {fmt(r['times']['pytorch'])} | "
                     f"**{r['ratio']:.2f}** | {syncs} |")
    missed = [r["case"] for r in results if r["ratio"] > GOAL]
    lines += ["", f"Goal ours / PyTorch <= {GOAL}: " + (f"missed for {', '.join(missed)}." if missed else
                                                        "met in every case."), ""]
    lines += ["Time by phase (median ms of the timed updates; ours / PyTorch):", ""]
    lines.append("| case | " + " | ".join(PHASES) + " |")
    lines.append("|---|" + "---:|" * len(PHASES))
    for r in results:
        cells = []
        for ph in PHASES:
            o = statistics.median(p.get(ph, 0.0) for p in r["phases"]["ours"]) * 1e3
            t = statistics.median(p.get(ph, 0.0) for p in r["phases"]["pytorch"]) * 1e3
            cells.append(f"{o:,.0f} / {t:,.0f}")
        lines.append(f"| {r['case']} | " + " | ".join(cells) + " |")
    lines += ["", "Phases: upload = the batch to the device (PyTorch's includes uint8 to float; ours "
              "shifts the uint8 pixels and converts them in the encoder phase); critic_target = "
              "the next action and the target critic's samples; *_step = the optimizer steps "
              "(ours with the non-finite check); readback = the metrics to the host.", ""]
    text = "\n".join(lines)
    print()
    print(text)
    if a.json:
        Path(a.json).write_text(json.dumps({"results": results, "machine": machine(a.device, a.threads, a.cpus)}))
    if a.write:
        write_doc_section(DOC, BEGIN, END, text, "<!-- END agent -->")
        print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
