"""Per-window figures of runs' train rows (docs/log/2026-12-21-early-actions.md and its table of CP3ER's
early actions): the median of `action_at_bound`, `action_std` and `critic_loss` over the rows in given
frame windows, and the mean training-episode return per 4000-frame window. The windows and the
figures are `scripts/results.py`'s; `scripts/results.py export-windows RUN...` commits the same
figures to docs/data/action_spread.csv.

    .venv/bin/python scripts/experiments/window_stats.py runs/p14/init01/synthetic_point_reach/cp3er-s*/
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import results  # noqa: E402  (scripts/results.py)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episode-window", type=int, default=results.EPISODE_WINDOW)
    a = p.parse_args()
    for run in a.runs:
        train = results.metrics_rows(run, "train")
        cells = []
        for name, v in results.window_medians(train).items():
            key, lo, hi = name.rsplit("_", 2)
            cells.append(f"{key} {lo}-{hi} " + ("-" if v is None else f"{v:.2f}"))
        means = " ".join(f"{m:.1f}" for m in results.episode_means(train, a.episode_window))
        print(f"{run}: " + "; ".join(cells) + " | train episodes per window: " + means)


if __name__ == "__main__":
    main()
