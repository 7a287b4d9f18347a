"""The README's example (examples/quickstart.py) runs against a real server."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from pyclient_server import address  # noqa: F401 (pytest fixtures)

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "quickstart.py"
README = Path(__file__).resolve().parents[2] / "README.md"


def test_quickstart_runs(address: str) -> None:
    env = {**os.environ, "CP3ER_ENV_ADDRESS": address}
    done = subprocess.run(
        [sys.executable, str(EXAMPLE)], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    match = re.fullmatch(r"return (-?\d+\.\d\d), last obs \(9, 64, 64\) uint8\n", done.stdout)
    assert match, done.stdout
    # DMC rewards are in [0, 1] per env step: at most 125 agent steps x 8 env steps.
    assert 0.0 <= float(match.group(1)) <= 1000.0


def test_readme_shows_the_example() -> None:
    readme = README.read_text()
    assert EXAMPLE.read_text().strip() in readme
