"""The compose topology of docker/compose.yaml, run for real where a container engine works: the
env-server image built from docker/env-server.Dockerfile, two replicas of the `env-server` service
on a private network with the service's limits, lock-down and healthcheck, and the host's
`cp3er train` against both; one replica is stopped (as `docker compose stop` does) mid-run and the
run finishes on the other.

The services are started with the engine's own `run`, each flag mirrored from the compose file (a
key this file does not know fails the test, so the compose file cannot drift from what is run).
One thing is added: the replicas publish their port on 127.0.0.1, because the agent runs on the
host instead of as the compose file's `agent` service (that image needs a Rust toolchain image no
registry serves here).

Skips, saying what was missing, where no engine can run a container or the base image cannot be
made (tests/container_support.py). Figures (cold/warm time, what ran) go to
.cache/artifacts/reliability/compose.json; scripts/reliability_report.py updates
docs/reliability.md from them. A cold run from empty container storage:
`bash scripts/compose_cold.sh`.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from cli_support import ROOT, train_cmd
from container_support import Engine, engine_or_skip, env_server_image

COMPOSE = ROOT / "docker" / "compose.yaml"
SERVICE = "env-server"
REPLICAS = 2
ARTIFACT = ROOT / ".cache" / "artifacts" / "reliability" / "compose.json"
COMMAND = ".venv/bin/python -m pytest -q tests/test_compose.py"
FRAMES = 10000


def seconds(value: str | int | float) -> float:
    """A compose duration ("15s", "1m30s", "500ms") in seconds."""
    if isinstance(value, int | float):
        return float(value)
    parts = re.findall(r"(\d+(?:\.\d+)?)(ms|us|h|m|s)", value)
    assert parts and "".join(n + u for n, u in parts) == value, f"compose duration {value!r}"
    scale = {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6}
    return sum(float(n) * scale[u] for n, u in parts)


def run_args(svc: dict, image: str, network: str, name: str) -> tuple[list[str], float]:
    """`run` arguments that start one replica of the compose service `svc`, and its stop grace
    (seconds). Every key of the service is mirrored or the test fails."""
    args = ["run", "-d", "--name", name, "--network", network, "--network-alias", SERVICE]
    grace = 10.0
    for key, value in svc.items():
        if key == "build":
            built = (COMPOSE.parent / value["context"] / value["dockerfile"]).resolve()
            assert built == (ROOT / "docker" / "env-server.Dockerfile").resolve(), built
        elif key in ("image", "command"):
            pass  # the image is the one built above (its content tag); the command is appended
        elif key == "deploy":
            assert set(value) <= {"replicas", "resources"}, f"deploy keys {set(value)}"
            assert value["replicas"] >= REPLICAS
            res = value.get("resources", {})
            assert set(res) <= {"limits", "reservations"}, f"deploy.resources keys {set(res)}"
            limits, reserve = res.get("limits", {}), res.get("reservations", {})
            assert set(limits) <= {"cpus", "memory"} and set(reserve) <= {"memory"}, res
            if "cpus" in limits:
                args += ["--cpus", str(limits["cpus"])]
            if "memory" in limits:
                args += ["--memory", str(limits["memory"])]
            if "memory" in reserve:
                args += ["--memory-reservation", str(reserve["memory"])]
        elif key == "stop_grace_period":
            grace = seconds(value)
            args += ["--stop-timeout", str(int(grace))]
        elif key == "read_only":
            args += ["--read-only"] if value else []
        elif key == "tmpfs":
            for t in [value] if isinstance(value, str) else value:
                args += ["--tmpfs", t]
        elif key == "security_opt":
            for s in value:
                args += ["--security-opt", s]
        elif key == "cap_drop":
            for c in value:
                args += ["--cap-drop", c]
        elif key == "healthcheck":
            test = value["test"]
            assert test[0] == "CMD", f"healthcheck.test {test[:1]} (exec form expected)"
            args += ["--health-cmd", json.dumps(test[1:])]
            for k, flag in (("interval", "--health-interval"), ("timeout", "--health-timeout"),
                            ("start_period", "--health-start-period")):
                if k in value:
                    args += [flag, f"{seconds(value[k]):g}s"]
            if "retries" in value:
                args += ["--health-retries", str(value["retries"])]
        else:
            raise AssertionError(f"{COMPOSE.name}: service {SERVICE} key {key!r} is not mirrored "
                                 "by tests/test_compose.py; teach run_args() what it means")
    port = svc["command"][svc["command"].index("--port") + 1]
    args += ["--publish", f"127.0.0.1::{port}", image, *svc["command"]]
    return args, grace


class Topology:
    """The replicas and their network; `down()` removes them, as `docker compose down` does."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.project = f"cp3er-compose-{uuid.uuid4().hex[:8]}"
        self.network = f"{self.project}_default"
        self.names: list[str] = []
        self.grace = 10.0

    def up(self, image: str) -> None:
        svc = yaml.safe_load(COMPOSE.read_text())["services"][SERVICE]
        self.engine.run("network", "create", self.network, check=True)
        for i in range(1, REPLICAS + 1):
            name = f"{self.project}-{SERVICE}-{i}"
            args, self.grace = run_args(svc, image, self.network, name)
            self.names.append(name)
            self.engine.run(*args, timeout=180, check=True)

    def host_port(self, name: str) -> int:
        out = self.engine.run("port", name, timeout=60, check=True).stdout
        return int(re.search(r"127\.0\.0\.1:(\d+)", out).group(1))  # type: ignore[union-attr]

    def wait_healthy(self, name: str, timeout: float = 240) -> float:
        """Runs the container's healthcheck until it passes (compose's `service_healthy`)."""
        started = time.monotonic()
        while True:
            p = self.engine.run("healthcheck", "run", name, timeout=60)
            if p.returncode == 0:
                return time.monotonic() - started
            state = self.engine.run("inspect", "--format", "{{.State.Status}}", name, timeout=60)
            if state.stdout.strip() != "running" or time.monotonic() - started > timeout:
                logs = self.engine.run("logs", name, timeout=60)
                raise AssertionError(f"{name} not healthy ({state.stdout.strip()}) after "
                                     f"{time.monotonic() - started:.0f} s: {p.stdout}{p.stderr}\n"
                                     f"{logs.stdout[-3000:]}{logs.stderr[-3000:]}")
            time.sleep(2)

    def down(self) -> None:
        for name in self.names:
            self.engine.run("rm", "-f", "-t", "0", name, timeout=120)
        self.engine.run("network", "rm", "-f", self.network, timeout=120)


