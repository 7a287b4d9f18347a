"""Both packages install anywhere: their gRPC code is generated when they are built.

``test_wheels_install_and_run_outside_the_repository`` (marker ``packaging``; select it with
``-m packaging``, leave it out with ``-m "not packaging"``) builds the sdist and, from that sdist
alone, the wheel of ``cp3er-env-server`` and ``cp3er-client`` (``python -m build``, with pip's
build isolation: setuptools and grpcio-tools come from the index, not from .venv), out of a copy
of the sources that has no generated code in it, installs both wheels into a new venv in a
temporary folder (their dependencies from the index or pip's cache, with
env-server/requirements.txt as constraints; nothing from .venv), and from a folder outside the
repository starts the server with the installed ``cp3er-env-server`` script and runs
``clients/python/examples/quickstart.py`` with the venv's Python. It prints how long each part
took (``-s`` shows it).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
import tarfile
import time
import zipfile
from pathlib import Path

import pytest
import tomllib
from packaging.requirements import Requirement
from pyclient_server import REPO, Server

import cp3er_client
from cp3er_client import _proto

PROTO = REPO / "proto" / "cp3er" / "env" / "v1" / "env.proto"
EXAMPLE = REPO / "clients" / "python" / "examples" / "quickstart.py"
REQUIREMENTS = REPO / "env-server" / "requirements.txt"
GENERATED = {
    "cp3er_env_server": "cp3er_env_server/proto",
    "cp3er_client": "cp3er_client/_pb",
}


def _run(cmd: list[str], timeout: float, **kwargs: object) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, **kwargs)  # type: ignore[call-overload]
    assert done.returncode == 0, f"{' '.join(map(str, cmd))}\n{done.stdout}\n{done.stderr}"
    return done


def _clean_env(venv: Path) -> dict[str, str]:
    """The environment of a user who has only the new venv: no .venv, no PYTHONPATH."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
    path = [p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(str(REPO))]
    env["PATH"] = os.pathsep.join([str(venv / "bin"), *path])
    env["VIRTUAL_ENV"] = str(venv)
    return env


def _copy_sources(dest: Path) -> None:
    """The files a clean clone has (tracked or new, not ignored) of the two packages and proto/."""
    listed = _run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard",
         "proto", "env-server", "clients/python"],
        60, cwd=REPO,
    ).stdout.split("\0")  # fmt: skip
    for rel in filter(None, listed):
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    assert not list(dest.rglob("env_pb2*.py")), "the copy must not hold generated code"


@pytest.mark.packaging
@pytest.mark.timeout(900)
def test_wheels_install_and_run_outside_the_repository(tmp_path: Path) -> None:
    timings: dict[str, float] = {}
    src, dist, venv, work = (tmp_path / name for name in ("src", "dist", "venv", "work"))
    _copy_sources(src)

    start = time.monotonic()
    for package in ("env-server", "clients/python"):
        # No --wheel: build makes the sdist, then the wheel from the unpacked sdist alone.
        _run([sys.executable, "-m", "build", "--outdir", str(dist), str(src / package)], 600)
    timings["build 2 sdists + 2 wheels"] = time.monotonic() - start

    digest = hashlib.sha256(PROTO.read_bytes()).hexdigest()
    wheels = sorted(dist.glob("*.whl"))
    sdists = sorted(dist.glob("*.tar.gz"))
    assert [w.name.split("-")[0] for w in wheels] == ["cp3er_client", "cp3er_env_server"]
    assert len(sdists) == 2
    for wheel in wheels:
        folder = GENERATED[wheel.name.split("-")[0]]
        with zipfile.ZipFile(wheel) as z:
            names = set(z.namelist())
            for name in ("env_pb2.py", "env_pb2.pyi", "env_pb2_grpc.py", "PROTO_SHA256"):
                assert f"{folder}/{name}" in names, (wheel.name, name)
            stamp = z.read(f"{folder}/PROTO_SHA256").decode()
            grpc_code = z.read(f"{folder}/env_pb2_grpc.py").decode()
        # Made from this proto, and with no source path: the installed code checks nothing.
        assert f"sha256 {digest}\n" in stamp and "source" not in stamp, stamp
        assert "from . import env_pb2" in grpc_code
    for sdist in sdists:
        top = sdist.name.removesuffix(".tar.gz")
        module = top.split("-")[0]
        with tarfile.open(sdist) as t:
            names = set(t.getnames())
            shipped = t.extractfile(f"{top}/_build/proto/cp3er/env/v1/env.proto")
            assert shipped is not None and shipped.read() == PROTO.read_bytes()
        assert f"{top}/src/{GENERATED[module]}/env_pb2.py" in names
        assert f"{top}/_build/cp3er_protogen.py" in names

    start = time.monotonic()
    _run([sys.executable, "-m", "venv", str(venv)], 300)
    env = _clean_env(venv)
    python = str(venv / "bin" / "python")
    _run(
        # --no-compile: no .pyc files for the dependencies' thousands of modules (the run
        # below compiles what it imports, as a user's first run does).
        [python, "-m", "pip", "install", "-q", "--no-compile", "-c", str(REQUIREMENTS),
         *map(str, wheels)],
        600, env=env,
    )  # fmt: skip
    timings["fresh venv + install"] = time.monotonic() - start

    work.mkdir()
    probe = _run(
        [python, "-c",
         "import importlib.util, cp3er_client, cp3er_env_server.proto as p\n"
         "print(cp3er_client.__file__); print(p.load()[1].__file__)\n"
         "print(importlib.util.find_spec('grpc_tools'))"],
        120, env=env, cwd=work,
    ).stdout.splitlines()  # fmt: skip
    site = str(venv / "lib")
    assert probe[0].startswith(site) and probe[1].startswith(site), probe
    assert probe[2] == "None", "grpcio-tools must not be a run-time dependency"

    start = time.monotonic()
    server = Server(command=[str(venv / "bin" / "cp3er-env-server")], base_env=env, cwd=work)
    try:
        timings["server start"] = time.monotonic() - start
        shutil.copy(EXAMPLE, work / "quickstart.py")
        start = time.monotonic()
        done = _run(
            [python, "quickstart.py"], 300, env={**env, "CP3ER_ENV_ADDRESS": server.address},
            cwd=work,
        )  # fmt: skip
        timings["quickstart"] = time.monotonic() - start
    finally:
        server.stop()
    assert re.fullmatch(r"return -?\d+\.\d\d, last obs \(9, 64, 64\) uint8\n", done.stdout)
    print("packaging test timings:", {k: round(v, 1) for k, v in timings.items()})


