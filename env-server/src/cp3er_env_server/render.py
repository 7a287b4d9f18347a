"""Headless MuJoCo rendering: backend choice, one GL context per thread, per-env renderers.

Placement rule: a `ThreadGLContext` is created on, made current on, used on and freed on one
thread only (the session worker that owns it, see `session.py`); every `MjRenderer` of that
session lives in that one context. Nothing here is shared between threads, which is what keeps
several Meta-World (or DMC) envs of one process from drawing into each other's buffers
(Meta-World issue 448: each Gymnasium renderer makes its own context current once, at creation).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading

import numpy as np

log = logging.getLogger(__name__)

BACKENDS = ("egl", "osmesa")

_PROBE = r"""
import os, sys
backend = sys.argv[1]
os.environ["MUJOCO_GL"] = backend
os.environ["PYOPENGL_PLATFORM"] = backend
import mujoco
if backend == "egl":
    from mujoco.egl import GLContext
else:
    from mujoco.osmesa import GLContext
ctx = GLContext(16, 16)
ctx.make_current()
m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
d = mujoco.MjData(m)
scn = mujoco.MjvScene(m, maxgeom=10)
con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, con)
from OpenGL import GL
print((GL.glGetString(GL.GL_RENDERER) or b"?").decode(errors="replace"))
"""


# What a probe's answer depends on besides the backend: the environment variables that steer
# EGL, OSMesa and their drivers, and the files that name the installed GL vendors and GPU driver.
_PROBE_ENV_PREFIXES = ("EGL_", "MESA_", "LIBGL_", "GALLIUM_", "__EGL", "__GL", "MUJOCO_EGL",
                       "PYOPENGL", "CUDA_VISIBLE", "NVIDIA_")
_PROBE_ENV = ("DISPLAY", "WAYLAND_DISPLAY", "LD_LIBRARY_PATH", "LD_PRELOAD")
_PROBE_PATHS = ("/proc/sys/kernel/random/boot_id", "/proc/driver/nvidia/version")
_PROBE_DIRS = ("/dev/dri", "/usr/share/glvnd/egl_vendor.d", "/etc/glvnd/egl_vendor.d")


def _probe_key(backend: str) -> str:
    """A digest of everything a probe's answer depends on: the backend, this Python and its
    mujoco, the GL environment variables, the boot (a driver update needs one) and the GL
    vendor and driver files; a change of any of them probes again."""
    import hashlib
    from importlib.metadata import PackageNotFoundError, version

    try:
        mujoco_version = version("mujoco")
    except PackageNotFoundError:
        mujoco_version = "?"
    parts = [backend, sys.executable, mujoco_version]
    parts += sorted(f"{k}={v}" for k, v in os.environ.items()
                    if k.startswith(_PROBE_ENV_PREFIXES) or k in _PROBE_ENV)
    for path in _PROBE_PATHS:
        try:
            with open(path, encoding="utf-8", errors="replace") as f:
                parts.append(f.read())
        except OSError:
            parts.append("-")
    for folder in _PROBE_DIRS:
        try:
            parts += sorted(f"{e.name}:{e.stat().st_mtime_ns}" for e in os.scandir(folder))
        except OSError:
            parts.append("-")
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def _probe_cache_path() -> str | None:
    """The file of working backends this machine has probed (the spec cache's folder; none with
    CP3ER_SPEC_CACHE=0)."""
    if os.environ.get("CP3ER_SPEC_CACHE") == "0":
        return None
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(cache, "cp3er-env-server", "render-probe-v1.json")


def _cached_probe(key: str) -> str | None:
    import json

    path = _probe_cache_path()
    try:
        with open(path or "", encoding="utf-8") as f:
            hit = json.load(f).get(key)
    except (OSError, ValueError, AttributeError):
        return None
    return hit if isinstance(hit, str) else None


def _remember_probe(key: str, renderer: str) -> None:
    import json

    path = _probe_cache_path()
    if path is None:
        return
    try:
        with open(path, encoding="utf-8") as f:
            known = json.load(f)
        known = known if isinstance(known, dict) else {}
    except (OSError, ValueError):
        known = {}
    known[key] = renderer
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(known, f)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only cache: probe again next time


def probe_backend(backend: str, timeout: float = 60.0) -> str | None:
    """Tries `backend` in a child process; returns the GL_RENDERER string, or None if it fails.

    A backend that worked is remembered (`_probe_key`: same Python, mujoco, GL environment,
    boot and driver files), so that a server's later starts skip the child process (about a
    second of CPU with software rendering); a failure is never remembered."""
    key = _probe_key(backend)
    hit = _cached_probe(key)
    if hit is not None:
        return hit
    renderer = _run_probe(backend, timeout)
    if renderer is not None:
        _remember_probe(key, renderer)
    return renderer


def _run_probe(backend: str, timeout: float) -> str | None:
    try:
        out = subprocess.run(
            [sys.executable, "-c", _PROBE, backend],
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    lines = [x for x in out.stdout.strip().splitlines() if x.strip()]
    return lines[-1] if lines else "?"


_GL_RENDERER = ""


def last_gl_renderer() -> str:
    """The GL_RENDERER string of the backend `configure_backend` picked ("" if none)."""
    return _GL_RENDERER


def configure_backend(requested: str = "auto") -> tuple[str | None, str]:
    """Picks the render backend and sets MUJOCO_GL / PYOPENGL_PLATFORM for this process.

    Must run before mujoco, dm_control or OpenGL are imported. Returns (backend, description);
    backend is None when no backend works (state-only sessions still do).
    """
    if requested not in ("auto", *BACKENDS):
        raise ValueError(f"render backend must be auto, egl or osmesa, not {requested!r}")
    candidates = BACKENDS if requested == "auto" else (requested,)
    for backend in candidates:
        renderer = probe_backend(backend)
        if renderer is not None:
            global _GL_RENDERER
            _GL_RENDERER = renderer
            os.environ["MUJOCO_GL"] = backend
            os.environ["PYOPENGL_PLATFORM"] = backend
            how = "picked automatically" if requested == "auto" else "requested"
            cpu = any(s in renderer.lower() for s in ("llvmpipe", "softpipe", "swrast"))
            kind = "CPU software rendering" if cpu or backend == "osmesa" else "GPU rendering"
            return backend, f"{backend} ({how}; GL_RENDERER={renderer}; {kind})"
    # No GL at all: tell dm_control so (an inherited MUJOCO_GL naming a broken backend would
    # make importing it fail), so that state-only sessions still work.
    os.environ["MUJOCO_GL"] = "disabled"
    os.environ.pop("PYOPENGL_PLATFORM", None)
    return None, f"none of {', '.join(candidates)} works: pixel sessions will fail"


class ThreadGLContext:
    """An offscreen GL context owned by the thread that created it."""

    def __init__(self, width: int = 512, height: int = 512) -> None:
        backend = os.environ.get("MUJOCO_GL", "egl")
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            raise RuntimeError(f"unsupported MUJOCO_GL={backend!r}")
        self.owner = threading.get_ident()
        self._ctx = GLContext(width, height)
        self._ctx.make_current()

    def check_thread(self) -> None:
        if threading.get_ident() != self.owner:
            raise RuntimeError("GL context used from a thread that does not own it")

    def make_current(self) -> None:
        self.check_thread()
        self._ctx.make_current()

    def free(self) -> None:
        if self._ctx is not None:
            self.check_thread()
            self._ctx.free()
            self._ctx = None


class CameraError(ValueError):
    """The requested camera does not exist in the model."""


def resolve_camera(model, camera: str) -> int:
    """Returns a fixed camera id (>= 0) or -1 for the free camera; raises CameraError."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    allowed = f"ids -1..{model.ncam - 1} (-1 is the free camera) or names {names}"
    text = camera.strip()
    try:
        cam_id = int(text)
    except ValueError:
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, text)
        if cam_id < 0:
            raise CameraError(f"camera: unknown camera {camera!r}; allowed: {allowed}") from None
        return cam_id
    if not -1 <= cam_id < model.ncam:
        raise CameraError(f"camera: {cam_id} out of range; allowed: {allowed}")
    return cam_id


