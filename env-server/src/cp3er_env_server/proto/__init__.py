"""The gRPC code of ``proto/cp3er/env/v1/env.proto``, generated when the package is built.

``env_pb2*.py`` beside this file are written by the build (``setup.py``, with the generator
shared with the client, ``proto/python/cp3er_protogen.py``) and shipped in the wheel and sdist:
nothing is generated at run time, and neither grpcio-tools nor ``proto/`` is needed. In an
editable install (a source checkout) they are git-ignored files of the source tree, and
``PROTO_SHA256`` names the proto they came from: loading them after that proto changed raises an
ImportError naming the command that regenerates them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from types import ModuleType

HERE = Path(__file__).resolve().parent
REGENERATE = "python proto/python/cp3er_protogen.py (from the repository root; setup.sh runs it)"


def stamp() -> dict[str, str]:
    """``PROTO_SHA256``: ``sha256``, ``grpcio-tools`` and, for a source tree, ``source``."""
    try:
        lines = (HERE / "PROTO_SHA256").read_text().splitlines()
    except OSError:
        return {}
    return dict(line.split(" ", 1) for line in lines if " " in line)


def load() -> tuple[ModuleType, ModuleType]:
    """Returns (env_pb2, env_pb2_grpc)."""
    recorded = stamp()
    source = recorded.get("source")
    if source:
        try:
            digest = hashlib.sha256(Path(source).read_bytes()).hexdigest()
        except OSError:
            digest = recorded.get("sha256")  # the checkout is gone; the code is all there is
        if digest != recorded.get("sha256"):
            raise ImportError(
                f"cp3er_env_server: the gRPC code in {HERE} was generated from an older "
                f"{source}; regenerate it: {REGENERATE}"
            )
    try:
        from . import env_pb2, env_pb2_grpc
    except ImportError as e:
        raise ImportError(
            f"cp3er_env_server: no generated gRPC code in {HERE} ({e}); it is made when the "
            f"package is built (pip install, python -m build); in a source checkout: {REGENERATE}"
        ) from e
    return env_pb2, env_pb2_grpc
