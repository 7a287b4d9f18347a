"""No Docker engine runs here, so the Docker and Kubernetes files are checked against the project:
every command, flag, port and path they use must be one the project really has."""

from __future__ import annotations

import re
import shlex
import subprocess

import pytest
import yaml
from cli_support import BINARY, ROOT, SERVER

DOCKER = ROOT / "docker"


def flags_of(cmd: list[str]) -> set[str]:
    out = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(re.findall(r"(--[a-z][a-z0-9-]*)", out.stdout))


@pytest.fixture(scope="module")
def server_flags() -> set[str]:
    return flags_of([str(SERVER)])


@pytest.fixture(scope="module")
def train_flags() -> set[str]:
    return flags_of([str(BINARY), "train"])


def used_flags(args: list[str]) -> set[str]:
    return {a.split("=", 1)[0] for a in args if a.startswith("--")}


def dockerfile(name: str) -> list[tuple[str, str]]:
    """(instruction, argument) pairs, with continuation lines joined."""
    text = (DOCKER / name).read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            ins, _, arg = line.partition(" ")
            out.append((ins.upper(), arg.strip()))
    return out


def exec_form(arg: str) -> list[str]:
    import json

    return json.loads(arg)


@pytest.mark.parametrize("name", ["env-server.Dockerfile", "agent.Dockerfile"])
def test_copied_paths_exist(name: str) -> None:
    for ins, arg in dockerfile(name):
        if ins == "COPY" and "--from=" not in arg:
            *sources, _dest = shlex.split(arg)
            for s in sources:
                assert (ROOT / s).exists(), f"{name}: COPY {s} does not exist in the repository"


def test_env_server_image_runs_our_console_script_with_real_flags(server_flags: set[str]) -> None:
    steps = dict(dockerfile("env-server.Dockerfile"))
    assert exec_form(steps["ENTRYPOINT"]) == ["cp3er-env-server"]
    pyproject = (ROOT / "env-server" / "pyproject.toml").read_text()
    assert re.search(r'^cp3er-env-server\s*=', pyproject, re.M), "console entry point declared"
    cmd = exec_form(steps["CMD"])
    assert used_flags(cmd) <= server_flags, used_flags(cmd) - server_flags
    assert cmd[cmd.index("--port") + 1] == steps["EXPOSE"]


