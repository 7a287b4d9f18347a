#!/usr/bin/env python3
"""The MoG critic's spread over a run: each run's `critic_std` (the mean of sqrt(Var Z(s, a)) at
the replay actions, logged since 42a13f2) and `mean_q`, averaged over the train rows of the
`--window` frames before each `--at` frame, to a CSV, and a markdown table of the mean ± std over
each label's seeds.

    python scripts/experiments/critic_std.py --label mog runs/lagstd/mog/dmc_cartpole_balance/cp3er-s[123] \\
        --label beta1 runs/lagstd/beta1/dmc_cartpole_balance/cp3er-s[123] --at 5000 10000 20000 30000 40000 \\
        --csv docs/data/critic_std.csv --commit 42a13f2

Each `--label NAME` names the run directories that follow it.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path


def windows(run: Path, at: list[int], window: int) -> dict[int, dict[str, float]]:
    """Per `at` frame: the mean critic_std, mean_q and critic_loss of the train rows in
    (at - window, at], and the eval return logged at `at` (where there is one)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    out: dict[int, dict[str, float]] = {}
    for f in at:
        train = [r for r in rows if r.get("kind") == "train" and f - window < r["frame"] <= f
                 and r.get("critic_std") is not None]
        if not train:
            continue
        cell = {k: statistics.fmean(r[k] for r in train) for k in ("critic_std", "mean_q", "critic_loss")}
        ev = [r["episode_return"] for r in rows if r.get("kind") == "eval" and r["frame"] == f]
        if ev:
            cell["eval_return"] = ev[-1]
        out[f] = cell
    return out


def parse(argv: list[str]) -> tuple[argparse.Namespace, list[tuple[str, Path]]]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--label", nargs="+", action="append", required=True, metavar="NAME DIR",
                    help="a label, then the run directories it names")
    ap.add_argument("--at", type=int, nargs="+", default=[5000, 10000, 20000, 30000, 40000])
    ap.add_argument("--window", type=int, default=2000, help="frames of train rows before each --at")
    ap.add_argument("--csv", type=Path, help="write the per-run values here")
    ap.add_argument("--commit", default="", help="the commit the runs' binary was built from")
    args = ap.parse_args(argv)
    runs: list[tuple[str, Path]] = []
    for name, *dirs in args.label:
        if not dirs:
            ap.error(f"--label {name}: no run directories after it")
        for d in dirs:
            if not (Path(d) / "metrics.jsonl").is_file():
                ap.error(f"--label {name}: {d} is not a run directory (no metrics.jsonl)")
            runs.append((name, Path(d)))
    return args, runs


def main(argv: list[str]) -> None:
    args, runs = parse(argv)
    per_run = []
    for label, run in runs:
        info = json.loads((run / "run.json").read_text())
        for f, cell in windows(run, args.at, args.window).items():
            per_run.append({"label": label, "task": info["task"], "seed": info["seed"], "frame": f,
                            "preset": info.get("preset", ""), "preset_version": info.get("preset_version", 1),
                            "commit": args.commit, **cell})
    if args.csv:
        cols = ["label", "task", "seed", "preset", "preset_version", "frame", "critic_std", "mean_q",
                "critic_loss", "eval_return", "commit"]
        with args.csv.open("w", newline="") as fh:
            fh.write("# The MoG critic's mean std and mean Q over the train rows of the "
                     f"{args.window} frames before each frame (scripts/experiments/critic_std.py)\n")
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in per_run:
                w.writerow({k: (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k, "")) for k in cols})
    labels = list(dict.fromkeys(lbl for lbl, _ in runs))
    for key in ("critic_std", "mean_q", "eval_return"):
        print(f"\n{key}, mean ± std over seeds:\n")
        print("| runs | seeds | " + " | ".join(f"{f // 1000}k" for f in args.at) + " |")
        print("|---|---|" + "---:|" * len(args.at))
        for lbl in labels:
            seeds = sorted({r["seed"] for r in per_run if r["label"] == lbl})
            cells = []
            for f in args.at:
                v = [r[key] for r in per_run if r["label"] == lbl and r["frame"] == f and key in r]
                cells.append("–" if not v else f"{statistics.fmean(v):.3g} ± {statistics.pstdev(v):.2g}")
            print(f"| {lbl} | {', '.join(map(str, seeds))} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
