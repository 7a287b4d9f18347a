"""Session-to-thread placement: a session's envs, renderers and GL context stay on its thread."""

from __future__ import annotations

import threading

import pytest


@pytest.fixture(scope="module")
def backend():
    from cp3er_env_server.render import configure_backend

    name, how = configure_backend("auto")
    if name is None:
        pytest.skip(f"no render backend: {how}")
    return name


def test_gl_context_refuses_other_threads(backend):
    from cp3er_env_server.render import ThreadGLContext

    box = {}

    def owner():
        box["ctx"] = ThreadGLContext(16, 16)

    t = threading.Thread(target=owner)
    t.start()
    t.join()
    with pytest.raises(RuntimeError, match="does not own"):
        box["ctx"].make_current()


def test_session_jobs_run_on_one_thread(backend):
    from cp3er_env_server.proto import load
    from cp3er_env_server.session import Options, Session, Worker
    from cp3er_env_server.tasks import Registry

    pb2, _ = load()
    entry = Registry().entry("dmc/cartpole_balance")
    worker = Worker("placement-test")
    opts = Options(2, 0, 3, 2, 16, "", True, False)

    def build():
        s = Session("t", entry, opts, pb2)
        s.build()
        return s

    s = worker.submit(build).result()
    assert s.gl is not None and s.gl.owner == worker.ident == s.owner
    idents = {worker.submit(threading.get_ident).result() for _ in range(5)}
    assert idents == {worker.ident}
    ts = worker.submit(lambda: s.reset([0, 1], [])).result()
    assert len(ts) == 2 and len(ts[0].observation.pixels) == 9 * 16 * 16
    with pytest.raises(RuntimeError, match="does not own"):
        s.slots[0].env.render()  # rendering from this (test) thread is refused
    worker.submit(s.close).result()
    worker.stop()
    worker.join(5)