def test_agent_image_builds_our_binary() -> None:
    steps = dockerfile("agent.Dockerfile")
    runs = " ".join(a for i, a in steps if i == "RUN")
    assert "cargo build --release -p cp3er" in runs
    cargo = (ROOT / "agent" / "cli" / "Cargo.toml").read_text()
    assert 'name = "cp3er"' in cargo
    entry = [a for i, a in steps if i == "ENTRYPOINT"][-1]
    assert exec_form(entry) == ["cp3er"]
    cmd = exec_form([a for i, a in steps if i == "CMD"][-1])
    out = subprocess.run([str(BINARY), *cmd], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_compose_services_flags_and_ports(server_flags: set[str], train_flags: set[str]) -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    env, agent = compose["services"]["env-server"], compose["services"]["agent"]
    for svc in (env, agent):
        assert (DOCKER / svc["build"]["context"] / svc["build"]["dockerfile"]).is_file()
    assert used_flags(env["command"]) <= server_flags
    port = env["command"][env["command"].index("--port") + 1]
    cmd = agent["command"]
    assert cmd[0] == "train"
    assert used_flags(cmd) <= train_flags, used_flags(cmd) - train_flags
    assert cmd[cmd.index("--servers") + 1] == f"env-server:{port}", "the agent reaches the service by name"
    assert env["deploy"]["replicas"] > 1
    assert agent["depends_on"]["env-server"]["condition"] == "service_healthy"


@pytest.fixture(scope="module")
def probe_flags() -> set[str]:
    return flags_of([str(SERVER), "probe"])


def assert_probe(cmd: list[str], probe_flags: set[str], port: int) -> None:
    """An exec/healthcheck command that runs our probe with real flags on the server's port."""
    assert cmd[:2] == ["cp3er-env-server", "probe"], cmd
    assert used_flags(cmd) <= probe_flags, used_flags(cmd) - probe_flags
    assert cmd[cmd.index("--address") + 1] == f"127.0.0.1:{port}"


def test_env_server_image_is_unprivileged_and_probes_itself(probe_flags: set[str]) -> None:
    steps = dockerfile("env-server.Dockerfile")
    user = [a for i, a in steps if i == "USER"]
    assert user and not user[-1].startswith(("root", "0")), "the server does not run as root"
    health = [a for i, a in steps if i == "HEALTHCHECK"][-1]
    cmd = exec_form(health[health.index("CMD") + 3:].strip())
    assert_probe(cmd, probe_flags, int(dict(steps)["EXPOSE"]))
    # The runtime requirements keep packaging (Gymnasium's rendering imports it) and drop the
    # test tools (pytest-timeout would pull pytest in).
    run = " ".join(a for i, a in steps if i == "RUN")
    pattern = re.search(r"grep -v -E '([^']+)'", run).group(1)
    reqs = (ROOT / "env-server" / "requirements.txt").read_text().splitlines()
    kept = {line.split("==")[0] for line in reqs if line and not line.startswith("#")
            and not re.search(pattern, line)}
    assert "packaging" in kept and "grpcio-health-checking" in kept
    assert not kept & {"torch", "pytest", "pytest-timeout", "hypothesis", "ruff"}, kept
    ignore = (ROOT / ".dockerignore").read_text().split()
    for heavy in ("target/", ".venv/", ".cache/", ".git"):
        assert heavy in ignore, f".dockerignore leaves {heavy} in the build context"


def test_compose_limits_and_health(probe_flags: set[str]) -> None:
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    env = compose["services"]["env-server"]
    port = int(env["command"][env["command"].index("--port") + 1])
    assert env["deploy"]["resources"]["limits"]["memory"]
    assert env["deploy"]["resources"]["limits"]["cpus"]
    assert env["cap_drop"] == ["ALL"] and env["read_only"] is True
    assert_probe(env["healthcheck"]["test"][1:], probe_flags, port)


def test_kubernetes_env_farm(server_flags: set[str], train_flags: set[str],
                             probe_flags: set[str]) -> None:
    text = (DOCKER / "k8s" / "env-farm.yaml").read_text()
    docs = {d["kind"]: d for d in yaml.safe_load_all(text)}
    sts, service = docs["StatefulSet"], docs["Service"]
    name = service["metadata"]["name"]
    # A StatefulSet under a headless Service: stable pod names, found again after a restart.
    assert sts["spec"]["serviceName"] == name
    assert service["spec"]["clusterIP"] == "None", "headless: the agent resolves every pod"
    pod = sts["spec"]["template"]["spec"]
    container = pod["containers"][0]
    args = container["args"]
    assert used_flags(args) <= server_flags, used_flags(args) - server_flags
    port = int(args[args.index("--port") + 1])
    assert container["ports"][0]["containerPort"] == port
    assert service["spec"]["ports"][0]["targetPort"] == port
    assert service["spec"]["selector"] == sts["spec"]["template"]["metadata"]["labels"]
    assert sts["spec"]["selector"]["matchLabels"] == sts["spec"]["template"]["metadata"]["labels"]
    mount = container["volumeMounts"][0]["mountPath"]
    for flag in ("--tls-cert", "--tls-key", "--token-file"):
        assert args[args.index(flag) + 1].startswith(mount + "/")
    # gRPC-aware probes (exec: the built-in gRPC probe speaks no TLS): readiness asks "ready",
    # liveness "live"; with TLS they verify the certificate for the Service's name.
    checks = {}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        cmd = container[probe]["exec"]["command"]
        assert_probe(cmd, probe_flags, port)
        assert cmd[cmd.index("--tls-ca") + 1] == args[args.index("--tls-cert") + 1]
        assert cmd[cmd.index("--tls-server-name") + 1] == f"{name}.default.svc.cluster.local"
        checks[probe] = cmd[cmd.index("--check") + 1]
    assert checks == {"startupProbe": "live", "readinessProbe": "ready", "livenessProbe": "live"}
    # memory limit (the budget's default follows it) and an unprivileged, locked-down pod
    limits = container["resources"]["limits"]
    assert limits["memory"] == container["resources"]["requests"]["memory"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] != 0
    sc = container["securityContext"]
    assert sc["allowPrivilegeEscalation"] is False and sc["readOnlyRootFilesystem"] is True
    assert sc["capabilities"]["drop"] == ["ALL"]
    writable = {m["mountPath"] for m in container["volumeMounts"]} - {mount}
    env = {e["name"]: e["value"] for e in container.get("env", [])}
    assert env["XDG_CACHE_HOME"] in writable, "the spec/cost cache is writable"
    assert pod["terminationGracePeriodSeconds"] >= 10
    # The agent command in the header comment is a real one.
    m = re.search(r"cp3er (train .*)", text)
    assert m
    agent_args = shlex.split(m.group(1))
    assert used_flags(agent_args) <= train_flags
    assert agent_args[agent_args.index("--servers") + 1] == f"{name}.default.svc.cluster.local:{port}"


# ------------------------------------------------------------------------------------------
# Where a container engine is present: the env-server image (built once per content, shared
# with tests/test_compose.py: tests/container_support.py) run locked down.


@pytest.mark.timeout(1500)  # a cold build here: about 110-145 s, the base stand-in 105-130 s
def test_env_server_image_builds_and_serves_unprivileged() -> None:
    """Runs the env-server image of the current sources (docker/env-server.Dockerfile, built by
    `container_support.env_server_image` unless tests/test_compose.py built it already; the base
    image made by ../shared/tools/container-base.sh where no registry serves it) read-only,
    without capabilities, under a 3 GiB memory limit: the probe answers, the server runs as uid
    10001, its memory budget follows the cgroup limit, and pixel sessions (Gymnasium's renderer
    needs `packaging`) and a 256-env refusal work."""
    import socket
    import sys
    import time

    from container_support import engine_or_skip, env_server_image

    eng = engine_or_skip()
    engine = eng.path
    tag = env_server_image(eng)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    name = f"cp3er-env-test-{port}"
    run = [engine, "run", "-d", "--rm", "--name", name, "--network", "host", "--memory", "3g",
           "--read-only", "--tmpfs", "/tmp", "--tmpfs", "/home/cp3er/.cache:mode=1777",
           "--cap-drop", "ALL", "--security-opt", "no-new-privileges", tag,
           "--listen", "127.0.0.1", "--port", str(port), "--max-envs", "16"]
    subprocess.run(run, check=True, capture_output=True, timeout=120)
    try:
        probe = [engine, "exec", name, "cp3er-env-server", "probe", "--address",
                 f"127.0.0.1:{port}"]
        deadline = time.monotonic() + 120
        while subprocess.run(probe, capture_output=True, timeout=60).returncode != 0:
            assert time.monotonic() < deadline, "the container's probe never said SERVING"
            time.sleep(1)
        uid = subprocess.run([engine, "exec", name, "id", "-u"], capture_output=True, text=True,
                             timeout=60).stdout.strip()
        assert uid == "10001"
        client = f"""
import grpc, sys
sys.path.insert(0, {str(ROOT / "env-server" / "src")!r})
from cp3er_env_server.proto import load
pb2, g = load()
stub = g.EnvServiceStub(grpc.insecure_channel("127.0.0.1:{port}"))
i = stub.GetServerInfo(pb2.GetServerInfoRequest(), timeout=30)
assert i.limits.memory_budget_bytes == int(0.75 * 3 * 2**30), i.limits
assert "cgroup" in i.limits.memory_budget_source, i.limits
assert i.render_backend in ("egl", "osmesa") and i.package_versions["mujoco"]
for task in ("gym/Hopper-v5", "dmc/cartpole_balance"):
    s = stub.OpenSession(pb2.OpenSessionRequest(task=task, num_envs=2, image_size=32), timeout=120)
    stub.Reset(pb2.ResetRequest(session_id=s.session_id), timeout=60)
    n = s.action_spec.shape[0]
    ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[0.0] * 2 * n), timeout=60)
    assert len(ts.timesteps) == 2 and len(ts.timesteps[0].observation.pixels) == 9 * 32 * 32
try:
    stub.OpenSession(pb2.OpenSessionRequest(task="dmc/cartpole_balance", num_envs=256), timeout=60)
    raise SystemExit("a 256-env open was admitted")
except grpc.RpcError as e:
    assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED, e
print("ok")
"""
        out = subprocess.run([sys.executable, "-c", client], capture_output=True, text=True,
                             timeout=300)
        assert out.returncode == 0 and "ok" in out.stdout, out.stdout + out.stderr
    finally:
        subprocess.run([engine, "rm", "-f", name], capture_output=True, timeout=120)
