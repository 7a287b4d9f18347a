"""The render probe's cache: a backend that worked is remembered, a failure never."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cp3er_env_server import render


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.delenv("CP3ER_SPEC_CACHE", raising=False)
    return tmp_path / "cp3er-env-server" / "render-probe-v1.json"


def counting_probe(monkeypatch: pytest.MonkeyPatch, answer: str | None) -> list[str]:
    calls: list[str] = []

    def fake(backend: str, timeout: float) -> str | None:
        calls.append(backend)
        return answer

    monkeypatch.setattr(render, "_run_probe", fake)
    return calls


def test_a_working_backend_is_probed_once(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = counting_probe(monkeypatch, "llvmpipe (test)")
    assert render.probe_backend("egl") == "llvmpipe (test)"
    assert render.probe_backend("egl") == "llvmpipe (test)"
    assert calls == ["egl"]
    assert list(json.loads(cache.read_text()).values()) == ["llvmpipe (test)"]
    # another backend, or a change of the GL environment, is a new probe
    assert render.probe_backend("osmesa") == "llvmpipe (test)"
    monkeypatch.setenv("EGL_PLATFORM", "surfaceless")
    assert render.probe_backend("egl") == "llvmpipe (test)"
    assert calls == ["egl", "osmesa", "egl"]


def test_a_failure_is_not_remembered(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = counting_probe(monkeypatch, None)
    assert render.probe_backend("egl") is None
    assert render.probe_backend("egl") is None
    assert calls == ["egl", "egl"]
    assert not cache.exists()


def test_no_cache_when_disabled_or_unreadable(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = counting_probe(monkeypatch, "llvmpipe (test)")
    cache.parent.mkdir(parents=True)
    cache.write_text("not json")
    assert render.probe_backend("egl") == "llvmpipe (test)"  # a broken file is rewritten
    assert render.probe_backend("egl") == "llvmpipe (test)"
    assert calls == ["egl"]
    monkeypatch.setenv("CP3ER_SPEC_CACHE", "0")
    assert render.probe_backend("egl") == "llvmpipe (test)"
    assert calls == ["egl", "egl"]


def test_the_real_probe_agrees_with_its_cached_answer(cache: Path) -> None:
    first = render.probe_backend("egl")
    if first is None:
        pytest.skip("EGL does not work on this machine")
    assert cache.exists()
    assert render.probe_backend("egl") == first == render._run_probe("egl", 60.0)
