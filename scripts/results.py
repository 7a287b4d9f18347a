#!/usr/bin/env python3
"""The pixel results of docs/results.md, rebuilt from the committed data in docs/data/.

    scripts/results.py export RUN_DIR [RUN_DIR ...] [--deviations auto|TEXT]
        append (or replace) the eval rows of finished or running runs in docs/data/
    scripts/results.py import-release RUN_DIR --release drqv2|cp3er --task dmc/TASK
        append (or replace) the eval rows of a run of the authors' release (scripts/experiments/release.sh)
    scripts/results.py export-windows RUN_DIR [RUN_DIR ...] [--note TEXT]
        append (or replace) the early-window figures of runs (action spread) in docs/data/action_spread.csv
    scripts/results.py build
        rewrite every generated table of docs/results.md and of the notebook's dated files
        (docs/log/*.md), and draw the figures docs/figures/data_*.png
    scripts/results.py check
        exit 1, naming the file and the table, when a generated table differs from the data

Every row names the preset its run started from and the preset's version (`preset`,
`preset_version`: `cp3er config` prints both; config.toml records them, and a config.toml without
`preset_version` is version 1): `dmc-cpu` v1 is 32x32, v2 64x64, v3 v2 with the paper's 10000
exploration frames, and the tables label its rows "`dmc-cpu` v1", "v2" or "v3", as a row's
deviations are from the preset at that version.

Generated tables sit between `<!-- BEGIN data:NAME -->` and `<!-- END data:NAME -->` in
docs/results.md and docs/log/*.md; NAME is a task (`dmc/walker_walk`) or one of OVERVIEWS:
`headline` (per DMC task and preset version: both algorithms at the preset, the published DrQ-v2
and the releases at equal frames, the floors), `coverage` (the bottom line's sentence of what ran),
`cost` (the hours of the headline's and Meta-World's runs), `metaworld`, `bandit`
(docs/figures/bandit_results.json), `frontier`, `budget` or `spread` (the early action spread of
docs/data/action_spread.csv). Each DMC task's table sets our runs beside DrQ-v2's published curve
(docs/data/drqv2_published.csv: Yarats et al. 2021, 84x84 images, their release's settings) at the
same frames; a Meta-World task's table shows the
eval success rate, beside the runs from states of docs/data/metaworld_states.csv. Means and
standard deviations are over seeds, with the population std (ddof 0), as in the published summary.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import math
import re
import statistics
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "data"
DOC = ROOT / "docs" / "results.md"
#: The notebook: dated files of diagnostics, superseded runs and the frontier, linked from DOC's end.
LOG = ROOT / "docs" / "log"
FIGURES = ROOT / "docs" / "figures"
#: The full bandit run's per-seed curves (`cp3er-bandit --seeds 5 --out docs/figures`).
BANDIT = FIGURES / "bandit_results.json"
PUBLISHED = DATA / "drqv2_published.csv"
#: Meta-World runs from states (docs/log/2026-12-14-metaworld-states.md), shown beside the pixel runs of their task.
MW_STATES = DATA / "metaworld_states.csv"
COLUMNS = ["task", "algo", "seed", "frame", "eval_return", "image_size", "preset", "preset_version",
           "render_quality", "deviations", "date", "source", "wall_s", "commit"]
#: The columns that name one run: a new export of a run replaces the rows with the same values.
RUN_KEY = ("task", "algo", "seed", "image_size", "preset", "preset_version", "render_quality", "deviations",
           "source")
#: Presets with more than one version (agent/core/src/config.rs, `Config::latest_preset_version`):
#: the tables name the version of their rows.
VERSIONED_PRESETS = {"dmc-cpu", "dmc-states"}
#: Returns of uniformly random and constant actions (scripts/experiments/random_returns.py --csv).
FLOORS = DATA / "random_returns.csv"
FLOOR_COLUMNS = ["task", "policy", "episodes", "seed", "action_repeat", "mean", "std", "max", "date"]
FLOOR_KEY = ("task", "policy", "episodes", "seed", "action_repeat")
#: Runs from states (`cp3er train --obs state`; `export` writes them here).
DMC_STATES = DATA / "dmc_states.csv"
#: The paper's state-based table (CP3ER, CPQL, DreamerV3), transcribed.
PAPER_STATES = DATA / "cp3er_paper_states.csv"
#: The state table's convention: the mean of the evaluations at these frames (DreamerV3's last
#: 10 logged points at its 500K budget), averaged over seeds.
STATES_WINDOW = tuple(range(400_000, 500_000, 10_000))
#: The 100K frames before it: the table's figure less this one's tells whether a curve still climbs.
STATES_BEFORE = tuple(range(300_000, 400_000, 10_000))
#: Early-window figures of runs' train rows (`export-windows`, scripts/experiments/window_stats.py).
SPREAD = DATA / "action_spread.csv"
#: train-row field -> the frame windows (lo, hi] whose median `export-windows` records.
WINDOWS = {
    "action_std": [(2000, 4000), (4000, 8000), (90000, 100000)],
    "action_at_bound": [(2000, 4000), (4000, 8000), (90000, 100000)],
    "critic_loss": [(1000, 2000), (7000, 8000)],
}
#: Frames of the training-episode windows (mean return per window).
EPISODE_WINDOW = 4000
#: Frames of the published-record tables (the published curves are every 20k frames).
TABLE_FRAMES = [20_000, 40_000, 60_000, 80_000, 100_000]
ALGO_NAMES = {"cp3er": "CP3ER (ours)", "drqv2": "DrQ-v2 (ours)",
              "release-cp3er": "CP3ER (authors' release)", "release-drqv2": "DrQ-v2 (release)"}
ALGO_ORDER = list(ALGO_NAMES)
MARKER = re.compile(r"<!-- BEGIN data:(?P<name>[^ ]+) -->\n(?P<body>.*?)<!-- END data:(?P=name) -->",
                    re.S)
#: Config fields that never change what is learned (bookkeeping, or the preset's name and version,
#: which have their own columns), left out of `deviations`.
BOOKKEEPING = {"name", "preset_version", "checkpoint_every_frames"}
#: Fields an algorithm does not read, left out of its runs' `deviations`.
UNREAD = {"cp3er": {"stddev_schedule", "stddev_clip"}, "drqv2": set()}


@dataclass(frozen=True)
class Setting:
    """What runs must share to be averaged: everything but the seed."""

    algo: str
    image_size: int
    preset: str
    preset_version: int
    render_quality: str
    deviations: str
    source: str


def data_file(task: str, states: bool = False) -> Path:
    """The CSV file that holds a task's rows: one per suite and observation kind."""
    suite = task.split("/", 1)[0]
    return DATA / f"{suite}_{'states' if states else 'pixels'}.csv"


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of a data CSV (lines starting with # are comments)."""
    if not path.exists():
        return []
    with path.open() as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def all_rows() -> list[dict[str, str]]:
    """The rows of every data file but the published one."""
    rows: list[dict[str, str]] = []
    for path in sorted(DATA.glob("*_pixels.csv")):
        rows += read_rows(path)
    return rows


def published() -> dict[tuple[str, int], tuple[int, float, float]]:
    """(task without suite, frame) -> (seeds, mean, std) of DrQ-v2's published curves."""
    return {(r["task"], int(r["frame"])): (int(r["seeds"]), float(r["mean"]), float(r["std"]))
            for r in read_rows(PUBLISHED)}


def metric(task: str) -> str:
    """The column a task's tables and figures show: Meta-World's eval success rate (the paper's
    measure there), else the eval return."""
    return "eval_success" if task.startswith("metaworld/") else "eval_return"


def bucket(frame: int) -> int:
    """The evaluation's nominal frame: evaluations land a few frames past it (20008 -> 20000)."""
    return int(round(frame / 1000.0)) * 1000


def by_setting(rows: list[dict[str, str]], task: str,
               column: str = "eval_return") -> dict[Setting, dict[int, dict[int, float]]]:
    """setting -> seed -> nominal frame -> `column` (eval return, or wall_s), for one task; rows
    where the column is empty are left out."""
    out: dict[Setting, dict[int, dict[int, float]]] = {}
    for r in rows:
        if r["task"] != task or not r.get(column):
            continue
        s = Setting(r["algo"], int(r["image_size"]), r["preset"], int(r["preset_version"]),
                    r["render_quality"], r["deviations"], r["source"])
        out.setdefault(s, {}).setdefault(int(r["seed"]), {})[bucket(int(r["frame"]))] = float(r[column])
    order = {a: i for i, a in enumerate(ALGO_ORDER)}
    return dict(sorted(out.items(), key=lambda kv: (order.get(kv[0].algo, 99), kv[0].source != "run",
                                                    kv[0].deviations, kv[0].preset_version)))


def mean_std(values: list[float], digits: int = 1) -> str:
    """`mean ± std` with `digits` decimals (population std)."""
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.fmean(values):.{digits}f} ± {statistics.pstdev(values):.{digits}f}"


