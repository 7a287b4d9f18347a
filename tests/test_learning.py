"""CP3ER learns: one state-based DMC task, a fixed seed, a return that random actions never reach.

The threshold comes from `scripts/experiments/random_returns.py` (200 episodes of uniformly random
actions, repeated twice as in the agent's exploration phase): see docs/results.md. The run is the
`cp3er` binary end to end (embedded env server, replay, updates, evaluation), with smaller
networks than the paper so that it finishes within 10 minutes on 2 CPU cores.

Run alone: .venv/bin/python -m pytest tests/test_learning.py
The measured return is reported in pytest's warnings summary (a LearningResult warning), so it
shows up in every test run's summary, passed or failed.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from cli_support import train_evals

TASK = "dmc/point_mass_easy"
SEED = 1
FRAMES = 50000
# Uniformly random actions on point_mass_easy (scripts/experiments/random_returns.py, seeds 0 and
# 1, 400 episodes): median 0, p99 252, max RANDOM_MAX (the reward is about 1 per step only inside
# the target, so a random episode scores only when the target spawns near the mass). The
# threshold is on the mean of the final evaluation's 3 episodes and above every random episode.
RANDOM_MAX = 509.2
THRESHOLD = 600.0
# Smaller networks and a larger step than the paper (hidden 1024, batch 256, lr 1e-4) so that
# the run takes about 4 minutes on 2 lightly loaded cores; evaluation every 2500 frames, 3
# episodes, so that the run stops soon after it passes. With evaluations every 5000 frames seeds
# 1, 2, 3 passed 600 by 30000, 35000 and 45000 frames (docs/results.md), so 50000 leaves a margin
# beyond this seed; with every 2500 (2026-12-20) seed 1 evaluated 0, 0, 0, 0, 76, 12, 915 at
# 2500 ... 17500 frames (121 s on a loaded core) and stops there.
CONFIG = {
    "hidden_dim": "128",
    "batch_size": "128",
    "lr": "3e-4",
    "eval_every_frames": "2500",
    "eval_episodes": "3",
}
# A hang guard: about 180 s alone on 2 cores; scripts/test.sh runs it beside the other tests.
TIMEOUT_S = 900


class LearningResult(UserWarning):
    """What the learning test measured (shown in pytest's warnings summary)."""


@pytest.mark.timeout(TIMEOUT_S + 60)
def test_learning_point_mass_easy_from_states_beats_random(
    cp3er: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # One torch thread: libtorch's default of one per core oversubscribes shared cores badly.
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "run"
    cmd = [
        str(cp3er), "train", "--task", TASK, "--obs", "state", "--seed", str(SEED),
        "--frames", str(FRAMES), "--out", str(out), "--log", "warn",
    ]
    # Stopped at the first evaluation above the threshold (seed 1 passes 600 at 17500 frames).
    evals, wall = train_evals(cmd, CONFIG, out, TIMEOUT_S, stop_above=THRESHOLD)
    assert evals, "no evaluation rows"
    best = max(evals, key=lambda e: e[1])
    final = evals[-1]
    warnings.warn(
        LearningResult(
            f"{TASK} seed {SEED}, {FRAMES} frames in {wall:.0f} s: eval returns "
            + ", ".join(f"{r:.0f}@{f}" for f, r in evals)
            + f" (threshold {THRESHOLD}, random max {RANDOM_MAX})"
        ),
        stacklevel=1,
    )
    assert final[1] > THRESHOLD, f"final eval return {final[1]:.1f} <= {THRESHOLD} (best {best[1]:.1f} at {best[0]})"
