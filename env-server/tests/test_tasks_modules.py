"""`--tasks-module`: a user's own tasks. The README's example is served (by the server process and
by 2 env worker processes), dotted names and file paths load, and a bad module stops the server
with exit code 2 and a message naming it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from envserver_testlib import TEST_TASKS_MODULE, ServerProcess, open_session, pb2

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_example() -> str:
    """The Python block of the README's "Your own tasks" section."""
    section = README.read_text().split("## Your own tasks", 1)[1].split("\n## ", 1)[0]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def registry():
    from cp3er_env_server.tasks import Registry

    return Registry(())


def test_file_and_dotted_modules_register_their_tasks(registry, tmp_path, monkeypatch):
    from cp3er_env_server import taskmodules

    taskmodules.load(registry, [str(TEST_TASKS_MODULE)])
    assert {"test/faulty", "test/hog", "test/slow_open", "test/unstable"} <= set(registry.names())
    assert registry.entry("test/hog").suite == "test"
    (tmp_path / "my_pkg").mkdir()
    (tmp_path / "my_pkg" / "__init__.py").write_text("")
    (tmp_path / "my_pkg" / "drift.py").write_text(readme_example())
    monkeypatch.syspath_prepend(str(tmp_path))
    taskmodules.load(registry, ["my_pkg.drift"])
    env = registry.entry("my/drift").factory(None, "")
    env.reset(3)
    assert env.step(np.ones(1, np.float32)).reward <= 0 and env.state().shape == (1,)
    with pytest.raises(ValueError, match="already registered"):
        registry.add_task("my/drift", lambda size, camera: env)
    with pytest.raises(ValueError, match="<suite>/<task>"):
        registry.add_task("drift", lambda size, camera: env)


def test_bad_modules_are_named(registry, tmp_path):
    from cp3er_env_server import taskmodules

    (tmp_path / "nohook.py").write_text("X = 1\n")
    (tmp_path / "broken.py").write_text("raise ImportError('no simulator here')\n")
    with pytest.raises(taskmodules.TasksModuleError, match=r"nohook\.py: the module defines no "
                       "register_tasks"):
        taskmodules.load(registry, [str(tmp_path / "nohook.py")])
    with pytest.raises(taskmodules.TasksModuleError, match=r"broken\.py: import failed: "
                       "ImportError: no simulator here"):
        taskmodules.load(registry, [str(tmp_path / "broken.py")])
    with pytest.raises(taskmodules.TasksModuleError, match="no such file"):
        taskmodules.load(registry, [str(tmp_path / "missing.py")])
    with pytest.raises(taskmodules.TasksModuleError, match="no_such_module_x: import failed"):
        taskmodules.load(registry, ["no_such_module_x"])


def test_server_exits_2_naming_a_bad_module(tmp_path):
    (tmp_path / "nohook.py").write_text("X = 1\n")
    proc = subprocess.run(
        [sys.executable, "-m", "cp3er_env_server.server", "--port", "0", "--workers", "2",
         "--tasks-module", str(tmp_path / "nohook.py")],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "defines no register_tasks(registry)" in proc.stderr, proc.stderr


@pytest.mark.parametrize("workers", ["1", "2"])
def test_readme_example_is_served(tmp_path, workers):
    (tmp_path / "my_tasks.py").write_text(readme_example())
    srv = ServerProcess("--tasks-module", "my_tasks.py", "--workers", workers, wait=False,
                        cwd=tmp_path)
    try:
        srv.wait_ready()
        stub = srv.stub()
        names = [t.name for t in stub.ListTasks(pb2.ListTasksRequest(prefix="my/")).tasks]
        assert names == ["my/drift"]
        s = open_session(stub, "my/drift", num_envs=2, seed=1, frame_stack=1)
        stub.Reset(pb2.ResetRequest(session_id=s.session_id))
        ts = stub.Step(pb2.StepRequest(session_id=s.session_id, actions=[1.0, -1.0])).timesteps
        assert len(ts) == 2 and all(t.reward <= 0 for t in ts)
    finally:
        assert srv.stop() == 0
