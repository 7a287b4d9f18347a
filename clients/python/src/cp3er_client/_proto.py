"""The gRPC code of ``proto/cp3er/env/v1/env.proto``, generated when the package is built.

``cp3er_client/_pb/env_pb2*.py`` are written by the build (``setup.py``, with the generator
shared with the server, ``proto/python/cp3er_protogen.py``) and shipped in the wheel and sdist:
nothing is generated at run time, and neither grpcio-tools nor ``proto/`` is needed. In an
editable install (a source checkout) they are git-ignored files of the source tree, and
``PROTO_SHA256`` names the proto they came from: importing them after that proto changed raises
an ImportError naming the command that regenerates them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from types import ModuleType

PROTO_FILE = "cp3er/env/v1/env.proto"
PB_DIR = Path(__file__).resolve().parent / "_pb"
REGENERATE = "python proto/python/cp3er_protogen.py (from the repository root; setup.sh runs it)"


def stamp(folder: Path = PB_DIR) -> dict[str, str]:
    """The generated code's ``PROTO_SHA256``: ``sha256``, ``grpcio-tools`` and, for a source
    tree, ``source``."""
    try:
        lines = (folder / "PROTO_SHA256").read_text().splitlines()
    except OSError:
        return {}
    return dict(line.split(" ", 1) for line in lines if " " in line)


def check_fresh(folder: Path = PB_DIR) -> None:
    """Raises ImportError when a source tree's generated code predates its proto."""
    source = stamp(folder).get("source")
    if not source:
        return  # built into a wheel: the code is the package's own
    try:
        digest = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    except OSError:
        return  # the checkout it came from is gone; the code is all there is
    if digest != stamp(folder).get("sha256"):
        raise ImportError(
            f"cp3er_client: the gRPC code in {folder} was generated from an older {source}; "
            f"regenerate it: {REGENERATE}"
        )


def load() -> tuple[ModuleType, ModuleType]:
    """Returns the ``env_pb2`` and ``env_pb2_grpc`` modules."""
    check_fresh()
    try:
        from ._pb import env_pb2, env_pb2_grpc
    except ImportError as e:
        raise ImportError(
            f"cp3er_client: no generated gRPC code in {PB_DIR} ({e}); it is made when the "
            f"package is built (pip install, python -m build); in a source checkout: {REGENERATE}"
        ) from e
    return env_pb2, env_pb2_grpc


__all__ = ["PB_DIR", "PROTO_FILE", "check_fresh", "load", "stamp"]
