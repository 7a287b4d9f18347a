"""Generates, caches and imports the gRPC code for ``proto/cp3er/env/v1/env.proto``.

The generated modules are not committed. On import, this module looks for the proto (the
``CP3ER_PROTO_PATH`` folder, else a ``proto/`` folder above this file, as in the repository), and
regenerates ``cp3er_client/_pb/env_pb2*.py`` with grpcio-tools when they are missing or were made
from another proto (the SHA-256 of the proto and the grpcio-tools version are kept in
``_pb/PROTO_SHA256``). Without a proto (an installed wheel), the modules already in ``_pb`` are
used. When the package folder is read-only, the code goes to ``$XDG_CACHE_HOME/cp3er-client``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from importlib import metadata
from pathlib import Path
from types import ModuleType

PROTO_FILE = "cp3er/env/v1/env.proto"
_MODULES = ("env_pb2.py", "env_pb2.pyi", "env_pb2_grpc.py")
_STAMP = "PROTO_SHA256"
_PB_DIR = Path(__file__).resolve().parent / "_pb"


def find_proto_root() -> Path | None:
    """The folder that holds ``cp3er/env/v1/env.proto``, or None when there is none."""
    candidates: list[Path] = []
    override = os.environ.get("CP3ER_PROTO_PATH")
    if override:
        candidates.append(Path(override))
    candidates += [parent / "proto" for parent in Path(__file__).resolve().parents]
    for root in candidates:
        if (root / PROTO_FILE).is_file():
            return root
    return None


def _stamp(proto_root: Path) -> str:
    import grpc_tools  # noqa: F401 (ImportError when grpcio-tools is missing)

    digest = hashlib.sha256((proto_root / PROTO_FILE).read_bytes()).hexdigest()
    try:
        tools = metadata.version("grpcio-tools")
    except metadata.PackageNotFoundError:
        tools = "unknown"
    return f"{digest} grpcio-tools {tools}\n"


def _is_fresh(folder: Path, stamp: str | None) -> bool:
    if not all((folder / name).is_file() for name in _MODULES):
        return False
    if stamp is None:
        return True
    try:
        return (folder / _STAMP).read_text() == stamp
    except OSError:
        return False


def _generate(proto_root: Path, folder: Path, stamp: str) -> None:
    import grpc_tools
    from grpc_tools import protoc

    folder.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory(prefix=".tmp-", dir=folder) as tmp:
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
            raise RuntimeError(f"grpc_tools.protoc failed with exit code {rc} on {PROTO_FILE}")
        out = Path(tmp) / Path(PROTO_FILE).parent
        # The stub imports its messages as `cp3er.env.v1.env_pb2`; make that relative to `_pb`.
        grpc_module = out / "env_pb2_grpc.py"
        grpc_module.write_text(
            grpc_module.read_text().replace(
                "from cp3er.env.v1 import env_pb2", "from . import env_pb2"
            )
        )
        (out / _STAMP).write_text(stamp)
        (folder / _STAMP).unlink(missing_ok=True)
        for name in (*_MODULES, _STAMP):  # the stamp last: it marks a complete set
            os.replace(out / name, folder / name)


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cp3er-client"


def ensure_generated() -> Path:
    """Makes sure fresh generated modules exist and returns the folder that holds them."""
    proto_root = find_proto_root()
    if proto_root is None:
        if _is_fresh(_PB_DIR, None):
            return _PB_DIR
        raise ImportError(
            f"cp3er_client: no generated gRPC code in {_PB_DIR} and no {PROTO_FILE} to generate it "
            "from; set CP3ER_PROTO_PATH to the repository's proto/ folder"
        )
    try:
        stamp = _stamp(proto_root)
    except ImportError as e:
        if _is_fresh(_PB_DIR, None):
            return _PB_DIR
        raise ImportError("cp3er_client needs grpcio-tools to generate its gRPC code") from e
    if _is_fresh(_PB_DIR, stamp):
        return _PB_DIR
    try:
        _generate(proto_root, _PB_DIR, stamp)
        return _PB_DIR
    except OSError:  # a read-only install: use the user cache
        cache = _cache_dir() / stamp.split()[0][:16]
        if not _is_fresh(cache, stamp):
            _generate(proto_root, cache, stamp)
        return cache


def load() -> tuple[ModuleType, ModuleType]:
    """Returns the ``env_pb2`` and ``env_pb2_grpc`` modules, generating them first if needed."""
    from . import _pb

    folder = ensure_generated()
    if folder != _PB_DIR:
        _pb.__path__[:] = [str(folder)]
    from ._pb import env_pb2, env_pb2_grpc

    return env_pb2, env_pb2_grpc


__all__ = ["PROTO_FILE", "ensure_generated", "find_proto_root", "load"]