def cell(seeds: dict[int, dict[int, float]], frame: int, digits: int = 1) -> str:
    """Mean ± std over the seeds that reached `frame`, then each seed's value."""
    have = [(s, v[frame]) for s, v in sorted(seeds.items()) if frame in v]
    if not have:
        return "–"
    text = mean_std([v for _, v in have], digits)
    if len(have) > 1:
        text += " (" + ", ".join(f"{v:.{digits}f}" for _, v in have) + ")"
    if len(have) < len(seeds):
        text += f" [{len(have)} of {len(seeds)} seeds]"
    return text


def preset_label(preset: str, version: int | str, code: bool = True) -> str:
    """A preset as the tables name it: "`dmc-cpu` v1" for a preset with versions, else "`metaworld`"
    (without the backticks when not `code`)."""
    name = f"`{preset}`" if code else preset
    return f"{name} v{version}" if preset in VERSIONED_PRESETS else name


def settings_text(s: Setting) -> str:
    """What a row's runs changed from their preset (at its version), and where their numbers come
    from."""
    parts = [preset_label(s.preset, s.preset_version),
             f"{s.render_quality} frames" if s.image_size else "from states"]
    parts.append(s.deviations.replace("; ", ", ") if s.deviations else "no other change")
    if s.source != "run":
        parts.append("*transcribed: run files not kept*")
    return "; ".join(parts)


def task_rows(rows: list[dict[str, str]], task: str) -> list[dict[str, str]]:
    """The rows a task's table and figure show: its pixel runs, and on Meta-World the runs from
    states beside them."""
    return rows + (read_rows(MW_STATES) if task.startswith("metaworld/") else [])


def task_table(rows: list[dict[str, str]], task: str, with_published: bool = True,
               frames: list[int] = TABLE_FRAMES) -> str:
    """The published-record table of one task (on Meta-World: the eval success rate) at `frames`,
    with DrQ-v2's published curve from pixels unless not `with_published`."""
    digits = 2 if metric(task) == "eval_success" else 1
    head = ("| runs | seeds | image | settings (beside the preset's, `cp3er config`) | "
            + " | ".join(f"{f // 1000}k" for f in frames) + " |\n")
    lines = [head, "|---|---|---|---|" + "---:|" * len(frames) + "\n"]
    for s, seeds in by_setting(task_rows(rows, task), task, metric(task)).items():
        cells = " | ".join(cell(seeds, f, digits) for f in frames)
        seed_list = ", ".join(str(k) for k in sorted(seeds))
        lines.append(f"| {ALGO_NAMES.get(s.algo, s.algo)} | {seed_list} | {s.image_size or 'states'} | "
                     f"{settings_text(s)} | {cells} |\n")
    pub = published() if with_published else {}
    name = task.split("/", 1)[1]
    if any((name, f) in pub for f in frames):
        n = max(pub[(name, f)][0] for f in frames if (name, f) in pub)
        cells = " | ".join(f"{pub[(name, f)][1]:.1f} ± {pub[(name, f)][2]:.1f}"
                           if (name, f) in pub else "–" for f in frames)
        lines.append(f"| DrQ-v2, published | {n} seeds | 84 | its release's settings (paper sizes) | "
                     f"{cells} |\n")
    return "".join(lines)


def reference_settings(rows: list[dict[str, str]], task: str, algo: str,
                       column: str = "eval_return") -> dict[Setting, dict[int, dict[int, float]]]:
    """The runs of `algo` on `task` exactly at their preset (no deviation, from run files), one
    setting per preset and version (oldest version first): setting -> seed -> frame -> `column`."""
    found = {s: seeds for s, seeds in by_setting(rows, task, column).items()
             if s.algo == algo and not s.deviations and s.source == "run"}
    return dict(sorted(found.items(), key=lambda kv: kv[0].preset_version))


def reference_setting(rows: list[dict[str, str]], task: str, algo: str,
                      column: str = "eval_return") -> dict[int, dict[int, float]] | None:
    """The reference runs of `algo` on `task` at the oldest preset version that has them (`dmc-cpu`
    v1 today: the runs whose wall clock is the budget of the table at equal cost), else None."""
    return next(iter(reference_settings(rows, task, algo, column).values()), None)


def floors(rows: list[dict[str, str]], action_repeat: int = 2) -> dict[str, dict[str, float]]:
    """task -> policy -> mean return per episode (FLOORS) at `action_repeat` (the pixel presets'
    2 unless told), from the most episodes recorded."""
    out: dict[str, dict[str, tuple[int, float]]] = {}
    for r in (r for r in rows if int(r["action_repeat"]) == action_repeat):
        have = out.setdefault(r["task"], {}).get(r["policy"])
        if have is None or int(r["episodes"]) > have[0]:
            out[r["task"]][r["policy"]] = (int(r["episodes"]), float(r["mean"]))
    return {t: {k: v for k, (_, v) in ps.items()} for t, ps in out.items()}


#: What each version of a preset with versions is (the bottom line of docs/results.md names them).
PRESET_VERSIONS = {("dmc-cpu", 1): "32x32 images", ("dmc-cpu", 2): "64x64 images, 2026-12-24",
                   ("dmc-cpu", 3): "v2 with the paper's 10000 exploration frames, the preset since 2026-12-25"}
#: The algorithms of our runs, as the headline names them.
OURS = ("cp3er", "drqv2")


def dmc_tasks(rows: list[dict[str, str]]) -> list[str]:
    """The DMC tasks of the data."""
    return sorted({r["task"] for r in rows if r["task"].startswith("dmc/")})


def release_settings(rows: list[dict[str, str]], task: str, release: str,
                     column: str = "eval_return") -> dict[tuple[str, int], dict[int, dict[int, float]]]:
    """The runs of an authors' release on `task` as scripts/experiments/release.sh runs it (its
    patch, nothing else), by the preset and version whose sizes they ran at."""
    return {(s.preset, s.preset_version): seeds for s, seeds in by_setting(rows, task, column).items()
            if s.algo == f"release-{release}" and s.deviations == RELEASES[release] and s.source == "run"}


def compared_frame(settings: list[dict[int, dict[int, float]]]) -> int | None:
    """The last frame of TABLE_FRAMES that every setting reached in at least one seed (None when
    one of them has not reached the first)."""
    return max((f for f in TABLE_FRAMES if all(any(f in v for v in seeds.values()) for seeds in settings)),
               default=None)


def preset_runs(rows: list[dict[str, str]], task: str,
                column: str = "eval_return") -> dict[tuple[str, int], dict[str, tuple[Setting, dict]]]:
    """(preset, version) -> algo -> (setting, seeds) of our reference runs on `task` (at the preset
    with no change, from run files), oldest version first."""
    out: dict[tuple[str, int], dict[str, tuple[Setting, dict]]] = {}
    for algo in OURS:
        for s, seeds in reference_settings(rows, task, algo, column).items():
            out.setdefault((s.preset, s.preset_version), {})[algo] = (s, seeds)
    return dict(sorted(out.items(), key=lambda kv: (kv[0][1], kv[0][0])))


def seed_text(sets: list[tuple[str, dict[int, dict[int, float]]]]) -> str:
    """The seeds of named settings: `1, 2, 3` when they share them, else each one's."""
    have = [(name, sorted(seeds)) for name, seeds in sets if seeds]
    if len({tuple(k) for _, k in have}) == 1:
        return ", ".join(map(str, have[0][1]))
    return "; ".join(f"{name} {', '.join(map(str, k))}" for name, k in have)


