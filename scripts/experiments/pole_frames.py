#!/usr/bin/env python3
"""What cartpole_balance's frames show of the pole at small image sizes (docs/log/2026-12-21-dmc-pixels-v1.md,
its cartpole_balance section): run with the project's venv, `.venv/bin/python scripts/experiments/pole_frames.py`.

1. Angles: the pole set by hand from -0.2 to 0.2 rad in steps of 0.01 (cart at 0), rendered by
   the server's renderer at each size and quality: how many distinct frames, and the summed
   absolute intensity difference between frames of adjacent angles.
2. Steps: a served session (`cp3er-env-server`, through the Python client, random actions, seed
   1): every observation's stack must be the previous one shifted by one frame with the new frame
   last, and the newest frames of consecutive steps differ by the printed summed intensity.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def angles(sizes: list[int]) -> None:
    from cp3er_env_server.render import ThreadGLContext, configure_backend

    print(configure_backend("auto")[1])
    from cp3er_env_server.tasks import DmcEnv

    gl = ThreadGLContext()
    grid = np.round(np.arange(-0.2, 0.2001, 0.01), 2)
    for size in sizes:
        for fast in (True, False):
            env = DmcEnv("cartpole", "balance")
            env.reset(1)
            env.setup_render(gl, size, "0", fast)
            physics = env._env.physics
            frames = []
            for a in grid:
                with physics.reset_context():
                    physics.named.data.qpos["slider"] = 0.0
                    physics.named.data.qpos["hinge_1"] = a
                frames.append(env.render().astype(np.int64))
            d = [int(np.abs(frames[k + 1] - frames[k]).sum()) for k in range(len(frames) - 1)]
            print(f"{size}x{size} {'fast ' if fast else 'suite'}: {len({f.tobytes() for f in frames})} "
                  f"distinct frames of {len(grid)} angles; adjacent angles differ by {min(d)} to {max(d)} "
                  f"(median {int(np.median(d))})")
            env.close()
    gl.free()


def steps(size: int, n: int, server: str) -> None:
    from cp3er_client.env import RemoteEnv

    with tempfile.TemporaryDirectory() as tmp:
        port_file = Path(tmp) / "port"
        proc = subprocess.Popen([server, "--port", "0", "--port-file", str(port_file), "--workers", "1"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 120
            while not (port_file.exists() and port_file.read_text().strip()):
                if proc.poll() is not None or time.monotonic() > deadline:
                    sys.exit("the env server did not start")
                time.sleep(0.2)
            env = RemoteEnv(f"127.0.0.1:{port_file.read_text().strip()}", "dmc/cartpole_balance",
                            image_size=size, render_quality="fast", seed=1)
            env.action_space.seed(1)
            prev, _ = env.reset(seed=1)
            diffs = []
            for _ in range(n):
                obs, *_ = env.step(env.action_space.sample())
                if not np.array_equal(obs[:6], prev[3:9]):
                    sys.exit("a stack is not the previous one shifted by one frame")
                diffs.append(int(np.abs(obs[6:9].astype(np.int64) - prev[6:9]).sum()))
                prev = obs
            env.close()
        finally:
            proc.terminate()
            proc.wait(timeout=30)
    print(f"{size}x{size} fast, served: {n} stacks each the previous one shifted by one frame; newest "
          f"frames of consecutive steps differ by {', '.join(map(str, diffs))}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 48, 64, 84])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--server", default=str(Path(sys.executable).parent / "cp3er-env-server"))
    a = p.parse_args()
    angles(a.sizes)
    steps(a.sizes[0], a.steps, a.server)


if __name__ == "__main__":
    main()
