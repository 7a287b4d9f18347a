"""The client side of failover: a fault injected before send, in flight, and after the reply of
a step; a server gone for good; a run directory that cannot be written. Records what it observed in
.cache/artifacts/reliability/agent.json (scripts/reliability_report.py updates docs/reliability.md)."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
from cli_support import ROOT, run, train_cmd
from fault_proxy import FaultProxy

REPORT: list[tuple[str, str, str, str]] = []
# The rows a complete run records (scripts/reliability_report.py refreshes the doc only from a
# complete run).
EXPECTED = ("fault_before_send", "fault_in_flight", "fault_after_reply", "fault_eval",
            "server_gone", "tls", "non_finite", "unwritable")
ARTIFACT = ROOT / ".cache" / "artifacts" / "reliability" / "agent.json"


def frames(out: Path) -> list[int]:
    return [json.loads(x)["frame"] for x in (out / "metrics.jsonl").read_text().splitlines() if x]


def report(key: str, fault: str, count: str, outcome: str) -> None:
    REPORT.append((key, fault, count, outcome))


@pytest.fixture(scope="module", autouse=True)
def reliability_report():
    """Writes what the tests observed to an ignored artifact (never to docs/reliability.md:
    scripts/reliability_report.py copies it there when someone means to)."""
    yield
    if not REPORT:
        return
    data = {
        "title": "Agent: client failover and run safety (tests/test_failover.py)",
        "command": ".venv/bin/python -m pytest -q tests/test_failover.py",
        "when": time.strftime("%Y-%m-%d", time.gmtime()),
        "machine": f"{os.cpu_count()} CPUs",
        "expected": list(EXPECTED),
        "rows": [{"key": k, "fault": a, "count": b, "outcome": c} for k, a, b, c in REPORT],
    }
    ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
    ARTIFACT.write_text(json.dumps(data, indent=1) + "\n")


@pytest.mark.parametrize("mode", ["before_send", "in_flight", "after_reply"])
def test_fault_at_each_point_of_a_step_reconnects_and_finishes(mode: str, cp3er: Path, tmp_path: Path, start_server) -> None:
    server = start_server()
    proxy = FaultProxy(server.addr, mode, at_step=50)  # frame 200, in training
    try:
        out = tmp_path / "run"
        # one evaluation, the final one (each takes seconds; the faults hit training)
        p = run(train_cmd(cp3er, out, "--servers", proxy.addr, "--envs-per-server", "2",
                          "--set", "eval_every_frames=1000000", frames=1200))
    finally:
        proxy.stop()
    assert p.returncode == 0, p.stderr[-3000:]
    assert proxy.injected == 1
    assert p.stderr.count("INFO eval frame=") == 1, "the final evaluation, after the reconnect"
    assert "injected fault" in p.stderr and "dropped out" in p.stderr
    assert p.stderr.count("env server ready") == 2, "reconnected with a new session"
    assert frames(out)[-1] == 1200 and "done: 1200 frames" in p.stdout
    report(f"fault_{mode}", f"Step fault `{mode}` at step call 50 of training (2 envs)", "1",
                   "server marked down, partial episodes discarded, new session opened, run finished 1200/1200 frames")


def test_fault_during_evaluation_skips_it_and_training_goes_on(cp3er: Path, tmp_path: Path, start_server) -> None:
    server = start_server()
    # 2 envs: step call 125 is frame 500, the first evaluation; its 500 calls follow.
    proxy = FaultProxy(server.addr, "in_flight", at_step=200)
    try:
        out = tmp_path / "run"
        p = run(train_cmd(cp3er, out, "--servers", proxy.addr, "--envs-per-server", "2", frames=1200))
    finally:
        proxy.stop()
    assert p.returncode == 0, p.stderr[-3000:]
    assert proxy.injected == 1 and "evaluation failed and is skipped" in p.stderr
    assert p.stderr.count("env server ready") == 1, "the training session was not touched"
    assert frames(out)[-1] == 1200
    report("fault_eval", "Step fault `in_flight` during an evaluation", "1",
                   "that evaluation skipped with a warning; training session untouched; run finished")


def test_server_gone_for_good_gives_up_with_a_checkpoint(cp3er: Path, tmp_path: Path, start_server) -> None:
    server = start_server()
    proxy = FaultProxy(server.addr, "dead", at_step=100)
    try:
        out = tmp_path / "run"
        p = run(train_cmd(cp3er, out, "--servers", proxy.addr, "--server-timeout", "5", frames=100000))
    finally:
        proxy.stop()
    assert p.returncode == 1
    assert "all env servers gone" in p.stderr and "final checkpoint written" in p.stderr
    assert "waiting" in p.stderr
    assert (out / "checkpoints" / "latest.safetensors").is_file()
    report("server_gone", "every call fails from step 100 on (server gone)", str(proxy.injected),
                   "waited and said so, gave up after --server-timeout 5 s with exit 1 and a final checkpoint")


def test_tls_and_token(cp3er: Path, tmp_path: Path, start_server) -> None:
    # A CA and a leaf certificate signed by it (rustls refuses a CA certificate as the server's).
    ca_key, ca, key, csr, cert, ext = (tmp_path / n for n in ("ca.key", "ca.pem", "key.pem", "req.csr", "cert.pem", "ext"))
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n")
    for cmd in (
        ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=cp3er-test-ca", "-keyout", ca_key, "-out", ca],
        ["req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=localhost", "-keyout", key, "-out", csr],
        ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-days", "2", "-out", cert, "-extfile", ext],
    ):
        subprocess.run(["openssl", *map(str, cmd)], check=True, capture_output=True)
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    server = start_server("--listen", "0.0.0.0", "--tls-cert", str(cert), "--tls-key", str(key), "--token-file", str(token))
    addr = f"localhost:{server.port}"
    out = tmp_path / "run"
    tls = ["--servers", addr, "--tls-ca", str(ca)]
    p = run(train_cmd(cp3er, out, *tls, "--token", "s3cret", frames=300))
    assert p.returncode == 0, p.stderr[-3000:]
    assert frames(out)[-1] == 300
    p = run(train_cmd(cp3er, tmp_path / "bad", *tls, "--token", "wrong", frames=300))
    assert p.returncode == 1 and "Unauthenticated" in p.stderr
    p = run(train_cmd(cp3er, tmp_path / "plain", "--servers", addr, "--server-timeout", "5", frames=300))
    assert p.returncode == 1
    report("tls", "TLS + token server: right token / wrong token / plaintext", "3",
                   "trains / exits 1 with Unauthenticated at once / exits 1 after --server-timeout")


def test_non_finite_updates_stop_the_run_with_a_checkpoint(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = run(train_cmd(cp3er, out, "--set", "lr=1e37", frames=3000))
    assert p.returncode == 1
    assert "non-finite loss or gradient: step skipped" in p.stderr
    assert "10 updates in a row had a non-finite loss or gradient" in p.stderr
    assert "final checkpoint written" in p.stderr
    assert (out / "checkpoints" / "latest.safetensors").is_file()
    report("non_finite", "learning rate 1e37 (weights overflow, every loss non-finite)", "10",
                   "each update skipped and counted; after max_skipped_in_a_row = 10 the run stopped, exit 1, checkpoint written")


def test_unwritable_run_directory_is_reported_before_training(cp3er: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    p = run(train_cmd(cp3er, blocker / "run"), timeout=60)
    assert p.returncode == 1 and "cannot create run directory" in p.stderr
    assert "env server" not in p.stderr, "nothing started before the check"
    report("unwritable", "--out under a regular file", "1", "refused before any server started, exit 1")
