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


@pytest.mark.timeout(60)
def test_inline_jobs_never_overlap_the_workers_jobs():
    """Worker.run_inline (a state session's unary Step/Reset on the handler thread) waits for a
    running worker job and holds back queued ones: one job of a session at a time."""
    from cp3er_env_server.session import Worker

    worker = Worker("inline-test")
    running = threading.Event()
    release = threading.Event()
    events: list[str] = []

    def slow():
        running.set()
        release.wait(30)
        events.append("worker-job-end")

    fut = worker.submit(slow)
    assert running.wait(30)
    out = {}

    def inline():
        out["r"] = worker.run_inline(lambda: events.append("inline") or threading.get_ident())

    t = threading.Thread(target=inline)
    t.start()
    t.join(0.3)
    assert t.is_alive() and events == [], "the inline job ran while a worker job was running"
    release.set()
    t.join(30)
    fut.result(30)
    assert events == ["worker-job-end", "inline"]
    assert out["r"].result() == t.ident  # it ran on the calling thread, not the worker's
    err = worker.run_inline(lambda: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        err.result()
    worker.stop()
    worker.join(5)


def test_state_session_steps_inline_and_pixel_session_on_its_worker():
    """SessionHandle.run(inline=True) runs a state session's job on the caller's thread and a
    pixel session's on the session's worker thread (its GL context lives there)."""
    from cp3er_env_server.session import Options, SessionHandle, Worker

    for pixels, expect_inline in ((False, True), (True, False)):
        worker = Worker("handle-test")
        opts = Options(1, 0, 3, 2, 16, "", pixels, not pixels)
        h = SessionHandle("t", opts, worker)
        h.session = object()  # stands in for the built session
        ident = h.run(lambda s: threading.get_ident(), inline=True).result(30)
        assert (ident == threading.get_ident()) is expect_inline
        assert (ident == worker.ident) is not expect_inline
        h.closed = True
        with pytest.raises(Exception, match="closed"):
            h.run(lambda s: None, inline=True).result(30)
        worker.stop()
        worker.join(5)