def headline_table(rows: list[dict[str, str]], floor_rows: list[dict[str, str]]) -> str:
    """Per DMC task and preset version: CP3ER and our DrQ-v2 at the preset (no change, from run
    files), the published DrQ-v2 mean and the authors' releases at the same frames (the last of
    TABLE_FRAMES that both of ours reached), and the floors of random and constant actions."""
    pub, low = published(), floors(floor_rows)
    out = ["| task | preset | frames | seeds | CP3ER (ours) | DrQ-v2 (ours) | DrQ-v2, published (84x84) | "
           "CP3ER, authors' release | DrQ-v2, release | random actions | best constant action |\n",
           "|---|---|---:|---|---:|---:|---:|---:|---:|---:|---:|\n"]
    for task in dmc_tasks(rows):
        releases = {a: release_settings(rows, task, a) for a in OURS}
        for pv, ours in preset_runs(rows, task).items():
            mine = [ours[a][1] if a in ours else None for a in OURS]
            rel = [releases[a].get(pv) for a in OURS]
            frame = compared_frame([s for s in mine if s])
            size = next(iter(ours.values()))[0].image_size
            seeds = seed_text([("CP3ER", mine[0]), ("DrQ-v2", mine[1])])
            if any(rel):
                seeds += "; releases " + ", ".join(map(str, sorted({k for r in rel if r for k in r})))
            p = pub.get((task.split("/", 1)[1], frame)) if frame else None
            cells = [(cell(s, frame) if frame else "–") if s else "not run" for s in mine]
            cells.append(f"{p[1]:.1f} ± {p[2]:.1f}" if p else "–")
            cells += [cell(r, frame) if r and frame else "–" for r in rel]
            f = low.get(task, {})
            const = max(((v, k.removeprefix("constant ")) for k, v in f.items() if k.startswith("constant ")),
                        default=None)
            cells += [f"{f['random']:.1f}" if "random" in f else "–", f"{const[0]:.1f} ({const[1]})" if const else "–"]
            frames = f"{frame // 1000}k" if frame else f"< {TABLE_FRAMES[0] // 1000}k"
            out.append(f"| {task} | {preset_label(*pv)}, {size}x{size} | {frames} | {seeds} | " + " | ".join(cells) + " |\n")
    return "".join(out)


def budget_only(deviations: str) -> bool:
    """Whether a run's `deviations` change only its length (`num_train_frames`), so that its
    evaluations up to that length are the preset's; free-text notes (a pause, a resume) are not
    changes of a setting."""
    return all(d.startswith("num_train_frames=") for d in settings_of(deviations))


def settings_of(deviations: str) -> list[str]:
    """The `field=value` entries of a `deviations` text, without its free-text notes."""
    return [d for d in deviations.split("; ") if "=" in d and " " not in d]


def longest_per_seed(settings: dict[Setting, dict[int, dict[int, float]]],
                     keep) -> dict[int, dict[int, float]]:
    """seed -> frame -> value over the settings `keep` accepts, one run per seed: the longest (a
    shorter run of the same seed is another run, not more of it)."""
    out: dict[int, dict[int, float]] = {}
    for st, seeds in settings.items():
        if keep(st):
            for k, v in seeds.items():
                if max(v) > max(out.get(k, {0: 0})):
                    out[k] = v
    return out


def welch_ci(a: list[float], b: list[float], level: float = 0.95) -> tuple[float, float, float] | None:
    """mean(a) - mean(b) and its `level` confidence interval by Welch's t (unequal variances;
    sample variances, Welch-Satterthwaite degrees of freedom); None with fewer than 2 values on
    a side or no spread at all."""
    from scipy import stats
    if len(a) < 2 or len(b) < 2:
        return None
    d = statistics.fmean(a) - statistics.fmean(b)
    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    if va + vb == 0:
        return None
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    h = stats.t.ppf(0.5 + level / 2, df) * math.sqrt(va + vb)
    return d, d - h, d + h


def release_check_table(rows: list[dict[str, str]]) -> str:
    """Per DMC task, authors' release and preset version: ours (the same algorithm at the preset,
    changed at most in length; of several runs of a seed, the longest) against the release run at the preset's sizes, on the seeds both
    ran, at the last of TABLE_FRAMES that every one of those seeds reached in both; the
    difference of the means with its 95% interval by Welch's t."""
    out = ["| task | preset | algorithm | frames | seeds | ours | release | ours − release (95% CI, Welch) |\n",
           "|---|---|---|---:|---|---:|---:|---:|\n"]
    for task in dmc_tasks(rows):
        settings = by_setting(rows, task, "eval_return")
        for algo in OURS:
            for pv, rel in release_settings(rows, task, algo).items():
                ours = longest_per_seed(settings, lambda st: budget_only(st.deviations) and
                                        (st.algo, st.preset, st.preset_version, st.source) == (algo, *pv, "run"))
                both = sorted(set(ours) & set(rel))
                frame = max((f for f in TABLE_FRAMES if all(f in ours[k] and f in rel[k] for k in both)),
                            default=None) if both else None
                if frame is None:
                    continue
                a, b = [ours[k][frame] for k in both], [rel[k][frame] for k in both]
                ci = welch_ci(a, b)
                diff = (f"{ci[0]:+.1f} [{ci[1]:+.1f}, {ci[2]:+.1f}]" if ci
                        else f"{statistics.fmean(a) - statistics.fmean(b):+.1f} (one seed: no interval)")
                size = next(int(r["image_size"]) for r in rows if r["task"] == task
                            and r["algo"] == f"release-{algo}" and int(r["preset_version"]) == pv[1])
                pick = lambda d: {k: d[k] for k in both}  # noqa: E731
                out.append(f"| {task} | {preset_label(*pv)}, {size}x{size} | {ALGO_NAMES[algo].split(' (')[0]} | "
                           f"{frame // 1000}k | {', '.join(map(str, both))} | {cell(pick(ours), frame)} | "
                           f"{cell(pick(rel), frame)} | {diff} |\n")
    return "".join(out)


#: `dmc-states`' versions, newest first: (version, its action repeat), as in
#: agent/core/src/config.rs (`dmc_states`).
STATES_VERSIONS = ((2, 1), (1, 2))


def states_runs(rows: list[dict[str, str]], task: str, version: int = STATES_VERSIONS[0][0]) -> dict[int, dict[int, float]]:
    """seed -> frame -> eval return of CP3ER's runs from states on `task` at `dmc-states` v`version`,
    changed at most in length (of several runs of a seed, the longest)."""
    return longest_per_seed(by_setting(rows, task, "eval_return"), lambda st: (
        (st.algo, st.preset, st.preset_version, st.source) == ("cp3er", "dmc-states", version, "run")
        and budget_only(st.deviations.removeprefix("obs=state").removeprefix("; "))))


