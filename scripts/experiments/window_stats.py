"""Per-window figures of runs' train rows (docs/results.md, section 7): the median of
`action_at_bound`, `action_std` and `critic_loss` over the rows in given frame windows, and the
mean training-episode return per 4000-frame window.

    .venv/bin/python scripts/experiments/window_stats.py runs/p14/init01/synthetic_point_reach/cp3er-s*/
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

WINDOWS = {
    "action_at_bound": [(2000, 4000), (4000, 8000)],
    "action_std": [(2000, 4000), (4000, 8000)],
    "critic_loss": [(1000, 2000), (7000, 8000)],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--episode-window", type=int, default=4000)
    a = p.parse_args()
    for run in a.runs:
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line]
        train = [r for r in rows if r.get("kind") == "train"]
        cells = []
        for key, windows in WINDOWS.items():
            for lo, hi in windows:
                xs = [r[key] for r in train if lo < r["frame"] <= hi and key in r]
                cells.append(f"{key} {lo // 1000}k-{hi // 1000}k "
                             + (f"{statistics.median(xs):.2f}" if xs else "-"))
        episodes = [r for r in train if "episode_return" in r]
        last = max((r["frame"] for r in episodes), default=0)
        means = []
        for hi in range(a.episode_window, last + a.episode_window, a.episode_window):
            xs = [r["episode_return"] for r in episodes if hi - a.episode_window < r["frame"] <= hi]
            if xs:
                means.append(f"{statistics.mean(xs):.1f}")
        print(f"{run}: " + "; ".join(cells) + " | train episodes per window: " + " ".join(means))


if __name__ == "__main__":
    main()
