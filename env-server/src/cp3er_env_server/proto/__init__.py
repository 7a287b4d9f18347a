"""Python code generated from `proto/cp3er/env/v1/env.proto`.

The `*_pb2*.py` files are not committed: `load()` generates them with grpcio-tools when they are
missing or when the proto's SHA-256 changed. The proto is found, in order, at:

1. `$CP3ER_PROTO_DIR/cp3er/env/v1/env.proto` (set this in a Docker image);
2. `proto/cp3er/env/v1/env.proto` in any folder above this package (a source checkout);
3. the copy bundled next to this file (`env.proto`, refreshed at every generation).

The code is written next to this file when that folder is writable, otherwise into
`$XDG_CACHE_HOME/cp3er-env-server/<hash>/` (default `~/.cache/...`).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import shutil
import sys
import tempfile
import threading
import types
from pathlib import Path

_PROTO_REL = Path("cp3er/env/v1/env.proto")
_HERE = Path(__file__).resolve().parent
_LOCK = threading.Lock()
_MODULES: tuple[types.ModuleType, types.ModuleType] | None = None


def find_proto() -> Path:
    """Returns the path of env.proto (see the module doc for the search order)."""
    env_dir = os.environ.get("CP3ER_PROTO_DIR")
    if env_dir:
        p = Path(env_dir) / _PROTO_REL
        if not p.is_file():
            raise FileNotFoundError(f"CP3ER_PROTO_DIR is set but {p} does not exist")
        return p
    for parent in _HERE.parents:
        p = parent / "proto" / _PROTO_REL
        if p.is_file():
            return p
    bundled = _HERE / "env.proto"
    if bundled.is_file():
        return bundled
    raise FileNotFoundError(
        "env.proto not found: set CP3ER_PROTO_DIR to the folder that holds cp3er/env/v1/env.proto"
    )


def _generate(proto: Path, out_dir: Path) -> None:
    from grpc_tools import protoc

    include = Path(protoc.__file__).resolve().parent / "_proto"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "in"
        (root / _PROTO_REL).parent.mkdir(parents=True)
        shutil.copyfile(proto, root / _PROTO_REL)
        gen = Path(tmp) / "out"
        gen.mkdir()
        rc = protoc.main(
            [
                "grpc_tools.protoc",
                f"-I{root}",
                f"-I{include}",
                f"--python_out={gen}",
                f"--pyi_out={gen}",
                f"--grpc_python_out={gen}",
                str(_PROTO_REL),
            ]
        )
        if rc != 0:
            raise RuntimeError(f"grpc_tools.protoc failed on {proto} (exit {rc})")
        src = gen / _PROTO_REL.parent
        grpc_code = (src / "env_pb2_grpc.py").read_text()
        grpc_code = grpc_code.replace(
            "from cp3er.env.v1 import env_pb2", "from . import env_pb2"
        )
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, text in (
            ("env_pb2.py", (src / "env_pb2.py").read_text()),
            ("env_pb2.pyi", (src / "env_pb2.pyi").read_text()),
            ("env_pb2_grpc.py", grpc_code),
        ):
            tmp_file = out_dir / f".{name}.{os.getpid()}.tmp"
            tmp_file.write_text(text)
            os.replace(tmp_file, out_dir / name)


def load() -> tuple[types.ModuleType, types.ModuleType]:
    """Returns (env_pb2, env_pb2_grpc), generating them first if needed."""
    global _MODULES
    with _LOCK:
        if _MODULES is not None:
            return _MODULES
        proto = find_proto()
        digest = hashlib.sha256(proto.read_bytes()).hexdigest()
        out_dir = _HERE
        if not os.access(out_dir, os.W_OK):
            cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
            out_dir = cache / "cp3er-env-server" / digest[:16] / "cp3er_env_proto"
        stamp = out_dir / "env_pb2.sha256"
        fresh = (
            stamp.is_file()
            and stamp.read_text().strip() == digest
            and (out_dir / "env_pb2.py").is_file()
            and (out_dir / "env_pb2_grpc.py").is_file()
        )
        if not fresh:
            _generate(proto, out_dir)
            stamp.write_text(digest + "\n")
            if out_dir == _HERE and proto != _HERE / "env.proto":
                with contextlib.suppress(OSError):
                    shutil.copyfile(proto, _HERE / "env.proto")
        if out_dir == _HERE:
            pb2 = importlib.import_module(f"{__name__}.env_pb2")
            pb2_grpc = importlib.import_module(f"{__name__}.env_pb2_grpc")
        else:
            (out_dir / "__init__.py").touch()
            if str(out_dir.parent) not in sys.path:
                sys.path.insert(0, str(out_dir.parent))
            pb2 = importlib.import_module("cp3er_env_proto.env_pb2")
            pb2_grpc = importlib.import_module("cp3er_env_proto.env_pb2_grpc")
        _MODULES = (pb2, pb2_grpc)
        return _MODULES
