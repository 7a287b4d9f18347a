"""The build step that generates the gRPC code from env.proto (metadata is in pyproject.toml).

The generator is shared with cp3er-client: ``proto/python/cp3er_protogen.py`` in the
repository, or its copy in ``_build/`` inside an sdist.
"""

import sys
from pathlib import Path

from setuptools import setup

HERE = Path(__file__).resolve().parent
for folder in (HERE / "_build", HERE.parent / "proto" / "python"):
    if (folder / "cp3er_protogen.py").is_file():
        sys.path.insert(0, str(folder))
        break
import cp3er_protogen  # noqa: E402

setup(cmdclass=cp3er_protogen.cmdclass(HERE, "src/cp3er_env_server/proto", "../proto"))
