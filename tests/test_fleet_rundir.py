"""The agent as a farm citizen, through the `cp3er` binary against real env servers: a run
directory has one writer (a second `cp3er train` on it, or a `--resume` of a live run, is refused
with the holder's pid); a reconnect closes the session the lost connection left on a server; the
TensorBoard event files beside metrics.jsonl hold every scalar metrics.jsonl has, also after a
resume. TensorBoard's own reader checks the files (tensorboard==2.21.0 from PyPI)."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import pytest
from cli_support import run, train_cmd
from fault_proxy import FaultProxy

from cp3er_client import EnvClient
from cp3er_client.errors import RemoteError


def metrics_scalars(out: Path) -> dict[str, list[tuple[int, float]]]:
    """Every numeric (and boolean) field of every metrics.jsonl row, as TensorBoard tags."""
    want: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for line in (out / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        for k, v in row.items():
            if isinstance(v, bool | int | float) and math.isfinite(float(v)):
                want[f"{row['kind']}/{k}"].append((int(row["frame"]), float(v)))
    return want


def tensorboard_scalars(out: Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars TensorBoard's EventAccumulator reads from the run directory."""
    try:
        from tensorboard.backend.event_processing import event_accumulator
    except ImportError:
        pytest.fail("tensorboard is not installed: pip install tensorboard==2.21.0")
    acc = event_accumulator.EventAccumulator(str(out), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def assert_same_scalars(out: Path) -> int:
    want, got = metrics_scalars(out), tensorboard_scalars(out)
    assert sorted(got) == sorted(want), (sorted(got), sorted(want))
    for tag, values in want.items():
        g = sorted(got[tag])
        assert [s for s, _ in g] == sorted(s for s, _ in values), tag
        for (_, a), (_, b) in zip(g, sorted(values), strict=True):
            # Stored as float32 (TensorBoard's simple_value).
            assert a == pytest.approx(b, rel=1e-6, abs=1e-6), (tag, a, b)
    return sum(len(v) for v in want.values())


def test_fleet_tensorboard_events_hold_every_metrics_scalar_also_after_a_resume(cp3er: Path, tmp_path: Path, start_server) -> None:
    server = start_server()
    out = tmp_path / "run"
    p = run(train_cmd(cp3er, out, "--servers", server.addr, frames=1000), timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    events = sorted(out.glob("events.out.tfevents.*"))
    assert len(events) == 1, events
    n = assert_same_scalars(out)
    kinds = {json.loads(x)["kind"] for x in (out / "metrics.jsonl").read_text().splitlines()}
    assert kinds == {"train", "eval"} and n > 20
    # A resume truncates metrics.jsonl to its checkpoint and goes on; the events follow it.
    p = run([str(cp3er), "train", "--resume", str(out), "--servers", server.addr, "--frames", "1500"], timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert len(sorted(out.glob("events.out.tfevents.*"))) == 1
    assert assert_same_scalars(out) > n


def test_fleet_a_second_writer_of_a_run_directory_is_refused_with_the_holders_pid(cp3er: Path, tmp_path: Path, start_server) -> None:
    server = start_server()
    out = tmp_path / "run"
    log = (tmp_path / "first.log").open("w")
    first = subprocess.Popen(train_cmd(cp3er, out, "--servers", server.addr, frames=10_000_000),
                             stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 180
        while not (out / "checkpoints" / "latest.safetensors").exists():
            assert first.poll() is None and time.time() < deadline, (tmp_path / "first.log").read_text()[-3000:]
            time.sleep(0.2)
        assert (out / "lock").read_text().strip() == str(first.pid)
        second = run(train_cmd(cp3er, out, "--servers", server.addr, frames=1000), timeout=60)
        assert second.returncode != 0
        assert f"pid {first.pid}" in second.stderr and "in use" in second.stderr, second.stderr[-2000:]
        resumed = run([str(cp3er), "train", "--resume", str(out), "--servers", server.addr], timeout=60)
        assert resumed.returncode != 0
        assert f"pid {first.pid}" in resumed.stderr, resumed.stderr[-2000:]
        assert first.poll() is None, "the refused writers disturbed the first run"
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(120)
        log.close()
    assert first.returncode == 0, (tmp_path / "first.log").read_text()[-3000:]
    assert (out / "lock").read_text() == ""


def test_fleet_reconnect_closes_the_session_the_lost_connection_left(cp3er: Path, tmp_path: Path, start_server) -> None:
    # One session at most: after the reply of step 50 is lost, the new session is admitted only
    # if the old one was closed first (else RESOURCE_EXHAUSTED until the 600 s idle timeout).
    server = start_server("--max-sessions", "1")
    proxy = FaultProxy(server.addr, "in_flight", at_step=50)
    try:
        out = tmp_path / "run"
        p = run(train_cmd(cp3er, out, "--servers", proxy.addr, "--envs-per-server", "2",
                          "--set", "eval_episodes=0", "--server-timeout", "60", frames=1200), timeout=300)
    finally:
        proxy.stop()
    assert p.returncode == 0, p.stderr[-3000:]
    assert proxy.injected == 1
    assert p.stderr.count("env server ready") == 2, p.stderr[-3000:]
    assert "closed the session of the lost connection" in p.stderr
    # The run is over: the server's session count is back to zero of one.
    with EnvClient(server.addr, timeout=60) as c:
        s = c.open_session("dmc/cartpole_swingup", observations="state")
        try:
            with pytest.raises(RemoteError, match="RESOURCE_EXHAUSTED"):
                c.open_session("dmc/cartpole_swingup", observations="state")
        finally:
            s.close()
