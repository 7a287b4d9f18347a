"""Generates the Python gRPC code of ``cp3er/env/v1/env.proto``: the one generation step of both
Python packages (``cp3er-env-server`` and ``cp3er-client``).

Each package's ``setup.py`` imports this file (from ``../proto/python/`` in the repository, from
``_build/`` in an sdist) and passes :func:`cmdclass` to setuptools, which then:

* ``build_py`` (wheels): writes ``env_pb2.py``, ``env_pb2.pyi``, ``env_pb2_grpc.py`` and
  ``PROTO_SHA256`` into the built package, so a wheel carries its gRPC code and needs neither
  grpcio-tools nor ``proto/`` at run time;
* ``build_py`` in editable mode (``pip install -e``): writes them into the source package (they
  are git-ignored), with the proto's path in ``PROTO_SHA256`` so that the package can tell, on
  import, that the proto changed since (and names the command below);
* ``sdist``: ships the generated code, ``env.proto`` and this file (under ``_build/``), so a wheel
  built from the sdist alone regenerates the same code.

grpcio-tools is a build requirement (``[build-system] requires``), pinned to the version of
``env-server/requirements.txt``.

From the repository root, ``python proto/python/cp3er_protogen.py`` regenerates both packages'
source folders (what ``pip install -e`` does; ``scripts/setup.sh`` runs it), and ``--check``
only reports (exit 1) which ones are missing or stale.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

PROTO_FILE = "cp3er/env/v1/env.proto"
GENERATED = ("env_pb2.py", "env_pb2.pyi", "env_pb2_grpc.py")
STAMP = "PROTO_SHA256"
#: Where the sdist keeps this file and the proto (``_build/proto/cp3er/env/v1/env.proto``).
SDIST_DIR = "_build"
HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
#: The generated folder of each package, relative to the package's root (its pyproject.toml).
PACKAGES = {
    "env-server": "src/cp3er_env_server/proto",
    "clients/python": "src/cp3er_client/_pb",
}


def proto_digest(proto_root: Path) -> str:
    return hashlib.sha256((proto_root / PROTO_FILE).read_bytes()).hexdigest()


def read_stamp(folder: Path) -> dict[str, str]:
    """``PROTO_SHA256`` as {key: value}: ``sha256``, ``grpcio-tools`` and, in a source tree,
    ``source`` (the proto it was generated from); {} when missing or incomplete."""
    try:
        lines = (folder / STAMP).read_text().splitlines()
    except OSError:
        return {}
    if not all((folder / name).is_file() for name in GENERATED):
        return {}
    return dict(line.split(" ", 1) for line in lines if " " in line)


def is_fresh(folder: Path, proto_root: Path) -> bool:
    """True when ``folder`` holds a complete set generated from this proto."""
    return read_stamp(folder).get("sha256") == proto_digest(proto_root)


def generate(proto_root: Path, folder: Path, *, record_source: bool = False) -> None:
    """Writes the generated modules and their stamp into ``folder`` (replacing each atomically;
    the stamp last, as it marks a complete set)."""
    try:
        import grpc_tools
        from grpc_tools import protoc
    except ImportError as e:  # pragma: no cover - build requirements are installed by pip
        raise RuntimeError(
            "generating the gRPC code of cp3er/env/v1/env.proto needs grpcio-tools (a build "
            "requirement of the package); install it or build with pip's build isolation"
        ) from e
    from importlib import metadata

    folder.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory(prefix=".protogen-", dir=folder) as tmp:
        rc = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{proto_root}",
                f"-I{well_known}",
                f"--python_out={tmp}",
                f"--pyi_out={tmp}",
                f"--grpc_python_out={tmp}",
                str(proto_root / PROTO_FILE),
            ]
        )
        if rc != 0:
            raise RuntimeError(f"grpc_tools.protoc failed (exit code {rc}) on {PROTO_FILE}")
        out = Path(tmp) / Path(PROTO_FILE).parent
        # The stub imports its messages as `cp3er.env.v1.env_pb2`; make it package-relative.
        grpc_module = out / "env_pb2_grpc.py"
        grpc_module.write_text(
            grpc_module.read_text().replace(
                "from cp3er.env.v1 import env_pb2", "from . import env_pb2"
            )
        )
        stamp = [
            f"sha256 {proto_digest(proto_root)}",
            f"grpcio-tools {metadata.version('grpcio-tools')}",
        ]
        if record_source:
            stamp.append(f"source {(proto_root / PROTO_FILE).resolve()}")
        (out / STAMP).write_text("\n".join(stamp) + "\n")
        (folder / STAMP).unlink(missing_ok=True)
        for name in (*GENERATED, STAMP):
            os.replace(out / name, folder / name)


def find_proto_root(package_root: Path, repo_proto: str) -> Path | None:
    """The folder that holds ``cp3er/env/v1/env.proto`` for a package build: the sdist's copy,
    else the repository's (``repo_proto``, relative to the package root)."""
    for root in (package_root / SDIST_DIR / "proto", package_root / repo_proto):
        if (root / PROTO_FILE).is_file():
            return root.resolve()
    return None


