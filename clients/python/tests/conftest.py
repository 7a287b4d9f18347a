"""Markers of the client tests (pytest runs them together with env-server/tests and tests/)."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "packaging: builds both wheels and installs them into a fresh venv (about 1-2 min)",
    )
