"""The pixel path learns: `synthetic/point_reach`, 32x32 images, a return random actions never reach.

The task (env-server/src/cp3er_env_server/synthetic.py) draws a red point and a grey centre cross;
the reward exp(-4 |p|^2) depends only on where the point is, so the encoder has to find it in the
image. Everything of the pixel path runs: the server's rendering and frame stack, the replay's
rebuilt stacks, the random shift, the conv encoder trained by the critic, the loop.

Two learners on the same harness (docs/log/2026-12-14-pixel-path.md, docs/log/2026-12-17-dmc-pixels-first-runs.md):
- CP3ER, the product's algorithm, at test sizes with the MoG critic's initial scale at 0.1 (the
  release's 1e-3 learns this task too, but later: at 20k frames two seeds ended at 78.6 and 65.8,
  and the third was at 25.7 at 12k; with 0.1 they ended at 63.5, 91.0, 90.0, and, with the
  code of 2026-12-17, at 88.5, 96.0, 93.0 at 25k frames, the test's budget);
- DrQ-v2 (`--algo drqv2`), the paper's baseline: it guards the pixel path both share (seeds 1,
  2, 3 ended at 91.3, 93.3, 91.9 with these settings).

Threshold: uniformly random actions (`scripts/experiments/random_returns.py synthetic/point_reach
--episodes 1000 --group 10`, seeds 0 and 1: 2000 episodes) return 17.9 on average and 77.6 at
best in one episode; their means over 10 episodes, what an evaluation reports, are 17.9 ± 4.8
and at most 34.3 in 200 groups. The tests ask for more than 50 on the mean of the final
evaluation's 10 episodes: 6.7 standard deviations above random, and above every random group.

Run alone: .venv/bin/python -m pytest tests/test_pixel_learning.py (CP3ER_TEST_PIXEL_BASELINE=1
for the DrQ-v2 case too)
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_support import train_evals

TASK = "synthetic/point_reach"
RANDOM_MAX = 34.3  # the best mean of 10 random episodes of 2000
THRESHOLD = 50.0
# Both on the dmc-cpu preset at v2 (agent/core/src/config.rs: 16 conv channels, hidden 128, batch
# 128, lr 3e-4, 1000 seed frames and 2000 uniform-exploration frames, the MoG critic's initial
# scale 0.1), whose sizes these runs chose; only the evaluation's cadence is the test's own. v3
# differs only in its 10000 exploration frames, for 100k-frame DMC runs: it would spend 40% of
# this test's budget on uniform actions, and the timings below are v2's.
PRESET = "dmc-cpu@2"


@dataclass(frozen=True)
class Case:
    algo: str
    seed: int
    frames: int
    config: dict[str, str]
    threads: int


CASES = {
    # CP3ER: the critic's initial scale 0.1 (paper's release: 1e-3), 10 eval episodes every
    # 2500 frames, so that the run stops soon after it passes. With 20 episodes every 5000 frames
    # (2026-12-17, AMD EPYC) seeds 1 and 2 ended at 88.5 and 96.0 at 25000 frames, and seed 3 had
    # 93.0 at 25000 frames of its 30000-frame run (docs/log/2026-12-17-dmc-pixels-first-runs.md). With this
    # cadence (2026-12-20) seed 3 evaluated 2.9, 8.6, 62.6, 73.9, 78.4, 91.4 at 2500 ... 15000
    # frames (574 s on a loaded core, against 536 s for 25000 frames before). The cadence
    # changes the run (at 5000 frames: 8.6 here, 31.0 with the old cadence); the other seeds
    # are not measured with it. With the threshold at 50 (it was 80, above random's best single
    # episode, where the mean of 10 random episodes never passes 34.3) seed 3 stops at 7500
    # frames, half the updates, and a learner that is slower but learns still passes later.
    "cp3er": Case("cp3er", 3, 25000, {"eval_every_frames": "2500", "eval_episodes": "10"}, 1),
    # DrQ-v2: its noise schedule shortened to the budget (linear(1.0, 0.1) over 10000 agent
    # steps), 10 eval episodes every 4000 frames.
    "drqv2": Case("drqv2", 1, 16000, {"stddev_schedule": "linear(1.0,0.1,10000)",
                                      "eval_every_frames": "4000", "eval_episodes": "10"}, 1),
}
# A guard against a hung run, not the time goal (at most 10 minutes on 2 cores): at 25000 frames
# the CP3ER case took 353 s alone on the 2-core AMD EPYC machine of 2026-12-17 (one torch thread,
# a DMC run on the other core), 601-607 s before the agent kept freed tensor memory on the heap
# (agent/core/src/heap.rs; the same returns to the last digit); scripts/test.sh runs it beside
# the other tests, which take a share of the second core.
TIMEOUT_S = 1200
# The DrQ-v2 case (177-185 s on the Xeon, 355 s on the EPYC) runs only when this is set to 1, so
# that the test command stays under 40 minutes on the slower machine; DrQ-v2's update keeps its
# reference test (agent/core) in the test command either way.
BASELINE_ENV = "CP3ER_TEST_PIXEL_BASELINE"


class PixelLearningResult(UserWarning):
    """What the pixel learning test measured (shown in pytest's warnings summary)."""


@pytest.mark.timeout(TIMEOUT_S + 60)
@pytest.mark.parametrize("name", list(CASES))
def test_learns_point_reach_from_pixels(
    name: str, cp3er: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    case = CASES[name]
    if name == "drqv2" and os.environ.get(BASELINE_ENV) != "1":
        pytest.skip(f"the DrQ-v2 pixel case runs with {BASELINE_ENV}=1 (about 3-6 min)")
    monkeypatch.setenv("OMP_NUM_THREADS", str(case.threads))
    out = tmp_path / "run"
    cmd = [
        str(cp3er), "train", "--algo", case.algo, "--task", TASK, "--obs", "pixels",
        "--image-size", "32", "--preset", PRESET, "--seed", str(case.seed),
        "--frames", str(case.frames), "--out", str(out), "--log", "warn",
    ]
    evals, wall = train_evals(cmd, case.config, out, TIMEOUT_S, stop_above=THRESHOLD)
    # The run stops at its first evaluation above the threshold, else at its budget.
    assert evals and (evals[-1][0] == case.frames or evals[-1][1] > THRESHOLD), evals
    warnings.warn(
        PixelLearningResult(
            f"{case.algo} on {TASK} pixels seed {case.seed}, {case.frames} frames in {wall:.0f} s: "
            + "eval returns " + ", ".join(f"{r:.1f}@{f}" for f, r in evals)
            + f" (threshold {THRESHOLD}, random max {RANDOM_MAX})"
        ),
        stacklevel=1,
    )
    assert evals[-1][1] > THRESHOLD, f"final eval return {evals[-1][1]:.1f} <= {THRESHOLD}"