def states_table(rows: list[dict[str, str]], paper_rows: list[dict[str, str]],
                 floor_rows: list[dict[str, str]]) -> str:
    """The paper's state-based table beside ours: per task and version of `dmc-states` (the
    newest always, an older one where it has runs), CP3ER at the preset (no change but its
    length, from run files; of several runs of a seed, the longest): the table's figure (per seed
    the mean of the evaluations at STATES_WINDOW, then mean ± std over the seeds that reached
    them, with their count where not all did), its last evaluation, and the paper's CP3ER, CPQL
    and DreamerV3, with the random-action floor at the version's action repeat; the climb is per
    seed the figure less the mean of STATES_BEFORE, then the mean over seeds. The mean row
    gives ours where every task has its figure."""
    out = ["| task | preset | seeds | frames | CP3ER (ours), 400K-490K | ours, last eval | climb over the last 100K | "
           "CP3ER (paper) | CPQL | DreamerV3 | random actions |\n", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"]
    figures: dict[int, list[float | None]] = {}
    for p in paper_rows:
        task = p["task"]
        for version, repeat in STATES_VERSIONS:
            ours = states_runs(rows, task, version)
            if not ours and version != STATES_VERSIONS[0][0]:
                continue
            seeds = ", ".join(map(str, sorted(ours))) or "not run"
            reached = min((max(v) for v in ours.values()), default=0)
            window = [statistics.fmean(v[f] for f in STATES_WINDOW) for v in ours.values()
                      if all(f in v for f in STATES_WINDOW)]
            figures.setdefault(version, []).append(statistics.fmean(window) if window else None)
            fig = mean_std(window) if window else "–"
            if window and len(window) < len(ours):
                fig += f" [{len(window)} of {len(ours)} seeds]"
            last = mean_std([v[max(v)] for v in ours.values()]) if ours else "–"
            if ours and len({max(v) for v in ours.values()}) > 1:
                last += " (seeds at different frames)"
            # per seed the figure less the mean of the 100K frames before it, then the mean
            climb = [statistics.fmean(v[f] for f in STATES_WINDOW) - statistics.fmean(v[f] for f in STATES_BEFORE)
                     for v in ours.values() if all(f in v for f in STATES_WINDOW + STATES_BEFORE)]
            rise = f"{statistics.fmean(climb):+.1f}" if climb else "–"
            rnd = floors(floor_rows, repeat).get(task, {}).get("random")
            out.append(f"| {task} | `dmc-states` v{version} | {seeds} | {f'{reached // 1000}K' if ours else '–'} | "
                       f"{fig} | {last} | {rise} | {p['cp3er']} | {p['cpql']} | {p['dreamerv3']} | "
                       f"{f'{rnd:.1f}' if rnd is not None else '–'} |\n")
    mean = lambda k: statistics.fmean(float(p[k]) for p in paper_rows)  # noqa: E731
    v = STATES_VERSIONS[0][0]
    have = figures.get(v, [])
    ours_mean = f"{statistics.fmean(have):.1f}" if have and all(x is not None for x in have) else "–"
    out.append(f"| mean | `dmc-states` v{v} | | | {ours_mean} | | | {mean('cp3er'):.1f} | {mean('cpql'):.1f} | "
               f"{mean('dreamerv3'):.1f} | |\n")
    return "".join(out)


def coverage_line(rows: list[dict[str, str]]) -> str:
    """The bottom line's sentence of what ran at each version of PRESET_VERSIONS: which of our
    algorithms, how many seeds on how many DMC tasks, to how many frames (those all seeds reached)."""
    parts = []
    for (preset, version), what in PRESET_VERSIONS.items():
        runs = {(task, algo): seeds for task in dmc_tasks(rows)
                for pv, ours in preset_runs(rows, task).items() if pv == (preset, version)
                for algo, (_, seeds) in ours.items()}
        label = f"{preset_label(preset, version)} ({what})"
        if not runs:
            parts.append(f"{label}: no runs at the preset with no change yet")
            continue
        algos = [{"cp3er": "CP3ER", "drqv2": "our DrQ-v2"}[a] for a in OURS if any(k[1] == a for k in runs)]
        counts = sorted({len(s) for s in runs.values()})
        ends = sorted({min(max(v) for v in s.values()) // 1000 for s in runs.values()})
        tasks = len({k[0] for k in runs})
        seeds = (f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}") + \
            f" seed{'s' if counts[-1] > 1 else ''}" + (" each" if len(algos) > 1 else "")
        frames = f"{ends[0]}k" if len(ends) == 1 else f"{ends[0]}k-{ends[-1]}k"
        parts.append(f"{label}: {' and '.join(algos)} at the preset with no change, {seeds} on {tasks} DMC "
                     f"task{'s' if tasks > 1 else ''}, to {frames} frames")
    return "- **Runs:** " + "; ".join(parts) + ".\n"


def cost_table(rows: list[dict[str, str]]) -> str:
    """The wall clock of the runs of the headline and Meta-World tables, per suite and preset
    version: ours (both algorithms, every task of the suite) and the releases' (from each run's
    `wall_s` at its last evaluation)."""
    groups: dict[tuple[str, str, tuple[str, int]], list[tuple[str, int, float]]] = {}
    tasks = sorted({r["task"] for r in rows if r.get("wall_s")})
    for task in tasks:
        suite = {"dmc": "DMC", "metaworld": "Meta-World"}.get(task.split("/", 1)[0], task.split("/", 1)[0])
        for pv, ours in preset_runs(rows, task, "wall_s").items():
            for _, walls in ours.values():
                groups.setdefault((suite, "CP3ER and DrQ-v2 (ours)", pv), []).extend(
                    (task, max(w), w[max(w)]) for w in walls.values())
        for a in OURS:
            for pv, walls in release_settings(rows, task, a, "wall_s").items():
                groups.setdefault((suite, "the authors' releases", pv), []).extend(
                    (task, max(w), w[max(w)]) for w in walls.values())
    out = ["| suite | whose runs | preset | tasks | runs | frames per run | h per run, median (min-max) | h in all | "
           "h of the 2 cores, two runs at a time |\n", "|---|---|---|---:|---:|---:|---:|---:|---:|\n"]
    order = {"DMC": 0, "Meta-World": 1}
    for (suite, name, pv), runs in sorted(groups.items(), key=lambda kv: (order.get(kv[0][0], 9), kv[0][2][1],
                                                                         kv[0][1] != "CP3ER and DrQ-v2 (ours)")):
        hours = [w / 3600 for _, _, w in runs]
        ends = sorted({f // 1000 for _, f, _ in runs})
        frames = f"{ends[0]}k" if len(ends) == 1 else f"{ends[0]}k-{ends[-1]}k"
        out.append(f"| {suite} | {name} | {preset_label(*pv)} | {len({t for t, _, _ in runs})} | {len(runs)} | "
                   f"{frames} | {statistics.median(hours):.2f} ({min(hours):.2f}-{max(hours):.2f}) | "
                   f"{sum(hours):.1f} | {sum(hours) / 2:.1f} |\n")
    return "".join(out)


def metaworld_table(rows: list[dict[str, str]]) -> str:
    """Per Meta-World task: the eval success rate of CP3ER and our DrQ-v2 from pixels at the preset
    (no change) and of CP3ER from states (MW_STATES), at the last of TABLE_FRAMES that the pixel
    runs reached."""
    states = read_rows(MW_STATES)
    out = ["| task | preset | frames | seeds | CP3ER, pixels (ours) | DrQ-v2, pixels (ours) | "
           "CP3ER from states (`metaworld` preset, transcribed) |\n", "|---|---|---:|---|---:|---:|---:|\n"]
    for task in sorted({r["task"] for r in rows if r["task"].startswith("metaworld/")}):
        from_states = [seeds for s, seeds in by_setting(states, task, "eval_success").items() if not s.image_size]
        for pv, ours in preset_runs(rows, task, "eval_success").items():
            mine = [ours[a][1] if a in ours else None for a in OURS]
            frame = compared_frame([s for s in mine if s])
            size = next(iter(ours.values()))[0].image_size
            seeds = seed_text([("CP3ER", mine[0]), ("DrQ-v2", mine[1])])
            if from_states:
                seeds += "; from states " + ", ".join(map(str, sorted(from_states[0])))
            cells = [(cell(s, frame, 2) if frame else "–") if s else "not run" for s in mine]
            cells.append(cell(from_states[0], frame, 2) if from_states and frame else "–")
            frames = f"{frame // 1000}k" if frame else f"< {TABLE_FRAMES[0] // 1000}k"
            out.append(f"| {task} | {preset_label(*pv)}, {size}x{size} | {frames} | {seeds} | " + " | ".join(cells) + " |\n")
    return "".join(out)


#: The bandit's methods (`cp3er-bandit`'s names) as its table names them, in its order.
BANDIT_METHODS = {"MaxEntGp": "MaxEnt GP (SAC)", "ConsistencyAc": "Consistency-AC", "MaxEntCp": "MaxEnt CP",
                  "Cp3er": "CP3ER (PPE)"}


def bandit_table(results: dict) -> str:
    """Per method of the bandit run (`cp3er-bandit`'s JSON): at the last snapshot of each seed, the
    return (mean ± std over seeds), the seeds with more than half of their sampled actions on the
    narrow or on the broad peak, the mean share on the narrow peak, the mean action std, and the
    mean training reward."""
    out = ["| method | final return (mean ± std) | seeds on narrow peak | seeds on broad peak | "
           "mass on narrow peak | action std | mean training reward |\n", "|---|---|---|---|---|---|---|\n"]
    for method, name in BANDIT_METHODS.items():
        runs = [r for r in results["runs"] if r["method"] == method]
        if not runs:
            continue
        last = [max(r["snapshots"], key=lambda x: x["step"]) for r in runs]
        n = len(runs)
        out.append(f"| {name} | {mean_std([x['expected_return'] for x in last], 3)} | "
                   f"{sum(x['frac_narrow'] > 0.5 for x in last)}/{n} | {sum(x['frac_broad'] > 0.5 for x in last)}/{n} | "
                   f"{statistics.fmean(x['frac_narrow'] for x in last):.2f} | "
                   f"{statistics.fmean(x['action_std'] for x in last):.3f} | "
                   f"{statistics.fmean(r['mean_train_reward'] for r in runs):.3f} |\n")
    return "".join(out)

@dataclass(frozen=True)
class FrontierPoint:
    """One setting of one task on the cost-return plane: the return at the last evaluation every
    seed with wall-clock times reached, and what those frames cost per 100k frames."""

    task: str
    setting: Setting
    frame: int
    returns: tuple[float, ...]
    hours_per_100k: tuple[float, ...]


def timed_tasks(rows: list[dict[str, str]]) -> list[str]:
    """The DMC tasks with runs that carry wall-clock times (`wall_s`)."""
    return sorted({r["task"] for r in rows if r.get("wall_s") and r["task"].startswith("dmc/")})


def frontier_points(rows: list[dict[str, str]]) -> list[FrontierPoint]:
    """Every (task, setting) whose runs carry wall_s, at the last frame all of those runs reached."""
    points = []
    for task in timed_tasks(rows):
        walls = by_setting(rows, task, "wall_s")
        for s, seeds in by_setting(rows, task).items():
            timed = walls.get(s)
            if not timed:
                continue
            frame = min(max(v) for v in timed.values())
            have = [(seeds[k][frame], timed[k][frame]) for k in sorted(timed) if frame in seeds.get(k, {})]
            points.append(FrontierPoint(task, s, frame, tuple(v for v, _ in have),
                                        tuple(w * 100_000 / frame / 3600 for _, w in have)))
    return points


def frontier_table(rows: list[dict[str, str]]) -> str:
    """The CPU frontier: hours per 100k frames against the eval return, beside the published mean."""
    pub = published()
    out = ["| task | runs | image | settings (beside the preset's) | frames | return | DrQ-v2 published "
           "at those frames | h per 100k frames, median (min-max) |\n",
           "|---|---|---:|---|---:|---:|---:|---:|\n"]
    for p in frontier_points(rows):
        h = p.hours_per_100k
        cost = f"{statistics.median(h):.2f}" + (f" ({min(h):.2f}-{max(h):.2f})" if len(h) > 1 else "")
        ret = mean_std(list(p.returns)) + (" (" + ", ".join(f"{v:.1f}" for v in p.returns) + ")"
                                           if len(p.returns) > 1 else "")
        q = pub.get((p.task.split("/", 1)[1], p.frame))
        out.append(f"| {p.task} | {ALGO_NAMES.get(p.setting.algo, p.setting.algo)}, "
                   f"{len(p.returns)} seed{'s' if len(p.returns) > 1 else ''} | {p.setting.image_size} | "
                   f"{settings_text(p.setting)} | {p.frame // 1000}k | {ret} | "
                   f"{f'{q[1]:.1f} ± {q[2]:.1f}' if q else '–'} | {cost} |\n")
    return "".join(out)


def within_budget(seeds: dict[int, dict[int, float]], walls: dict[int, dict[int, float]],
                  seconds: float) -> list[tuple[float, int]]:
    """Each timed seed's (return, frame) at its last evaluation within `seconds` of wall clock."""
    out = []
    for k in sorted(walls):
        inside = [f for f, w in walls[k].items() if w <= seconds and f in seeds.get(k, {})]
        if inside:
            out.append((seeds[k][max(inside)], max(inside)))
    return out


def budget_table(rows: list[dict[str, str]]) -> str:
    """The frontier at equal cost: each timed setting's return within the wall clock that the
    same algorithm's 100k-frame runs at the preset took on the same task (their median)."""
    out = ["| task | runs | image | settings (beside the preset's) | budget: the preset's 100k frames, "
           "h | return within it (frames) |\n", "|---|---|---:|---|---:|---:|\n"]
    for task in timed_tasks(rows):
        walls = by_setting(rows, task, "wall_s")
        budget = {}
        for algo in ("cp3er", "drqv2"):
            finals = [w[100_000] for w in (reference_setting(rows, task, algo, "wall_s") or {}).values()
                      if 100_000 in w]
            if finals:
                budget[algo] = statistics.median(finals)
        for s, seeds in by_setting(rows, task).items():
            spent = budget.get(s.algo.removeprefix("release-"))
            got = within_budget(seeds, walls[s], spent) if spent is not None and s in walls else []
            if not got:
                continue
            frames = sorted({f // 1000 for _, f in got})
            span = f"{frames[0]}k" if len(frames) == 1 else f"{frames[0]}-{frames[-1]}k"
            # A run that ended well inside the budget: its last return, and when it stopped.
            end = max(max(w.values()) for w in walls[s].values())
            short = f"; ended at {end / 3600:.2f} h" if end < 0.9 * spent else ""
            out.append(f"| {task} | {ALGO_NAMES.get(s.algo, s.algo)}, {len(got)} "
                       f"seed{'s' if len(got) > 1 else ''} | {s.image_size} | {settings_text(s)} | "
                       f"{spent / 3600:.2f} | {mean_std([v for v, _ in got])} ({span}{short}) |\n")
    return "".join(out)


def draw_frontier(rows: list[dict[str, str]], path: Path) -> None:
    """Return against hours per 100k frames, one marker per (task, setting): the seeds' mean
    and min-max on both axes; the published DrQ-v2 mean at the same frames as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = frontier_points(rows)
    tasks = sorted({p.task for p in points})
    fig, axes = plt.subplots(1, max(1, len(tasks)), figsize=(6.5 * max(1, len(tasks)), 4.2), dpi=110,
                             squeeze=False)
    pub = published()
    for ax, task in zip(axes[0], tasks):
        drawn: set[int] = set()
        for p in (q for q in points if q.task == task):
            x, y = statistics.median(p.hours_per_100k), statistics.fmean(p.returns)
            ax.errorbar([x], [y], xerr=[[x - min(p.hours_per_100k)], [max(p.hours_per_100k) - x]],
                        yerr=[[y - min(p.returns)], [max(p.returns) - y]], fmt="o", capsize=3,
                        label=f"{ALGO_NAMES.get(p.setting.algo, p.setting.algo)}, "
                              f"{preset_label(p.setting.preset, p.setting.preset_version, code=False)}, "
                              f"{p.setting.image_size}px "
                              f"{p.setting.render_quality}, {p.frame // 1000}k frames"
                              + "".join(f", {d}" for d in changed_fields(p.setting.deviations)))
            q = pub.get((task.split("/", 1)[1], p.frame))
            if q and p.frame not in drawn:
                drawn.add(p.frame)
                ax.axhline(q[1], color="0.5", ls="--", lw=0.8)
                ax.annotate(f"published, {p.frame // 1000}k: {q[1]:.0f}", (1.0, q[1]), xycoords=("axes fraction", "data"),
                            ha="right", va="bottom", fontsize=7, color="0.35")
        ax.set_xlabel("hours per 100k frames (wall clock, 2-core CPU, shared)")
        ax.set_ylabel("eval episode return")
        ax.set_title(f"{task} from pixels: cost against return (dashed: DrQ-v2 published)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="upper center", bbox_to_anchor=(0.5, -0.2))
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def changed_fields(deviations: str) -> list[str]:
    """The config fields of a `deviations` text that alter what is learned (not a run's length or
    evaluation schedule, nor its image, which the tables show apart, nor the free-text notes)."""
    skip = ("num_train_frames=", "eval_every_frames=", "eval_episodes=", "image_size=", "render_quality=")
    return [d for d in settings_of(deviations) if not d.startswith(skip)]


#: The markers that are not a task's name -> their table; a task's marker gets `task_table`.
OVERVIEWS = {
    "headline": lambda rows: headline_table(rows, read_rows(FLOORS)),
    "coverage": coverage_line,
    "cost": cost_table,
    "metaworld": metaworld_table,
    "bandit": lambda rows: bandit_table(json.loads(BANDIT.read_text())),
    "frontier": frontier_table,
    "budget": budget_table,
    "spread": lambda rows: spread_table(read_rows(SPREAD)),
    "release-check": release_check_table,
    "states": lambda rows: states_table(read_rows(DMC_STATES), read_rows(PAPER_STATES), read_rows(FLOORS)),
}


def generated(name: str, rows: list[dict[str, str]]) -> str:
    """The text a marker named `name` holds: an overview's, `states:TASK`'s (the task's runs from
    states; `states:TASK@10k,20k` at those frames), or a task's table of pixel runs."""
    if name.startswith("states:"):
        task, _, at = name.removeprefix("states:").partition("@")
        frames = [int(f.removesuffix("k")) * 1000 for f in at.split(",")] if at else TABLE_FRAMES
        return task_table(read_rows(DMC_STATES), task, with_published=False, frames=frames)
    return OVERVIEWS[name](rows) if name in OVERVIEWS else task_table(rows, name)


def rebuild(doc: str, rows: list[dict[str, str]]) -> str:
    """The doc with every generated table rewritten from `rows`."""
    return MARKER.sub(lambda m: f"<!-- BEGIN data:{m['name']} -->\n{generated(m['name'], rows)}"
                      f"<!-- END data:{m['name']} -->", doc)


def stale_tables(doc: str, rows: list[dict[str, str]]) -> list[str]:
    """Names of the generated tables whose text differs from what the data gives."""
    return [m["name"] for m in MARKER.finditer(doc) if m["body"] != generated(m["name"], rows)]


def docs() -> list[Path]:
    """The files with generated tables: docs/results.md, then the notebook's dated files."""
    return [DOC, *sorted(LOG.glob("*.md"))]


def stale_docs(rows: list[dict[str, str]]) -> dict[Path, list[str]]:
    """file -> the names of its generated tables that differ from what the data gives (files
    whose tables all match are left out)."""
    out = {path: stale_tables(path.read_text(), rows) for path in docs()}
    return {path: names for path, names in out.items() if names}


def figure_of(name: str) -> tuple[Path, object] | None:
    """The figure a marker's table has (its path, and a function of the rows that draws it
    there), or None: a task's curves, the headline's and Meta-World's panels, the frontier."""
    if name in ("headline", "metaworld", "frontier", "states"):
        draw_it = {"headline": draw_headline, "metaworld": draw_metaworld, "frontier": draw_frontier,
                   "states": draw_states}[name]
        return FIGURES / f"data_{name}.png", draw_it
    if name in OVERVIEWS or name.startswith("states:"):
        return None
    return FIGURES / f"data_{name.replace('/', '_')}.png", lambda rows, path: draw(rows, name, path)


def draw_published(ax, task: str) -> None:
    """DrQ-v2's published curve of a DMC task on `ax`: its mean, and mean ± std as a grey band."""
    name = task.split("/", 1)[1]
    pub = sorted((f, m, s) for (t, f), (_, m, s) in published().items() if t == name and f <= TABLE_FRAMES[-1])
    if pub:
        f, m, s = zip(*pub)
        ax.fill_between(f, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)],
                        color="0.8", label="DrQ-v2 published, mean ± std (84x84)")
        ax.plot(f, m, color="0.45", lw=1.2)


def draw_setting(ax, seeds: dict[int, dict[int, float]], label: str, until: int = TABLE_FRAMES[-1],
                 **style) -> None:
    """One setting's curve on `ax` up to frame `until`: the mean over seeds at each frame, and a
    band from the min to the max."""
    frames = sorted({f for v in seeds.values() for f in v if f <= until})
    vals = [[v[f] for v in seeds.values() if f in v] for f in frames]
    line, = ax.plot(frames, [statistics.fmean(v) for v in vals], lw=1.6, label=label, **style)
    ax.fill_between(frames, [min(v) for v in vals], [max(v) for v in vals], color=line.get_color(), alpha=0.15)


def frames_axis(ax, ylabel: str) -> None:
    """Frames on x (in thousands), `ylabel` on y, a light grid."""
    import matplotlib.ticker

    ax.set_xlabel("environment frames")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
    ax.grid(alpha=0.3)


def draw(rows: list[dict[str, str]], task: str, path: Path) -> None:
    """Eval return (Meta-World: success rate) against frames: each setting's mean over seeds
    (band: min to max), and the published DrQ-v2 mean ± std as a grey band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    draw_published(ax, task)
    settings = by_setting(task_rows(rows, task), task, metric(task))
    for s, seeds in settings.items():
        label = (f"{ALGO_NAMES.get(s.algo, s.algo)}, seeds {', '.join(map(str, sorted(seeds)))}, "
                 + (f"{s.image_size}px" if s.image_size else "from states"))
        if s.preset in VERSIONED_PRESETS:
            label += f", {preset_label(s.preset, s.preset_version, code=False)}"
        dev = s.deviations if s.image_size else "; ".join(d for d in changed_fields(s.deviations) if d != "obs=state")
        if dev:
            label += ", " + dev.replace("stddev_schedule=", "noise ")
        if s.source != "run":
            label += " (transcribed)"
        draw_setting(ax, seeds, label)
    frames_axis(ax, "eval success rate" if metric(task) == "eval_success" else "eval episode return")
    ax.set_title(f"{task} from pixels" + (" (and from states)" if any(not s.image_size for s in settings) else ""))
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def panels(n: int):
    """A figure of `n` panels, three to a row, and its axes (the unused ones hidden)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, max(1, n))
    rows = -(-max(1, n) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 3.9 * rows), dpi=100, squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    return fig, list(axes.flat)


def finish_panel(ax, title: str, random: float | None) -> None:
    """A return panel's last touches: random actions' return (black dotted) where known, the
    frames axis, `title` and the legend."""
    if random is not None:
        ax.axhline(random, color="k", ls=":", lw=1.2, label="random actions")
    frames_axis(ax, "eval episode return")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=6, loc="upper left")


def draw_headline(rows: list[dict[str, str]], path: Path) -> None:
    """The headline's figure, a panel per DMC task: CP3ER and our DrQ-v2 at the preset (each
    version; mean over seeds, band min to max), the authors' releases where they ran (dashed), the
    published DrQ-v2 mean ± std (grey band) and the return of random actions (black dotted)."""
    import matplotlib.pyplot as plt

    tasks = dmc_tasks(rows)
    low = floors(read_rows(FLOORS))
    colours = {"cp3er": "tab:blue", "drqv2": "tab:orange", "release-cp3er": "tab:cyan", "release-drqv2": "tab:red"}
    fig, axes = panels(len(tasks))
    for ax, task in zip(axes, tasks):
        draw_published(ax, task)
        for (preset, version), ours in preset_runs(rows, task).items():
            dashes = {} if version == 1 else {"ls": "-."}
            for algo, (s, seeds) in ours.items():
                draw_setting(ax, seeds, f"{ALGO_NAMES[algo]}, {preset_label(preset, version, code=False)}, "
                             f"{s.image_size}px, seeds {', '.join(map(str, sorted(seeds)))}",
                             color=colours[algo], **dashes)
        for algo in OURS:
            for (preset, version), seeds in release_settings(rows, task, algo).items():
                draw_setting(ax, seeds, f"{ALGO_NAMES['release-' + algo]}, {preset_label(preset, version, code=False)} "
                             f"sizes, seeds {', '.join(map(str, sorted(seeds)))}", color=colours["release-" + algo], ls="--")
        finish_panel(ax, f"{task} from pixels", low.get(task, {}).get("random"))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_states(rows: list[dict[str, str]], path: Path) -> None:
    """The state table's figure, a panel per task of the paper's table: CP3ER at each version of
    `dmc-states` that has runs (mean over seeds, band min to max), the paper's CP3ER and CPQL
    figures (dashed), the 400K-490K window they are read over (shaded) and random actions' return
    at the newest version's action repeat (black dotted)."""
    import matplotlib.pyplot as plt

    paper = read_rows(PAPER_STATES)
    states = read_rows(DMC_STATES)
    low = floors(read_rows(FLOORS), STATES_VERSIONS[0][1])
    fig, axes = panels(len(paper))
    for ax, p in zip(axes, paper):
        task = p["task"]
        for (version, repeat), colour in zip(STATES_VERSIONS, ("tab:blue", "tab:orange")):
            ours = states_runs(states, task, version)
            if ours:
                draw_setting(ax, ours, f"CP3ER (ours), dmc-states v{version} (action repeat {repeat}), "
                             f"seed{'s' if len(ours) > 1 else ''} {', '.join(map(str, sorted(ours)))}",
                             until=500_000, color=colour)
        ax.axhline(float(p["cp3er"]), color="tab:blue", ls="--", lw=1, label=f"CP3ER (paper) {p['cp3er']}")
        ax.axhline(float(p["cpql"]), color="tab:green", ls="--", lw=1, label=f"CPQL (paper) {p['cpql']}")
        ax.axvspan(STATES_WINDOW[0], STATES_WINDOW[-1], color="0.9", zorder=0)
        ax.set_xlim(0, 500_000)
        ax.set_ylim(0, 1000)
        finish_panel(ax, f"{task} from states", low.get(task, {}).get("random"))
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def draw_metaworld(rows: list[dict[str, str]], path: Path) -> None:
    """Meta-World's figure, a panel per task: the eval success rate of CP3ER and our DrQ-v2 from
    pixels at the preset (mean over seeds, band min to max), and of CP3ER from states (dashed)."""
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows if r["task"].startswith("metaworld/")})
    states = read_rows(MW_STATES)
    fig, axes = panels(len(tasks))
    for ax, task in zip(axes, tasks):
        for (preset, version), ours in preset_runs(rows, task, "eval_success").items():
            for algo, (s, seeds) in ours.items():
                draw_setting(ax, seeds, f"{ALGO_NAMES[algo]}, pixels ({preset_label(preset, version, code=False)}, "
                             f"{s.image_size}px), seeds {', '.join(map(str, sorted(seeds)))}")
        for s, seeds in by_setting(states, task, "eval_success").items():
            if not s.image_size:
                draw_setting(ax, seeds, f"{ALGO_NAMES.get(s.algo, s.algo)}, from states ({s.preset}), seeds "
                             f"{', '.join(map(str, sorted(seeds)))} (transcribed)", ls="--")
        frames_axis(ax, "eval success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(task, fontsize=10)
        ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def deviations_of(run: Path, task: str, preset: str, version: int, algo: str, cp3er: Path) -> str:
    """Fields where the run's config.toml differs from what `cp3er config` gives its task,
    preset at the run's version (`--preset NAME@VERSION`) and algorithm."""
    out = subprocess.run([str(cp3er), "config", "--task", task, "--preset", f"{preset}@{version}", "--algo",
                          algo, "--obs", "pixels"], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        sys.exit(f"`cp3er config` failed ({out.stderr.strip()}): pass --deviations TEXT")
    want = tomllib.loads(out.stdout)
    have = tomllib.loads((run / "config.toml").read_text())
    skip = BOOKKEEPING | UNREAD.get(algo, set())
    # A budget that `train --resume --frames N` raised to the preset's is the preset's: the
    # budget only says where a run stops, and config.toml keeps the first one.
    last = max((e["frame"] for e in metrics_rows(run, "eval")), default=0)
    if have.get("num_train_frames", 0) < want.get("num_train_frames", 0) <= last:
        skip = skip | {"num_train_frames"}
    diff = [f"{k}={have[k]}" for k in sorted(have) if k not in skip and have[k] != want.get(k)]
    return "; ".join(d.replace(" ", "") for d in diff)


def run_columns(run: Path, deviations: str, cp3er: Path, note: str, as_version: int | None = None) -> dict[str, str]:
    """The columns every data row of a run folder shares: what ran (task, algo, seed, sizes,
    preset and its version: config.toml's `preset_version`, 1 where the file predates it, or
    `as_version`), where it differs from its preset at that version (`deviations`: 'auto' asks
    `cp3er config`), and the date of its last metrics row. A run from states has image_size 0,
    render_quality "-" and `obs=state` first among its deviations, as the rows of
    dmc_states.csv."""
    info = json.loads((run / "run.json").read_text())
    cfg = tomllib.loads((run / "config.toml").read_text())
    task, algo, version = info["task"], cfg.get("algo", "cp3er"), int(cfg.get("preset_version", 1))
    if as_version is not None:
        # A run started at an earlier version with the `--set` overrides that a later version
        # made its defaults: its deviations are counted from that later version.
        version = as_version
    dev = deviations if deviations != "auto" else deviations_of(run, task, cfg["name"], version, algo, cp3er)
    states = info.get("obs") == "state"
    if states:
        dev = "; ".join(x for x in ("obs=state", dev) if x)
    when = dt.datetime.fromtimestamp((run / "metrics.jsonl").stat().st_mtime, dt.timezone.utc)
    return {"task": task, "algo": algo, "seed": str(int(info["seed"])),
            "image_size": "0" if states else str(info["image_size"]), "preset": cfg["name"],
            "preset_version": str(version),
            "render_quality": "-" if states else str(info.get("render_quality", "suite")),
            "deviations": "; ".join(x for x in (dev, note) if x), "date": when.date().isoformat(),
            "source": "run"}


def metrics_rows(run: Path, kind: str) -> list[dict]:
    """The rows of one kind ("train" or "eval") of a run's metrics.jsonl."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()
            if line.strip() and f'"{kind}"' in line]
    return [r for r in rows if r.get("kind") == kind]


def head_commit() -> str:
    """The checkout's commit (short), the default `commit` of exported rows."""
    out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                         check=False)
    return out.stdout.strip()


def export(runs: list[Path], deviations: str, cp3er: Path, note: str = "", commit: str = "",
           as_version: int | None = None) -> None:
    """Append the eval rows of `runs` to their data files, replacing earlier rows of the same runs;
    `commit` is the commit the runs' binary was built from; `as_version`: see `run_columns`."""
    for run in runs:
        base = {**run_columns(run, deviations, cp3er, note, as_version), "commit": commit}
        task = base["task"]
        evals = metrics_rows(run, "eval")
        new = [{**base, "frame": str(e["frame"]), "eval_return": f"{e['episode_return']:.2f}",
                "wall_s": f"{e['wall_time']:.0f}"} for e in evals]
        if task.startswith("metaworld/"):
            for r, e in zip(new, evals):
                r["eval_success"] = "" if e.get("success_rate") is None else f"{e['success_rate']:.2f}"
        path = data_file(task, states=base["image_size"] == "0")
        write_rows(path, new, COLUMNS + (["eval_success"] if task.startswith("metaworld/") else []))
        print(f"{run}: {len(new)} eval rows -> {path.relative_to(ROOT)} (deviations: {base['deviations'] or 'none'})")


def window_name(key: str, lo: int, hi: int) -> str:
    """The column of a window's median: `action_std_4k_8k` for action_std over (4000, 8000]."""
    return f"{key}_{lo // 1000}k_{hi // 1000}k"


def window_medians(train: list[dict]) -> dict[str, float | None]:
    """`FIELD_LOk_HIk` -> the median of FIELD over the train rows with LO < frame <= HI, for each
    window of WINDOWS (None where no row of the window has the field)."""
    out: dict[str, float | None] = {}
    for key, windows in WINDOWS.items():
        for lo, hi in windows:
            xs = [r[key] for r in train if lo < r["frame"] <= hi and key in r]
            out[window_name(key, lo, hi)] = statistics.median(xs) if xs else None
    return out


def episode_means(train: list[dict], width: int = EPISODE_WINDOW) -> list[float]:
    """The mean training-episode return of each `width`-frame window that holds an episode end."""
    episodes = [r for r in train if "episode_return" in r]
    last = max((r["frame"] for r in episodes), default=0)
    means = []
    for hi in range(width, last + width, width):
        xs = [r["episode_return"] for r in episodes if hi - width < r["frame"] <= hi]
        if xs:
            means.append(statistics.mean(xs))
    return means


SPREAD_FIGURES = [window_name(k, lo, hi) for k, ws in WINDOWS.items() for lo, hi in ws]
SPREAD_COLUMNS = ["task", "algo", "seed", "image_size", "preset", "preset_version", "render_quality",
                  "deviations", "date", "source", "frames", *SPREAD_FIGURES, "train_returns"]


def export_windows(runs: list[Path], cp3er: Path, note: str = "", as_version: int | None = None) -> None:
    """Append (or replace) one row per run in SPREAD: its early-window medians and its
    training-episode window means (`as_version`: see `run_columns`)."""
    for run in runs:
        train = metrics_rows(run, "train")
        row = run_columns(run, "auto", cp3er, note, as_version)
        row["frames"] = str(max((r["frame"] for r in train), default=0))
        for k, v in window_medians(train).items():
            row[k] = "" if v is None else f"{v:.3f}"
        row["train_returns"] = " ".join(f"{m:.1f}" for m in episode_means(train))
        write_rows(SPREAD, [row], SPREAD_COLUMNS)
        print(f"{run}: early windows -> {SPREAD.relative_to(ROOT)} (deviations: {row['deviations'] or 'none'})")


def spread_table(rows: list[dict[str, str]]) -> str:
    """Per run of SPREAD: the medians of `action_std` and `action_at_bound` (the share of action
    components at a bound) over the windows of WINDOWS, and its first training-episode window
    means."""
    figures = [f for f in SPREAD_FIGURES if f.startswith(("action_std", "action_at_bound"))]
    names = [f.replace("action_at_bound", "at bound").replace("action_std", "action std")
             .replace("_", " ", 1).replace("k_", "k-") for f in figures]
    order = {a: i for i, a in enumerate(ALGO_ORDER)}
    rows = sorted(rows, key=lambda r: (r["task"], int(r["seed"]), order.get(r["algo"], 99), int(r["image_size"]),
                                       bool(changed_fields(r["deviations"])), r["deviations"]))
    out = ["| task | seed | algo | image | settings (beside the preset's) | frames | " + " | ".join(names)
           + f" | training return per {EPISODE_WINDOW // 1000}k frames, first 2 windows |\n",
           "|---|---:|---|---:|---|---:|" + "---:|" * len(figures) + "---|\n"]
    for r in rows:
        first = " ".join(r["train_returns"].split()[:2]) or "–"
        changed = ", ".join(changed_fields(r["deviations"])) or "no other change"
        cells = " | ".join(f"{float(r[f]):.2f}" if r.get(f) else "–" for f in figures)
        out.append(f"| {r['task']} | {r['seed']} | {ALGO_NAMES.get(r['algo'], r['algo'])} | "
                   f"{r['image_size']} | {preset_label(r['preset'], r['preset_version'])}; {changed} | "
                   f"{r['frames']} | {cells} | {first} |\n")
    return "".join(out)


#: What a release run is, beside dmc-cpu: the code and the patch (scripts/experiments/release.sh).
RELEASES = {
    "drqv2": "facebookresearch/drqv2@c0c650b with scripts/experiments/release/drqv2.patch",
    "cp3er": "jzndd/CP3ER@1c63a42 with scripts/experiments/release/cp3er.patch",
}


def write_rows(path: Path, new: list[dict[str, str]], columns: list[str],
               key: tuple[str, ...] = RUN_KEY) -> None:
    """Rewrites `path` with its comment header, its rows of other runs, then `new` (rows of one
    run, the same `key` values: an earlier export of the same run is replaced)."""
    header = [line for line in path.read_text().splitlines(keepends=True)
              if line.startswith("#")] if path.exists() else []
    old = [r for r in read_rows(path) if tuple(r[k] for k in key) != tuple(new[0][k] for k in key)] \
        if new else read_rows(path)
    with path.open("w", newline="") as f:
        f.writelines(header)
        w = csv.DictWriter(f, fieldnames=columns, lineterminator="\n", extrasaction="ignore")
        w.writeheader()
        w.writerows(old + new)


def import_release(run: Path, release: str, task: str, commit: str = "") -> None:
    """Append the eval rows of a release run (its eval.csv, seed from its .hydra/config.yaml);
    `commit` is this repository's commit whose release.sh and patch ran it."""
    if not (run / ".hydra" / "config.yaml").is_file() or not (run / "eval.csv").is_file():
        sys.exit(f"{run}: no .hydra/config.yaml and eval.csv: not a run of the release's train.py")
    cfg = (run / ".hydra" / "config.yaml").read_text()
    seed = re.search(r"^seed: (\d+)$", cfg, re.M)
    name = re.search(r"^task_name: (\S+)$", cfg, re.M)
    if seed is None or name is None or f"dmc/{name[1]}" != task:
        sys.exit(f"{run}: .hydra/config.yaml names no seed, or a task other than {task}")
    # The settings release.sh ran it at, recorded as `+cp3er_*` Hydra keys; the preset's version
    # as `+cp3er_preset_version`, 1 where the run predates it.
    ours = {k: re.search(rf"^cp3er_{k}: (\S+)$", cfg, re.M) for k in ("image_size", "preset", "render_quality")}
    missing = [f"cp3er_{k}" for k, v in ours.items() if v is None]
    if missing:
        sys.exit(f"{run}: .hydra/config.yaml lacks {', '.join(missing)}: not run by scripts/experiments/release.sh")
    version = re.search(r"^cp3er_preset_version: (\d+)$", cfg, re.M)
    when = dt.datetime.fromtimestamp((run / "eval.csv").stat().st_mtime, dt.timezone.utc)
    new = [{"task": task, "algo": f"release-{release}", "seed": seed[1], "frame": r["frame"],
            "eval_return": f"{float(r['episode_reward']):.2f}", "image_size": ours["image_size"][1],
            "preset": ours["preset"][1], "preset_version": version[1] if version else "1",
            "render_quality": ours["render_quality"][1],
            "deviations": RELEASES[release],
            "date": when.date().isoformat(), "source": "run",
            "wall_s": f"{float(r['total_time']):.0f}", "commit": commit}
           for r in read_rows(run / "eval.csv") if int(r["frame"]) > 0]
    path = data_file(task)
    write_rows(path, new, COLUMNS)
    print(f"{run}: {len(new)} eval rows -> {path.relative_to(ROOT)} ({RELEASES[release]})")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="append runs' eval rows to docs/data/")
    e.add_argument("runs", nargs="+", type=Path)
    e.add_argument("--deviations", default="auto",
                   help="'auto' (diff against `cp3er config`) or the text to record")
    e.add_argument("--cp3er", type=Path, default=ROOT / "target" / "release" / "cp3er")
    e.add_argument("--note", default="", help="appended to the deviations (e.g. 'stopped at 26564 frames')")
    e.add_argument("--commit", default=None, help="the commit the runs' binary was built from (default: HEAD)")
    e.add_argument("--as-version", type=int, default=None,
                   help="count deviations from this version of the run's preset (a run started at an earlier "
                        "version with the overrides that this one made defaults)")
    w = sub.add_parser("export-windows", help="append runs' early-window figures to docs/data/action_spread.csv")
    w.add_argument("runs", nargs="+", type=Path)
    w.add_argument("--cp3er", type=Path, default=ROOT / "target" / "release" / "cp3er")
    w.add_argument("--note", default="", help="appended to the deviations")
    w.add_argument("--as-version", type=int, default=None, help="as for export")
    r = sub.add_parser("import-release", help="append a release run's eval rows to docs/data/")
    r.add_argument("run", type=Path)
    r.add_argument("--release", choices=sorted(RELEASES), required=True)
    r.add_argument("--task", required=True, help="e.g. dmc/cartpole_balance")
    r.add_argument("--commit", default=None, help="the commit whose release.sh ran it (default: HEAD)")
    sub.add_parser("build", help="rewrite the generated tables and figures")
    sub.add_parser("check", help="exit 1 when a generated table differs from the data")
    a = p.parse_args()
    rows = all_rows()
    if a.cmd == "export":
        export(a.runs, a.deviations, a.cp3er, a.note, a.commit or head_commit(), a.as_version)
    elif a.cmd == "export-windows":
        export_windows(a.runs, a.cp3er, a.note, a.as_version)
    elif a.cmd == "import-release":
        import_release(a.run, a.release, a.task, a.commit or head_commit())
    elif a.cmd == "build":
        drawn: set[Path] = set()
        for path in docs():
            doc = path.read_text()
            path.write_text(rebuild(doc, rows))
            for m in MARKER.finditer(doc):
                figure = figure_of(m["name"])
                if figure and figure[0] not in drawn:
                    figure[1](rows, figure[0])
                    drawn.add(figure[0])
                    print(f"wrote {figure[0].relative_to(ROOT)}")
            print(f"rebuilt {len(list(MARKER.finditer(doc)))} tables of {path.relative_to(ROOT)}")
    else:
        stale = stale_docs(rows)
        for path, names in stale.items():
            print(f"{path.relative_to(ROOT)}: tables differ from docs/data: {', '.join(names)}; "
                  "run scripts/results.py build", file=sys.stderr)
        if stale:
            return 1
        count = sum(len(list(MARKER.finditer(path.read_text()))) for path in docs())
        print(f"{count} generated tables in {len(docs())} files match docs/data")
    return 0


if __name__ == "__main__":
    sys.exit(main())
