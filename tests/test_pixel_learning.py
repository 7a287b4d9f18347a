"""The pixel path learns: `synthetic/point_reach`, 32x32 images, a return random actions never reach.

The task (env-server/src/cp3er_env_server/synthetic.py) draws a red point and a grey centre cross;
the reward exp(-4 |p|^2) depends only on where the point is, so the encoder has to find it in the
image. Everything of the pixel path runs: the server's rendering and frame stack, the replay's
rebuilt stacks, the random shift, the conv encoder trained by the critic, the loop.

The learner is DrQ-v2 (`--algo drqv2`) on the same harness as CP3ER: with these settings DrQ-v2
ended above the threshold for seeds 1, 2 and 3 (91.3, 93.3, 91.9) and CP3ER did not (78.9, 36.4,
69.4; docs/results.md, section 6), so this test guards the shared pixel path, and CP3ER's own
pixel learning at this budget is the open part of issue 14.

Threshold: uniformly random actions (`scripts/experiments/random_returns.py synthetic/point_reach
--episodes 500`, seeds 0 and 1: 1000 episodes) return 17.5 on average and 77.6 at best; the test
asks for more than 80 on the mean of the final evaluation's 10 episodes.

Run alone: .venv/bin/python -m pytest tests/test_pixel_learning.py
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from cli_support import train_evals

TASK = "synthetic/point_reach"
SEED = 1
FRAMES = 16000
RANDOM_MAX = 77.6
THRESHOLD = 80.0
# DrQ-v2 on the dmc-medium preset at small sizes: 16 conv channels, hidden 128, batch 128, lr
# 3e-4, 1000 seed frames and 2000 uniform-exploration frames for 100-step episodes, its noise
# schedule shortened to the budget (linear(1.0, 0.1) over 10000 agent steps).
CONFIG = {
    "stddev_schedule": "linear(1.0,0.1,10000)",
    "encoder_channels": "16",
    "hidden_dim": "128",
    "batch_size": "128",
    "lr": "3e-4",
    "seed_frames": "1000",
    "exploration_frames": "2000",
    "eval_every_frames": "4000",
    "eval_episodes": "10",
}
TIMEOUT_S = 600


class PixelLearningResult(UserWarning):
    """What the pixel learning test measured (shown in pytest's warnings summary)."""


@pytest.mark.timeout(TIMEOUT_S + 60)
def test_drqv2_learns_point_reach_from_pixels(
    cp3er: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "run"
    cmd = [
        str(cp3er), "train", "--algo", "drqv2", "--task", TASK, "--obs", "pixels", "--image-size", "32",
        "--preset", "dmc-medium", "--seed", str(SEED), "--frames", str(FRAMES),
        "--out", str(out), "--log", "warn",
    ]
    evals, wall = train_evals(cmd, CONFIG, out, TIMEOUT_S)
    assert evals and evals[-1][0] == FRAMES, f"no final evaluation: {evals}"
    warnings.warn(
        PixelLearningResult(
            f"{TASK} pixels seed {SEED}, {FRAMES} frames in {wall:.0f} s: eval returns "
            + ", ".join(f"{r:.1f}@{f}" for f, r in evals)
            + f" (threshold {THRESHOLD}, random max {RANDOM_MAX})"
        ),
        stacklevel=1,
    )
    assert evals[-1][1] > THRESHOLD, f"final eval return {evals[-1][1]:.1f} <= {THRESHOLD}"