@pytest.fixture()
def topology() -> Iterator[tuple[Engine, Topology, float]]:
    engine = engine_or_skip()
    started = time.monotonic()
    image = env_server_image(engine)
    topo = Topology(engine)
    try:
        topo.up(image)
        yield engine, topo, time.monotonic() - started
    finally:
        topo.down()
        left = engine.run("ps", "-a", "--format", "{{.Names}}", timeout=60).stdout.split()
        nets = engine.run("network", "ls", "--format", "{{.Name}}", timeout=60).stdout.split()
        assert not [n for n in left + nets if n.startswith(topo.project)], "left behind"


def size(value: str | int) -> int:
    """A compose byte size ("4g", "512m") in bytes."""
    m = re.fullmatch(r"(\d+)([bkmg]?)", str(value).lower())
    assert m, f"compose size {value!r}"
    return int(m.group(1)) * 1024 ** "bkmg".index(m.group(2) or "b")


def server_info(addr: str) -> dict:
    """GetServerInfo's limits and usage, from the host through the published port."""
    client = f"""
import json, grpc
from cp3er_env_server.proto import load
pb2, g = load()
i = g.EnvServiceStub(grpc.insecure_channel({addr!r})).GetServerInfo(pb2.GetServerInfoRequest(), timeout=30)
print(json.dumps({{f.name: getattr(m, f.name) for m in (i.limits, i.usage) for f in m.DESCRIPTOR.fields}}))
"""
    p = subprocess.run([sys.executable, "-c", client], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(p.stdout)


def rows(out: Path) -> list[dict]:
    path = out / "metrics.jsonl"
    text = path.read_text() if path.is_file() else ""
    return [json.loads(x) for x in text.splitlines() if x.strip().endswith("}")]


@pytest.mark.timeout(1800)  # cold here: about 320 s (base 131 s, build 143 s)
def test_two_server_containers_one_stopped_mid_run(topology, cp3er: Path, tmp_path: Path) -> None:
    engine, topo, setup_s = topology
    healthy_s = [topo.wait_healthy(n) for n in topo.names]
    t0 = time.monotonic()
    ports = [topo.host_port(n) for n in topo.names]
    addrs = [f"127.0.0.1:{p}" for p in ports]
    for name in topo.names:
        uid = engine.run("exec", name, "id", "-u", timeout=60, check=True).stdout.strip()
        assert uid == "10001", f"{name} runs as uid {uid}"

    out = tmp_path / "run"
    cmd = train_cmd(cp3er, out, "--servers", ",".join(addrs), "--envs-per-server", "2",
                    "--set", "eval_every_frames=2000", "--set", "checkpoint_every_frames=2000",
                    frames=FRAMES)
    err_path, out_path = tmp_path / "train.err", tmp_path / "train.out"
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    with err_path.open("w") as err, out_path.open("w") as so:
        proc = subprocess.Popen(cmd, stdout=so, stderr=err, env=env)
    try:
        # Both replicas serve, and training has passed its first evaluation: stop replica 1.
        deadline = time.monotonic() + 300
        while not (err_path.read_text().count("env server ready") >= REPLICAS
                   and any(r.get("kind") == "eval" for r in rows(out))):
            assert proc.poll() is None, f"training exited early:\n{err_path.read_text()[-3000:]}"
            assert time.monotonic() < deadline, "no evaluation within 300 s of the start"
            time.sleep(0.5)
        frame_at_stop = max(r["frame"] for r in rows(out))
        stopped, kept = topo.names[0], topo.names[1]
        t_stop = time.monotonic()
        stopping = subprocess.Popen([engine.path, "stop", "-t", str(int(topo.grace)), stopped],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        # The frame the agent had reached when it dropped the server (the drain ends the
        # server's streams at once, so the drop comes well before the engine's grace).
        frame_at_drop = None
        while frame_at_drop is None:
            if "dropped out" in err_path.read_text():
                frame_at_drop = max(r["frame"] for r in rows(out))
            assert proc.poll() is None, f"training ended before the drop:\n{err_path.read_text()[-3000:]}"
            assert time.monotonic() - t_stop < topo.grace + 60, "not dropped after the stop"
            time.sleep(0.2)
        drop_s = time.monotonic() - t_stop
        stop_out, _ = stopping.communicate(timeout=topo.grace + 60)
        assert stopping.returncode == 0, stop_out
        stop_s = time.monotonic() - t_stop
        # A drain that waits out the grace (a stream held to the end) is a failure here.
        assert stop_s < topo.grace - 2, f"the stop took {stop_s:.1f} s of a {topo.grace:g} s grace"
        code = engine.run("inspect", "--format", "{{.State.ExitCode}}", stopped, timeout=60).stdout
        assert code.strip() == "0", f"{stopped} exit code {code.strip()}: not a clean drain"
        assert proc.wait(timeout=900) == 0, err_path.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    run_s = time.monotonic() - t0
    stderr, stdout = err_path.read_text(), out_path.read_text()
    final = rows(out)
    # The fleet logged the stopped server as down and never had it back; the other never dropped.
    down = [line for line in stderr.splitlines() if "dropped out" in line]
    assert any(addrs[0] in line for line in down), stderr[-3000:]
    assert not any(addrs[1] in line for line in down), down
    last_down = max(i for i, line in enumerate(stderr.splitlines()) if "dropped out" in line and addrs[0] in line)
    again = [line for line in stderr.splitlines()[last_down:] if "env server ready" in line and addrs[0] in line]
    assert not again, again
    # Training went on, on the kept server, to the end: evaluations after the stop, a checkpoint.
    assert f"done: {FRAMES} frames" in stdout, stdout[-2000:]
    evals = [r["frame"] for r in final if r.get("kind") == "eval"]
    assert evals and evals[-1] >= FRAMES
    after = [f for f in evals if f > frame_at_drop]
    assert len(after) >= 2, (frame_at_drop, evals)
    assert (out / "checkpoints" / "latest.safetensors").is_file()
    assert engine.run("inspect", "--format", "{{.State.Status}}", kept, timeout=60).stdout.strip() == "running"
    assert engine.run("healthcheck", "run", kept, timeout=60).returncode == 0
    logs = engine.run("logs", stopped, timeout=60)
    assert "got SIGTERM: draining" in logs.stdout + logs.stderr, logs.stderr[-2000:]
    # The kept replica runs under the compose file's limits and served the agent a session
    # (closed again when the run ended).
    svc = yaml.safe_load(COMPOSE.read_text())["services"][SERVICE]
    info = server_info(addrs[1])
    assert info["memory_limit_bytes"] == size(svc["deploy"]["resources"]["limits"]["memory"]), info
    assert "cgroup" in info["memory_budget_source"], info
    command = svc["command"]
    assert info["max_envs"] == int(command[command.index("--max-envs") + 1]), info
    assert info["max_sessions"] == int(command[command.index("--max-sessions") + 1]), info
    assert info["sessions_opened"] >= 1 and info["sessions"] == 0, info
    # On the read-only root, the spec/cost cache went to the compose file's tmpfs.
    cache = engine.run("exec", kept, "ls", "/home/cp3er/.cache/cp3er-env-server", timeout=60)
    assert "task-specs-" in cache.stdout, cache.stdout + cache.stderr

    timings = dict(engine.timings, setup_s=setup_s, healthy_s=sum(healthy_s), stop_s=stop_s,
                   drop_s=drop_s, train_and_stop_s=run_s)
    kind = "cold" if timings["base_s"] > 0 and timings["build_s"] > 0 else (
        "build" if timings["build_s"] > 0 else "warm")
    record(kind, timings, topo.grace, frame_at_stop, after)


def record(kind: str, t: dict[str, float], grace: float, frame_at_stop: int, after: list[int]) -> None:
    """Merges this run's figures into the artifact (one timing row per kind of run: cold = base
    image and env-server image made, build = image built on a present base, warm = both there)."""
    data = json.loads(ARTIFACT.read_text()) if ARTIFACT.is_file() else {}
    when = time.strftime("%Y-%m-%d", time.gmtime())
    timing = dict(data.get("timing", {}))
    timing[kind] = {"when": when, **{k: round(v, 1) for k, v in t.items()}}
    total = {k: v["base_s"] + v["setup_s"] + v["healthy_s"] + v["train_and_stop_s"]
             for k, v in timing.items()}
    row_stop = {
        "key": "stop_mid_run",
        "fault": f"docker/compose.yaml's env-server service as {REPLICAS} podman containers "
                 f"(limits, read-only, no capabilities, healthcheck), host `cp3er train` "
                 f"({FRAMES} frames, 2 envs each) on both; replica 1 stopped "
                 f"(`podman stop -t {grace:g}`) after the first evaluation",
        "count": "1",
        "outcome": f"stopped after the evaluation at frame {frame_at_stop}; it drained and exited 0 "
                   f"in {t['stop_s']:.1f} s; the agent logged it `dropped out` {t['drop_s']:.1f} s "
                   f"after the stop and never had it "
                   f"back; training finished {FRAMES}/{FRAMES} frames on replica 2 with "
                   f"{len(after)} evaluations after the stop and a checkpoint",
    }
    timing_rows = []
    for k in ("cold", "warm"):  # a "build" run (image rebuilt on a present base) is kept, not shown
        if k not in timing:
            continue
        v = timing[k]
        what = {"cold": "cold: empty container storage (base stand-in made, image built)",
                "warm": "warm: base and image present"}[k]
        timing_rows.append({
            "key": f"time_{k}", "fault": f"time of the test, {what}", "count": "1",
            "outcome": f"{total[k]:.0f} s on {v['when']}: base image {v['base_s']:.0f} s, image build "
                       f"{v['build_s']:.0f} s, containers started {v['setup_s'] - v['build_s']:.0f} s "
                       f"and healthy {v['healthy_s']:.0f} s later, training with the stop "
                       f"{v['train_and_stop_s']:.0f} s"})
    data = {
        "title": "Compose topology: two env-server containers, one stopped mid-run (tests/test_compose.py)",
        "intro": "What ran: the env-server image built from docker/env-server.Dockerfile with podman "
                 "(on the stand-in base of ../shared/tools/container-base.sh) and two replicas of "
                 "docker/compose.yaml's env-server service started with `podman run` from the "
                 "compose file's settings; the agent is the host's target/release/cp3er. The cold "
                 "time is from `bash scripts/compose_cold.sh` (the same test on empty container "
                 "storage).",
        "command": COMMAND,
        "when": when,
        "machine": f"{os.cpu_count()} CPUs, podman",
        "expected": ["stop_mid_run", "time_cold", "time_warm"],
        "timing": timing,
        "rows": [row_stop, *timing_rows],
    }
    ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
    ARTIFACT.write_text(json.dumps(data, indent=1) + "\n")