def _generated_versions() -> tuple[str, str]:
    pb2 = (_proto.PB_DIR / "env_pb2.py").read_text()
    grpc_code = (_proto.PB_DIR / "env_pb2_grpc.py").read_text()
    protobuf = re.search(r"# Protobuf Python Version: (\S+)", pb2)
    grpc = re.search(r"GRPC_GENERATED_VERSION = '([^']+)'", grpc_code)
    assert protobuf and grpc
    return protobuf.group(1), grpc.group(1)


def test_build_pins_and_runtime_floors_agree() -> None:
    """grpcio-tools is pinned alike in both build requirements and requirements.txt, and each
    package asks at run time for at least the grpcio/protobuf that its generated code checks."""
    pins = dict(
        line.split("==", 1)
        for line in REQUIREMENTS.read_text().splitlines()
        if "==" in line and not line.startswith("#")
    )
    protobuf, grpc = _generated_versions()
    assert pins["grpcio-tools"] == grpc
    for pyproject in (REPO / "env-server" / "pyproject.toml",
                      REPO / "clients" / "python" / "pyproject.toml"):  # fmt: skip
        data = tomllib.loads(pyproject.read_text())
        assert f"grpcio-tools=={pins['grpcio-tools']}" in data["build-system"]["requires"]
        deps = data["project"]["dependencies"]
        assert "grpcio-tools" not in " ".join(deps), pyproject
        assert f"grpcio>={grpc}" in deps, pyproject
        assert f"protobuf>={protobuf},<{int(protobuf.split('.')[0]) + 1}" in deps, pyproject
        # The versions this repository tests with satisfy every bound a package declares.
        for dep in map(Requirement, deps):
            if dep.name in pins:
                assert dep.specifier.contains(pins[dep.name]), (pyproject.name, str(dep))


def test_stale_generated_code_is_refused(tmp_path: Path) -> None:
    """A source tree's code generated from an older proto raises, naming the fix."""
    folder = tmp_path / "_pb"
    shutil.copytree(_proto.PB_DIR, folder)
    proto = tmp_path / "env.proto"
    proto.write_bytes(PROTO.read_bytes())
    digest = hashlib.sha256(proto.read_bytes()).hexdigest()
    (folder / "PROTO_SHA256").write_text(f"sha256 {digest}\nsource {proto}\n")
    _proto.check_fresh(folder)  # fresh: nothing raised
    proto.write_bytes(PROTO.read_bytes() + b"\n// changed\n")
    with pytest.raises(ImportError, match=r"cp3er_protogen\.py"):
        _proto.check_fresh(folder)
    (folder / "PROTO_SHA256").write_text(f"sha256 {digest}\n")  # a wheel's: no source
    _proto.check_fresh(folder)


def test_checkout_code_is_fresh() -> None:
    """This checkout's generated code matches proto/ (else: run the generator, as setup.sh)."""
    done = subprocess.run(
        [sys.executable, str(REPO / "proto" / "python" / "cp3er_protogen.py"), "--check"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert Path(cp3er_client.__file__).resolve().is_relative_to(REPO)
