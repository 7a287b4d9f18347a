#!/usr/bin/env python3
"""How many pixels a Meta-World goal covers at small image sizes (docs/results.md section 9): run
with the project's venv, `.venv/bin/python scripts/experiments/goal_pixels.py`.

For each reset (seeds 0..N-1: the env re-draws its goal and object positions at every reset, as
the server does) and each image size, the task's frame from the server's renderer (`corner2`, fast
frames) is rendered twice, with the goal site shown and hidden (alpha 0); the pixels whose summed
RGB difference exceeds 30 are the pixels the goal covers. reach-v3's goal is that site and
nothing else in the frame marks it.
"""
from __future__ import annotations

import argparse
import statistics

import mujoco
import numpy as np


def goal_pixels(task: str, sizes: list[int], resets: int, site: str) -> None:
    from cp3er_env_server.render import ThreadGLContext, configure_backend

    print(configure_backend("auto")[1])
    from cp3er_env_server.tasks import MetaWorldEnv

    gl = ThreadGLContext()
    env = MetaWorldEnv(task)
    model = env._env.model
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if sid < 0:
        raise SystemExit(f"--site: metaworld/{task} has no site {site!r}")
    for size in sizes:
        env.setup_render(gl, size, "corner2", True)
        counts = []
        for seed in range(resets):
            env.reset(seed)
            shown = env.render().astype(int)
            rgba = model.site_rgba[sid].copy()
            model.site_rgba[sid, 3] = 0.0
            hidden = env.render().astype(int)
            model.site_rgba[sid] = rgba
            channel = 0 if shown.shape[0] == 3 else -1
            counts.append(int((np.abs(shown - hidden).sum(axis=channel) > 30).sum()))
        print(f"metaworld/{task} {size}x{size}: the {site!r} site covers a median of "
              f"{statistics.median(counts):g} pixels (min {min(counts)}, max {max(counts)}; "
              f"0 in {counts.count(0)} of {resets} resets)")
    env.close()
    gl.free()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach-v3", help="a Meta-World v3 task, e.g. reach-v3")
    p.add_argument("--site", default="goal", help="the model site to hide")
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 48, 64, 84])
    p.add_argument("--resets", type=int, default=20)
    a = p.parse_args()
    goal_pixels(a.task, a.sizes, a.resets, a.site)


if __name__ == "__main__":
    main()
