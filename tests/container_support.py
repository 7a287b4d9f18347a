"""A container engine for the tests that run our images: find one that works, make the base image
it needs where no registry serves it, and build docker/env-server.Dockerfile once per content.

Nothing here installs an engine: where none is usable, `engine_or_skip()` skips the test with what
was missing. The base image `python:3.11-slim-bookworm` comes from a registry where one is
reachable; on the project's machines (no registry) `../shared/tools/container-base.sh`, relative to
the repository root, makes a stand-in from Debian packages (podman only, as root).

The built image is tagged by a hash of everything the build reads (the Dockerfile, .dockerignore,
the base image's id and every file of the build context under the Dockerfile's COPY sources), so a
second run with the same inputs finds it and skips the build; a new hash removes the older tags.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import shlex
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from cli_support import ROOT

BASE_IMAGE = "docker.io/library/python:3.11-slim-bookworm"
BASE_SCRIPT = Path("..") / "shared" / "tools" / "container-base.sh"  # from the repository root
IMAGE_REPO = "localhost/cp3er-env-server"
DOCKERFILE = ROOT / "docker" / "env-server.Dockerfile"


@dataclass
class Engine:
    path: str
    name: str  # "podman" or "docker"
    # Seconds spent making what was missing (0.0: it was there already).
    timings: dict[str, float] = field(default_factory=dict)

    def run(self, *args: str, timeout: float = 120, check: bool = False) -> subprocess.CompletedProcess[str]:
        p = subprocess.run([self.path, *args], capture_output=True, text=True, timeout=timeout)
        if check and p.returncode != 0:
            raise AssertionError(f"{self.name} {shlex.join(args)} failed ({p.returncode}):\n"
                                 f"{p.stdout[-3000:]}{p.stderr[-3000:]}")
        return p

    def image_exists(self, ref: str) -> bool:
        return self.run("image", "inspect", "--format", "{{.Id}}", ref, timeout=60).returncode == 0

    def image_id(self, ref: str) -> str:
        return self.run("image", "inspect", "--format", "{{.Id}}", ref, timeout=60, check=True).stdout.strip()


def _tail(p: subprocess.CompletedProcess[str]) -> str:
    return (p.stdout + p.stderr).strip()[-600:]


def engine_or_skip() -> Engine:
    """A container engine that can run the base image, or pytest.skip saying what was missing."""
    found = [(n, shutil.which(n)) for n in ("podman", "docker")]
    found = [(n, p) for n, p in found if p]
    if not found:
        pytest.skip("no container engine: neither podman nor docker is on PATH")
    unusable = []
    engine = None
    for name, path in found:
        try:
            p = subprocess.run([path, "info"], capture_output=True, text=True, timeout=60)
        except subprocess.TimeoutExpired:
            unusable.append(f"`{path} info` did not answer in 60 s")
            continue
        if p.returncode == 0:
            engine = Engine(path, name)
            break
        unusable.append(f"`{path} info` failed: {_tail(p)}")
    if engine is None:
        pytest.skip("no usable container engine: " + "; ".join(unusable))
    ensure_base_or_skip(engine)
    p = engine.run("run", "--rm", "--network", "none", BASE_IMAGE, "true", timeout=120)
    if p.returncode != 0:
        pytest.skip(f"{engine.path} cannot run a container ({BASE_IMAGE} `true`): {_tail(p)}")
    return engine


def ensure_base_or_skip(engine: Engine) -> None:
    """The base image, made by ../shared/tools/container-base.sh where it is missing."""
    if engine.image_exists(BASE_IMAGE):
        engine.timings["base_s"] = 0.0
        return
    script = (ROOT / BASE_SCRIPT).resolve()
    if not script.is_file():
        pytest.skip(f"base image {BASE_IMAGE} is missing (no registry serves it here) and "
                    f"{BASE_SCRIPT} (from the repository root: {script}) does not exist to make it")
    if engine.name != "podman":
        pytest.skip(f"base image {BASE_IMAGE} is missing and {BASE_SCRIPT} makes it for podman "
                    f"only; the engine here is {engine.path}")
    if os.geteuid() != 0:
        pytest.skip(f"base image {BASE_IMAGE} is missing and {BASE_SCRIPT} must run as root")
    started = time.monotonic()
    try:
        p = subprocess.run(["bash", str(script)], capture_output=True, text=True, timeout=900)
    except subprocess.TimeoutExpired:
        pytest.skip(f"{script} did not make the base image within 900 s")
    if p.returncode != 0 or not engine.image_exists(BASE_IMAGE):
        pytest.skip(f"{script} could not make the base image {BASE_IMAGE} "
                    f"(exit {p.returncode}): {_tail(p)}")
    engine.timings["base_s"] = time.monotonic() - started


# ------------------------------------------------------------------------------------------
# The image, built once per content.


def _ignore_patterns() -> list[str]:
    path = ROOT / ".dockerignore"
    lines = path.read_text().splitlines() if path.is_file() else []
    return [s.strip().strip("/") for s in lines if s.strip() and not s.strip().startswith("#")]


def _ignored(rel: str, patterns: list[str]) -> bool:
    """Whether .dockerignore drops `rel` (or a folder above it). Errs on the side of keeping a
    file: a kept file only costs a rebuild when it changes, a dropped one a stale image."""
    parts = rel.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    for pat in patterns:
        alts = [pat, pat[3:]] if pat.startswith("**/") else [pat]
        if any(fnmatch.fnmatchcase(p, a) for p in prefixes for a in alts):
            return True
    return False


def copy_sources(dockerfile: Path = DOCKERFILE) -> list[str]:
    """The build-context paths the Dockerfile's COPY instructions read."""
    text = dockerfile.read_text().replace("\\\n", " ")
    sources = []
    for line in text.splitlines():
        ins, _, arg = line.strip().partition(" ")
        if ins.upper() in ("COPY", "ADD") and "--from=" not in arg:
            *src, _dest = shlex.split(arg)
            sources += [s for s in src if not s.startswith("--")]
    return sources


