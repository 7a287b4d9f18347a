"""The agent's fleet on its env servers (issue 13 item 4): frames/s of `cp3er train` from states
(tiny preset, 8 envs per server, no evaluation; also with no updates, where the envs and the RPC
bound the loop) and the shares of its loop's wall time spent
updating and waiting on env replies, with `--step-rpc unary` and `--step-rpc stream`, on one
server and on two servers of which one is behind a link that delays every byte from the server by
--delay-ms. Both servers of the second topology sit behind this script's TCP proxy (the fast one
with no delay), which counts the bytes each server sends, so their ratio tells whether the slow
server paced the fast one (1 in lockstep). A `--before BINARY` (e.g. a build of the lockstep loop,
unary Step only) is run on the same servers for comparison.

    .venv/bin/python scripts/bench_fleet.py [--frames 8000] [--delay-ms 50] [--rounds 3] [--before PATH] [--write]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from jsonl_proc import write_doc_section

from cp3er_env_server.launch import LocalServer

ROOT = Path(__file__).resolve().parents[1]
BINARY = ROOT / "target" / "release" / "cp3er"
SERVER = ROOT / ".venv" / "bin" / "cp3er-env-server"
DOC = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- BEGIN fleet-pipelining -->", "<!-- END fleet-pipelining -->"


class DelayProxy:
    """A TCP proxy on a loopback port: bytes from the server are held `delay` seconds (a link
    with that latency, pipelined), bytes to it pass at once; `from_server` counts the former."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, upstream: str, delay: float
    ) -> None:
        self.upstream, self.delay, self.from_server = upstream, delay, 0
        host, port = upstream.rsplit(":", 1)
        self.host, self.port = host, int(port)
        server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._serve, "127.0.0.1", 0), loop
        ).result(30)
        self.addr = f"127.0.0.1:{server.sockets[0].getsockname()[1]}"

    async def _serve(self, cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        try:
            sr, sw = await asyncio.open_connection(self.host, self.port)
        except OSError:
            cw.close()
            return
        queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def up() -> None:
            while data := await cr.read(1 << 16):
                sw.write(data)
                await sw.drain()
            sw.close()

        async def down_read() -> None:
            while data := await sr.read(1 << 16):
                self.from_server += len(data)
                await queue.put((time.monotonic() + self.delay, data))
            await queue.put((0.0, b""))

        async def down_write() -> None:
            while True:
                due, data = await queue.get()
                if not data:
                    cw.close()
                    return
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                cw.write(data)
                await cw.drain()

        try:
            await asyncio.gather(up(), down_read(), down_write())
        except (OSError, asyncio.IncompleteReadError):
            pass
        finally:
            cw.close()
            sw.close()


def start_server(tmp: Path, name: str) -> tuple[subprocess.Popen[bytes], str]:
    try:
        server = LocalServer(command=[str(SERVER)], log_path=tmp / f"{name}.log")
    except (RuntimeError, TimeoutError) as e:
        raise SystemExit(f"env server {name} did not start: {e}") from e
    return server.proc, server.address


def train(
    binary: Path,
    rpc: str | None,
    servers: list[str],
    a: argparse.Namespace,
    out: Path,
    extra: list[str],
) -> dict[str, float]:
    cmd = [
        str(binary),
        "train",
        "--obs",
        "state",
        "--preset",
        "tiny",
        "--envs-per-server",
        str(a.envs),
        "--frames",
        str(a.frames),
        "--device",
        "cpu",
        "--out",
        str(out),
        "--servers",
        ",".join(servers),
        "--set",
        "eval_episodes=0",
        "--set",
        f"checkpoint_every_frames={a.frames}",
        *extra,
    ]
    if rpc:
        cmd += ["--step-rpc", rpc]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    rows = [
        json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x
    ]
    rows = [r for r in rows if r.get("kind") == "train"]
    loop = max(r["wall_time"] for r in rows)
    frame = max(r["frame"] for r in rows)
    return {
        "fps": frame / loop,
        "frames": frame,
        "loop_s": loop,
        "update_share": sum(r.get("update_s", 0.0) for r in rows) / loop,
        "wait_share": sum(r.get("env_wait_s", 0.0) for r in rows) / loop,
    }


def spread(xs: list[float], digits: int) -> str:
    """Median, with min and max when there are several rounds."""
    m = f"{statistics.median(xs):.{digits}f}"
    return m if len(xs) == 1 else f"{m} ({min(xs):.{digits}f}-{max(xs):.{digits}f})"


def machine() -> str:
    cpu = "unknown CPU"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, no GPU"


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=8000)
    ap.add_argument("--envs", type=int, default=8, help="envs per server")
    ap.add_argument(
        "--delay-ms", type=float, default=50.0, help="the slow server's added latency"
    )
    ap.add_argument(
        "--rounds", type=int, default=1, help="runs of each row (median, min-max)"
    )
    ap.add_argument(
        "--before",
        type=Path,
        help="a cp3er binary to compare with (run without --step-rpc)",
    )
    ap.add_argument(
        "--write", action="store_true", help=f"rewrite the {BEGIN} section of {DOC}"
    )
    a = ap.parse_args()
    runs: list[tuple[str, Path, str | None]] = []
    if a.before:
        runs.append(("before (`--before`)", a.before, None))
    runs += [
        ("`--step-rpc unary`", BINARY, "unary"),
        ("`--step-rpc stream`", BINARY, "stream"),
    ]
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    load0 = os.getloadavg()[0]
    lines = [
        "| topology | updates | agent | frames/s | update share | env-wait share | bytes fast / slow |",
        "|---|---|---|---:|---:|---:|---:|",
    ]
    no_updates = ["--set", "update_every_steps=1000000"]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        procs = [start_server(tmp, n) for n in ("a", "b")]
        try:
            fast = DelayProxy(loop, procs[0][1], 0.0)
            slow = DelayProxy(loop, procs[1][1], a.delay_ms / 1000)
            two = f"2 servers, one +{a.delay_ms:g} ms"
            topologies = [
                ("1 server", "tiny", [procs[0][1]], None, []),
                ("1 server", "none", [procs[0][1]], None, no_updates),
                (two, "tiny", [fast.addr, slow.addr], (fast, slow), []),
                (two, "none", [fast.addr, slow.addr], (fast, slow), no_updates),
            ]
            n = 0
            for topo, upd, servers, proxies, extra in topologies:
                for name, binary, rpc in runs:
                    got: list[dict[str, float]] = []
                    for _ in range(a.rounds):
                        sent = (
                            (proxies[0].from_server, proxies[1].from_server)
                            if proxies
                            else (0, 0)
                        )
                        r = train(binary, rpc, servers, a, tmp / f"run{n}", extra)
                        n += 1
                        if proxies:
                            f, s = (
                                proxies[0].from_server - sent[0],
                                proxies[1].from_server - sent[1],
                            )
                            r["ratio"] = f / max(s, 1)
                        got.append(r)
                    ratio = spread([r["ratio"] for r in got], 2) if proxies else "-"
                    line = (
                        f"| {topo} | {upd} | {name} | {spread([r['fps'] for r in got], 0)} | "
                        f"{spread([r['update_share'] for r in got], 2)} | "
                        f"{spread([r['wait_share'] for r in got], 2)} | {ratio} |"
                    )
                    print(line, flush=True)
                    lines.append(line)
        finally:
            for proc, _ in procs:
                proc.terminate()
                proc.wait(30)
    load1 = os.getloadavg()[0]
    cmd = " ".join([".venv/bin/python", "scripts/bench_fleet.py", *sys.argv[1:]])
    text = (
        f"## Fleet pipelining (issue 13 item 4)\n\n"
        f"Command: `{cmd}`: `cp3er train --obs state --preset tiny --envs-per-server {a.envs} "
        f'--frames {a.frames} --set eval_episodes=0` (dmc/cheetah_run; updates "none": '
        f"`--set update_every_steps=1000000`, the loop only acts, steps and stores), {a.rounds} "
        f"run(s) of each row (median, min-max). Machine: {machine()}; load average (1 min) "
        f"{load0:.1f} at start, {load1:.1f} at end (shared). Measured "
        f"{datetime.now(timezone.utc):%Y-%m-%d}.\n\n" + "\n".join(lines) + "\n\n"
        "Shares are of the loop's wall time (`update_s` and `env_wait_s` summed over the train rows). "
        "The byte ratio counts what each server sent through the script's proxy (sessions' opening "
        "included): 1 means the slow server set the pace of both. With updates, the loop is bound by "
        "the learner on a CPU (the env-wait share is near 0 and frames/s follows the machine's load, "
        "so compare the shares and the ratio there); without updates it is bound by the envs and the "
        "RPC. The before binary waits for every server's reply before acting again, on unary `Step`.\n"
    )
    print(text)
    if a.write:
        write_doc_section(DOC, BEGIN, END, text, "<!-- END training -->")
        print(f"wrote {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
