#!/usr/bin/env python3
"""How many pixels the object a task hinges on covers at small image sizes (docs/results.md:
cartpole_balance, finger_spin, Meta-World from pixels): run with the project's venv,

    .venv/bin/python scripts/experiments/object_pixels.py metaworld/reach-v3:site=goal \\
        dmc/finger_spin:body=spinner dmc/finger_spin:geom=spinner_decoration dmc/cartpole_balance:body=pole_1

For each reset (seeds 0..N-1: the env re-draws its initial state, goal and object positions, as
the server does) and each image size, the task's frame from the server's renderer (its default
camera, fast frames unless --quality suite) is rendered twice, with the object shown and hidden (alpha 0: a site, one
geom, or every geom of a body); the pixels whose summed RGB difference exceeds 30 are the pixels
the object covers.
"""
from __future__ import annotations

import argparse
import statistics

import mujoco
import numpy as np

KINDS = {"site": mujoco.mjtObj.mjOBJ_SITE, "geom": mujoco.mjtObj.mjOBJ_GEOM, "body": mujoco.mjtObj.mjOBJ_BODY}


def make_env(task: str):
    """The server's adapter for `task` (from its task registry, as a session makes it) and the
    adapter's MjModel."""
    from cp3er_env_server.tasks import Registry, TaskError

    try:
        env = Registry().entry(task).factory(None, "")
    except TaskError as e:
        raise SystemExit(str(e)) from None
    inner = getattr(env, "_env", None)
    if hasattr(inner, "physics"):
        return env, inner.physics.model.ptr  # dm_control
    if hasattr(inner, "model"):
        return env, inner.model  # Meta-World
    raise SystemExit(f"task: {task!r} is not a MuJoCo task of the server (dmc/ or metaworld/)")


def hide(model, kind: str, name: str):
    """The rgba array and the rows of it that draw the object (`kind`=`name`)."""
    oid = mujoco.mj_name2id(model, KINDS[kind], name)
    if oid < 0:
        raise SystemExit(f"object: the model has no {kind} {name!r}")
    if kind == "site":
        return model.site_rgba, [oid]
    if kind == "geom":
        return model.geom_rgba, [oid]
    return model.geom_rgba, [g for g in range(model.ngeom) if model.geom_bodyid[g] == oid]


def object_pixels(spec: str, sizes: list[int], resets: int, fast: bool, gl) -> None:
    task, _, obj = spec.partition(":")
    kind, _, name = obj.partition("=")
    if kind not in KINDS or not name:
        raise SystemExit(f"{spec!r}: give TASK:KIND=NAME, KIND one of {', '.join(KINDS)}")
    env, model = make_env(task)
    rgba, rows = hide(model, kind, name)
    for size in sizes:
        env.setup_render(gl, size, env.spec.default_camera, fast)
        counts = []
        for seed in range(resets):
            env.reset(seed)
            shown = env.render().astype(int)
            saved = rgba[rows].copy()
            rgba[rows, 3] = 0.0
            hidden = env.render().astype(int)
            rgba[rows] = saved
            channel = 0 if shown.shape[0] == 3 else -1
            counts.append(int((np.abs(shown - hidden).sum(axis=channel) > 30).sum()))
        print(f"{task} {size}x{size} {'fast' if fast else 'suite'}: {kind} {name!r} covers a median of {statistics.median(counts):g} "
              f"pixels (min {min(counts)}, max {max(counts)}; 0 in {counts.count(0)} of {resets} resets)")
    env.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("objects", nargs="+", help="TASK:KIND=NAME, e.g. metaworld/reach-v3:site=goal")
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 48, 64, 84])
    p.add_argument("--resets", type=int, default=20)
    p.add_argument("--quality", choices=["fast", "suite"], default="fast",
                   help="the server's render_quality: fast (no multisampling, cp3er's dmc-cpu) or suite")
    a = p.parse_args()
    from cp3er_env_server.render import ThreadGLContext, configure_backend

    print(configure_backend("auto")[1])
    gl = ThreadGLContext()
    try:
        for spec in a.objects:
            object_pixels(spec, a.sizes, a.resets, a.quality == "fast", gl)
    finally:
        gl.free()


if __name__ == "__main__":
    main()