def context_hash(engine: Engine, dockerfile: Path = DOCKERFILE) -> str:
    h = hashlib.sha256()
    patterns = _ignore_patterns()
    h.update(dockerfile.read_bytes())
    h.update(b"\0" + "\n".join(patterns).encode() + b"\0" + engine.image_id(BASE_IMAGE).encode())
    files: list[Path] = []
    for src in copy_sources(dockerfile):
        top = ROOT / src
        files += [top] if top.is_file() else sorted(p for p in top.rglob("*") if p.is_file())
    for f in files:
        rel = f.relative_to(ROOT).as_posix()
        if _ignored(rel, patterns):
            continue
        h.update(rel.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:16]


def env_server_image(engine: Engine) -> str:
    """The env-server image of the current sources: built unless one with the same inputs is
    there; older content-tagged images of ours are removed after a build."""
    tag = f"{IMAGE_REPO}:ctx-{context_hash(engine)}"
    if engine.image_exists(tag):
        engine.timings["build_s"] = 0.0
        return tag
    build = ["build", "--network", "host", "--pull=never", "-t", tag, "-f", str(DOCKERFILE)]
    if engine.name == "podman":
        build[1:1] = ["--format", "docker"]  # podman's OCI format drops HEALTHCHECK
    started = time.monotonic()
    engine.run(*build, str(ROOT), timeout=900, check=True)
    engine.timings["build_s"] = time.monotonic() - started
    listed = engine.run("images", "--format", "{{.Repository}}:{{.Tag}}", IMAGE_REPO, timeout=60)
    for ref in listed.stdout.split():
        if ref.startswith(f"{IMAGE_REPO}:ctx-") and ref != tag:
            engine.run("rmi", ref, timeout=120)  # fails harmlessly while a container uses it
    return tag
