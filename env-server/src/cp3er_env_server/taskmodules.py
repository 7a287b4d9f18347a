"""Tasks modules (`--tasks-module MODULE`): a user's own tasks, served beside the built-in ones.

MODULE is a dotted module name (installed, or on PYTHONPATH) or the path of a `.py` file. It
defines `register_tasks(registry)`, which calls `registry.add_task(name, make_env)` for each of
its tasks (`tasks.Registry.add_task`; the env is an `adapter.EnvAdapter`). The server process
and every env worker process (`--workers N`) load the same modules, in the order given.
README "Your own tasks" has an example.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .tasks import Registry

HOOK = "register_tasks"


class TasksModuleError(Exception):
    """A tasks module cannot be loaded or registers its tasks wrongly."""


def is_path(module: str) -> bool:
    """A file path (ends with .py or holds a path separator) rather than a dotted module name."""
    return module.endswith(".py") or "/" in module or "\\" in module


def resolve(module: str) -> str:
    """The module as the worker processes must get it: a path made absolute (they may not share
    the server's working folder), a dotted name as given."""
    return str(Path(module).resolve()) if is_path(module) else module


def _import_file(path: Path) -> ModuleType:
    if not path.is_file():
        raise TasksModuleError(f"--tasks-module {path}: no such file")
    name = path.stem
    loaded = sys.modules.get(name)
    if loaded is not None:
        if Path(getattr(loaded, "__file__", "") or "").resolve() == path:
            return loaded
        raise TasksModuleError(f"--tasks-module {path}: a module named {name!r} is already "
                               f"loaded from {loaded.__file__}; rename the file")
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise TasksModuleError(f"--tasks-module {path}: not a Python module")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # before it runs: dataclasses and pickle look it up there
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return mod


def load(registry: Registry, modules: Sequence[str]) -> None:
    """Imports each module and calls its `register_tasks(registry)`; raises TasksModuleError
    naming the module on any failure (an import error, no hook, a rejected task name)."""
    for module in modules:
        try:
            mod = (_import_file(Path(module).resolve()) if is_path(module)
                   else importlib.import_module(module))
        except TasksModuleError:
            raise
        except Exception as e:
            raise TasksModuleError(
                f"--tasks-module {module}: import failed: {type(e).__name__}: {e}") from e
        hook = getattr(mod, HOOK, None)
        if not callable(hook):
            raise TasksModuleError(f"--tasks-module {module}: the module defines no "
                                   f"{HOOK}(registry) function")
        try:
            hook(registry)
        except Exception as e:
            raise TasksModuleError(
                f"--tasks-module {module}: {HOOK} failed: {type(e).__name__}: {e}") from e