def cmdclass(package_root: str | Path, generated_dir: str, repo_proto: str) -> dict[str, Any]:
    """setuptools commands that generate the code: ``generated_dir`` is the generated folder
    relative to the package root (e.g. ``src/cp3er_client/_pb``), ``repo_proto`` the
    repository's ``proto/`` folder relative to it (e.g. ``../../proto``)."""
    from setuptools.command.build_py import build_py
    from setuptools.command.sdist import sdist

    root = Path(package_root).resolve()
    source_dir = root / generated_dir
    module_dir = Path(*Path(generated_dir).parts[1:])  # the same folder below `src/`

    def proto_root() -> Path:
        found = find_proto_root(root, repo_proto)
        if found is None:
            raise RuntimeError(
                f"{PROTO_FILE} not found: looked in {root / SDIST_DIR / 'proto'} (an sdist) and "
                f"{(root / repo_proto).resolve()} (the repository); build from a checkout of the "
                "repository or from the package's sdist"
            )
        return found

    class BuildPy(build_py):
        def run(self) -> None:
            proto = proto_root()
            if self.editable_mode:
                if not is_fresh(source_dir, proto):
                    generate(proto, source_dir, record_source=True)
            else:
                # The modules are found at build time, so generate into the source folder's
                # place in the build tree: nothing in the source tree changes.
                super().run()
                generate(proto, Path(self.build_lib) / module_dir)
                return
            super().run()

    class Sdist(sdist):
        def make_release_tree(self, base_dir: str, files: list[str]) -> None:
            super().make_release_tree(base_dir, files)
            proto = proto_root()
            base = Path(base_dir)
            generate(proto, base / generated_dir)
            target = base / SDIST_DIR / "proto" / PROTO_FILE
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(proto / PROTO_FILE, target)
            shutil.copyfile(Path(__file__).resolve(), base / SDIST_DIR / Path(__file__).name)

    return {"build_py": BuildPy, "sdist": Sdist}


def main(argv: list[str]) -> int:
    check = "--check" in argv
    unknown = [a for a in argv if a != "--check"]
    if unknown:
        print(f"usage: {Path(__file__).name} [--check]; unknown arguments {unknown}")
        return 2
    proto = REPO / "proto"
    stale = []
    for package, generated_dir in PACKAGES.items():
        folder = REPO / package / generated_dir
        if is_fresh(folder, proto):
            continue
        if check:
            stale.append(str(folder.relative_to(REPO)))
        else:
            generate(proto, folder, record_source=True)
            print(f"generated {folder.relative_to(REPO)} from {PROTO_FILE}")
    if stale:
        print(f"stale or missing gRPC code in {', '.join(stale)}: run python {sys.argv[0]}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