class MjRenderer:
    """Renders one MuJoCo model into RGB frames in the current thread's GL context."""

    def __init__(self, gl: ThreadGLContext, model, size: int, camera_id: int,
                 fast: bool = False) -> None:
        """`fast` (RENDER_QUALITY_FAST in env.proto): no shadows and no multisampling, set on
        `model` (one env's own model: the physics does not read these fields) before the
        offscreen buffers are made; with llvmpipe most of a frame's time is the shadow map."""
        import mujoco

        gl.make_current()
        self._gl = gl
        self._mj = mujoco
        self.size = size
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        if fast:
            model.vis.quality.offsamples = 0
            model.light_castshadow[:] = 0
        self._model = model
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        self._opt = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cam = mujoco.MjvCamera()
        if camera_id >= 0:
            self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self._cam.fixedcamid = camera_id
        else:
            mujoco.mjv_defaultFreeCamera(model, self._cam)
        self._rect = mujoco.MjrRect(0, 0, size, size)
        self._buf = np.empty((size, size, 3), dtype=np.uint8)

    def render(self, data) -> np.ndarray:
        """Returns the frame as a [3, size, size] uint8 array (RGB, top row first)."""
        mj = self._mj
        self._gl.check_thread()
        mj.mjv_updateScene(
            self._model, data, self._opt, self._pert, self._cam, mj.mjtCatBit.mjCAT_ALL, self._scene
        )
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        mj.mjr_render(self._rect, self._scene, self._con)
        mj.mjr_readPixels(self._buf, None, self._rect, self._con)
        return np.ascontiguousarray(self._buf[::-1].transpose(2, 0, 1))

    def free(self) -> None:
        if self._con is not None:
            self._gl.check_thread()
            self._con.free()
            self._con = None
