"""The README shows what the project really has: the Python example is the one the client tests
run, and the two opening commands are the scripts CI runs."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from cli_support import ROOT


def test_readme_python_example_is_the_tested_quickstart() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    quickstart = (ROOT / "clients" / "python" / "examples" / "quickstart.py").read_text()
    assert blocks and blocks[0].strip() == quickstart.strip()


def test_readme_opens_with_the_two_commands_ci_runs() -> None:
    readme = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", readme, re.S)
    assert first
    commands = [line.split("#")[0].strip() for line in first.group(1).splitlines() if line.strip()]
    assert commands == ["./scripts/train.sh", "./scripts/test.sh"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "./scripts/test.sh" in ci
    train = (ROOT / "scripts" / "train.sh").read_text()
    assert "--task dmc/cheetah_run" in train and "scripts/setup.sh" in train


def _results_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("results", ROOT / "scripts" / "results.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["results"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_results_tables_are_what_the_committed_data_gives() -> None:
    results = _results_module()
    names = {path.name: [m["name"] for m in results.MARKER.finditer(path.read_text())] for path in results.docs()}
    assert {"coverage", "headline", "cost", "metaworld", "bandit"} <= set(names["results.md"])
    assert "dmc/walker_walk" in names["2026-12-21-dmc-pixels-v1.md"] and "frontier" in names["2026-12-22-frontier.md"]
    assert results.stale_docs(results.all_rows()) == {}


def test_a_results_table_that_differs_from_the_data_is_caught() -> None:
    results = _results_module()
    rows = results.all_rows()
    doc = results.rebuild((results.LOG / "2026-12-21-dmc-pixels-v1.md").read_text(), rows)
    assert results.stale_tables(doc, rows) == []
    # One eval return changed in the data: the table of its task (and only it) is stale.
    i = next(i for i, r in enumerate(rows) if r["task"] == "dmc/walker_walk" and r["frame"] == "20000")
    changed = [dict(r) for r in rows]
    changed[i]["eval_return"] = str(float(changed[i]["eval_return"]) + 1.0)
    assert results.stale_tables(doc, changed) == ["dmc/walker_walk"]


def test_results_cells_are_mean_and_population_std_over_seeds() -> None:
    results = _results_module()
    # 199.9, 241.7, 220.0: mean 220.53, population std sqrt(874.05 / 3) = 17.07
    seeds = {1: {100_000: 199.9}, 2: {100_000: 241.7}, 3: {100_000: 220.0, 20_000: 5.0}}
    assert results.cell(seeds, 100_000) == "220.5 ± 17.1 (199.9, 241.7, 220.0)"
    assert results.cell(seeds, 20_000) == "5.0 [1 of 3 seeds]"
    assert results.cell(seeds, 40_000) == "–"
    assert results.bucket(20_008) == 20_000 and results.bucket(99_996) == 100_000


def _row(seed: int, frame: int, ret: float, wall: str, algo: str = "drqv2") -> dict[str, str]:
    return {"task": "dmc/cartpole_balance", "algo": algo, "seed": str(seed), "frame": str(frame),
            "eval_return": str(ret), "image_size": "32", "preset": "dmc-cpu", "preset_version": "1",
            "render_quality": "fast", "deviations": "", "date": "2026-12-21", "source": "run",
            "wall_s": wall}


def test_frontier_point_is_the_last_frame_every_timed_seed_reached() -> None:
    results = _results_module()
    # Seed 1 reached 40k frames, seed 2 only 20k: the point is at 20k, with each seed's return
    # there and its hours per 100k frames: 720 s / 20k frames -> 1.0 h, 900 s -> 1.25 h.
    rows = [_row(1, 20_004, 300.0, "720"), _row(1, 40_002, 500.0, "1440"), _row(2, 20_006, 350.0, "900"),
            _row(1, 20_000, 999.0, "", algo="cp3er")]  # no wall time: not on the frontier
    (p,) = results.frontier_points(rows)
    assert (p.frame, p.returns, p.hours_per_100k) == (20_000, (300.0, 350.0), (1.0, 1.25))
    line = results.frontier_table(rows).splitlines()[2]
    assert "| 20k | 325.0 ± 25.0 (300.0, 350.0) | 374.7 ± 129.2 | 1.12 (1.00-1.25) |" in line


def test_budget_table_gives_each_setting_the_preset_runs_median_wall_clock() -> None:
    results = _results_module()
    # The preset's two DrQ-v2 runs reach 100k frames at 1800 s and 2000 s: the budget is 1900 s.
    # Within it: seed 1's 100k (1800 s) and seed 2's 50k (1000 s), not its 100k.
    rows = [_row(1, 100_000, 300.0, "1800"), _row(2, 100_000, 340.0, "2000"), _row(2, 50_000, 220.0, "1000")]
    # A 64x64 check: 20k frames at 1500 s (inside), 30k at 2200 s (outside), and no more.
    big = [dict(_row(1, f, ret, wall), image_size="64", deviations="image_size=64")
           for f, ret, wall in ((20_000, 500.0, "1500"), (30_000, 900.0, "2200"))]
    # A run that stopped at 600 s, well inside the budget: its last return, marked as ended.
    short = [dict(_row(1, 10_000, 250.0, "600"), deviations="shift_pad=1")]
    lines = results.budget_table(rows + big + short).splitlines()
    assert len(lines) == 5
    assert lines[2].endswith("| 0.53 | 260.0 ± 40.0 (50-100k) |")
    assert "| 64 |" in lines[3] and lines[3].endswith("| 0.53 | 500.0 (20k) |")
    assert lines[4].endswith("| 0.53 | 250.0 (10k; ended at 0.17 h) |")


def test_summary_shows_random_and_the_best_constant_action_beside_the_runs() -> None:
    results = _results_module()
    floor = [{"task": "dmc/cartpole_balance", "policy": p, "episodes": n, "mean": m, "action_repeat": a}
             for p, n, m, a in (("random", "20", "100.0", "2"), ("random", "100", "322.4", "2"),
                                ("random", "200", "999.0", "1"),
                                ("constant 1", "100", "15.8", "2"), ("constant -1", "100", "16.8", "2"))]
    line = results.headline_table([_row(1, 100_000, 300.0, "1800")], floor).splitlines()[2]
    # random from the 100-episode row at the pixel runs' action repeat 2, not the 20-episode one
    # nor the one at action repeat 1; the larger constant, named
    assert line.endswith("| not run | 300.0 | 987.4 ± 12.4 | – | – | 322.4 | 16.8 (-1) |")
    assert results.headline_table([_row(1, 100_000, 300.0, "1800")], []).splitlines()[2].endswith("| – | – |")


def _release(seed: int, frame: int, ret: float, wall: str, release: str = "drqv2") -> dict[str, str]:
    results = _results_module()
    return dict(_row(seed, frame, ret, wall, f"release-{release}"), deviations=results.RELEASES[release])


def test_headline_sets_ours_the_published_and_the_releases_at_equal_frames() -> None:
    results = _results_module()
    # CP3ER reached 100k frames, DrQ-v2 only 60k: the row compares at 60k, the last 20k mark both
    # reached, with the published mean and the release at 60k too.
    rows = ([_row(s, f, 100.0 * s + f / 1000, "1", "cp3er") for s in (1, 2) for f in (20_000, 60_000, 100_000)]
            + [_row(1, f, 50.0 + f / 1000, "1") for f in (20_000, 60_000)]
            + [_release(s, f, 300.0 + s, "1") for s in (1, 2) for f in (60_000, 100_000)]
            + [_release(1, 60_000, 999.0, "1", "cp3er") | {"deviations": "a patch of our own"}])
    (line,) = results.headline_table(rows, []).splitlines()[2:]
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[:4] == ["dmc/cartpole_balance", "`dmc-cpu` v1, 32x32", "60k", "CP3ER 1, 2; DrQ-v2 1; releases 1, 2"]
    assert cells[4:9] == ["210.0 ± 50.0 (160.0, 260.0)", "110.0", "984.6 ± 9.5", "–", "301.5 ± 0.5 (301.0, 302.0)"]
    # a release run with other deviations than its patch is not the release's column
    assert "999.0" not in line


def test_headline_has_a_row_per_preset_version_and_the_coverage_names_each() -> None:
    results = _results_module()
    v1 = [_row(s, 100_000, 300.0 + s, "1800", a) for s in (1, 2, 3) for a in ("cp3er", "drqv2")]
    v2 = [dict(_row(1, 40_000, 800.0, "900", "drqv2"), image_size="64", preset_version="2")]
    rows = results.headline_table(v1 + v2, []).splitlines()[2:]
    assert [r.split(" | ")[1:3] for r in rows] == [["`dmc-cpu` v1, 32x32", "100k"], ["`dmc-cpu` v2, 64x64", "40k"]]
    assert "| not run | 800.0 | 834.9 ± 192.5 |" in rows[1]
    assert results.coverage_line(v1) == (
        "- **Runs:** `dmc-cpu` v1 (32x32 images): CP3ER and our DrQ-v2 at the preset with no change, 3 seeds "
        "each on 1 DMC task, to 100k frames; `dmc-cpu` v2 (64x64 images, 2026-12-24): no runs "
        "at the preset with no change yet; `dmc-cpu` v3 (v2 with the paper's 10000 exploration frames, the preset "
        "since 2026-12-25): no runs at the preset with no change yet.\n")
    assert "`dmc-cpu` v2 (64x64 images, 2026-12-24): our DrQ-v2 at the preset with no change, " \
           "1 seed on 1 DMC task, to 40k frames;" in results.coverage_line(v1 + v2)


def test_cost_table_sums_each_runs_wall_clock_at_its_last_evaluation() -> None:
    results = _results_module()
    rows = [_row(1, 50_000, 1.0, "900", "cp3er"), _row(1, 100_000, 1.0, "1800", "cp3er"),
            _row(2, 100_000, 1.0, "3600", "drqv2"), _release(1, 100_000, 1.0, "7200")]
    lines = results.cost_table(rows).splitlines()
    assert lines[2] == "| DMC | CP3ER and DrQ-v2 (ours) | `dmc-cpu` v1 | 1 | 2 | 100k | 0.75 (0.50-1.00) | 1.5 | 0.8 |"
    assert lines[3] == "| DMC | the authors' releases | `dmc-cpu` v1 | 1 | 1 | 100k | 2.00 (2.00-2.00) | 2.0 | 1.0 |"


def test_bandit_table_is_the_last_snapshot_of_each_seed() -> None:
    results = _results_module()
    def run(method, seed, ret, narrow, broad, std, train):
        first = {"step": 0, "expected_return": 0.0, "frac_narrow": 1.0, "frac_broad": 0.0, "action_std": 9.0}
        last = {"step": 1500, "expected_return": ret, "frac_narrow": narrow, "frac_broad": broad, "action_std": std}
        return {"method": method, "seed": seed, "mean_train_reward": train, "snapshots": [last, first]}
    table = results.bandit_table({"runs": [run("Cp3er", 0, 0.9, 0.8, 0.1, 0.002, 0.5),
                                           run("Cp3er", 1, 0.5, 0.0, 0.9, 0.004, 0.3)]}).splitlines()
    assert table[2:] == ["| CP3ER (PPE) | 0.700 ± 0.200 | 1/2 | 1/2 | 0.40 | 0.003 | 0.400 |"]


def test_a_release_run_is_imported_with_its_seed_and_wall_time(tmp_path, monkeypatch) -> None:
    results = _results_module()
    monkeypatch.setattr(results, "ROOT", tmp_path)
    monkeypatch.setattr(results, "DATA", tmp_path / "data")
    (tmp_path / "data").mkdir()
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text("task_name: cartpole_balance\nseed: 2\nlr: 0.0003\n")
    (run / "eval.csv").write_text("episode,episode_length,episode_reward,frame,step,total_time\n"
                                  "0.0,1000.0,190.0,0,0.0,0.01\n10.0,1000.0,412.345,10000,5000.0,558.6\n")
    with pytest.raises(SystemExit, match="lacks cp3er_image_size, cp3er_preset, cp3er_render_quality"):
        results.import_release(run, "drqv2", "dmc/cartpole_balance")  # settings not recorded
    (run / ".hydra" / "config.yaml").write_text(
        "task_name: cartpole_balance\nseed: 2\nlr: 0.0003\ncp3er_image_size: 48\ncp3er_preset: dmc-cpu\n"
        "cp3er_render_quality: suite\n")
    results.import_release(run, "drqv2", "dmc/cartpole_balance")
    (row,) = results.read_rows(tmp_path / "data" / "dmc_pixels.csv")  # frame 0 is left out
    assert (row["algo"], row["seed"], row["frame"], row["eval_return"], row["wall_s"]) == (
        "release-drqv2", "2", "10000", "412.35", "559")
    assert (row["image_size"], row["preset"], row["render_quality"]) == ("48", "dmc-cpu", "suite")
    assert row["preset_version"] == "1"  # the run names no version: it predates them
    results.import_release(run, "drqv2", "dmc/cartpole_balance")  # again: replaced, not doubled
    assert len(results.read_rows(tmp_path / "data" / "dmc_pixels.csv")) == 1
    # A run that records its preset's version: a row of its own, at that version.
    cfg = (run / ".hydra" / "config.yaml").read_text()
    (run / ".hydra" / "config.yaml").write_text(cfg + "cp3er_preset_version: 2\n")
    results.import_release(run, "drqv2", "dmc/cartpole_balance")
    versions = [r["preset_version"] for r in results.read_rows(tmp_path / "data" / "dmc_pixels.csv")]
    assert versions == ["1", "2"]


def test_a_metaworld_table_shows_success_rates_beside_the_state_runs(tmp_path, monkeypatch) -> None:
    results = _results_module()
    states = tmp_path / "metaworld_states.csv"
    states.write_text("task,algo,seed,frame,eval_return,image_size,preset,preset_version,render_quality,deviations,"
                      "date,source,wall_s,eval_success\n"
                      "metaworld/reach-v3,cp3er,1,20000,,0,metaworld,1,-,obs=state,2026-12-14,transcribed,,0.40\n")
    monkeypatch.setattr(results, "MW_STATES", states)
    pixels = [dict(_row(seed, 20_000, ret, "600", "cp3er"), task="metaworld/reach-v3", eval_success=ok)
              for seed, ret, ok in ((1, 900.0, "0.50"), (2, 1100.0, "1.00"))]
    table = results.task_table(pixels, "metaworld/reach-v3").splitlines()
    # success rates, not returns: mean 0.75, population std 0.25, two decimals
    assert table[2].startswith("| CP3ER (ours) | 1, 2 | 32 |") and "| 0.75 ± 0.25 (0.50, 1.00) | – |" in table[2]
    assert table[3].startswith("| CP3ER (ours) | 1 | states | `metaworld`; from states; obs=state;")
    assert "| 0.40 | – |" in table[3] and len(table) == 4  # no published DrQ-v2 line
    # the DMC headline and frontier leave Meta-World out; Meta-World's own table has it
    assert "metaworld" not in results.headline_table(pixels, []) and results.frontier_points(pixels) == []
    (line,) = results.metaworld_table(pixels).splitlines()[2:]
    assert line == ("| metaworld/reach-v3 | `dmc-cpu` v1, 32x32 | 20k | 1, 2; from states 1 | 0.75 ± 0.25 (0.50, 1.00) | "
                    "not run | 0.40 |")


def test_early_window_figures_are_medians_over_their_frame_windows() -> None:
    results = _results_module()
    train = [{"frame": f, "action_std": v} for f, v in
             [(2000, 9.0), (2500, 0.1), (3000, 0.3), (4000, 0.2), (4500, 0.5), (8000, 0.7), (8500, 9.0)]]
    m = results.window_medians(train)
    # (2000, 4000]: 0.1, 0.3, 0.2 -> 0.2; (4000, 8000]: 0.5, 0.7 -> 0.6; rows at 2000 and 8500 are outside.
    assert m["action_std_2k_4k"] == pytest.approx(0.2)
    assert m["action_std_4k_8k"] == pytest.approx(0.6)
    assert m["action_at_bound_2k_4k"] is None
    episodes = [{"frame": 1000, "episode_return": 2.0}, {"frame": 4000, "episode_return": 4.0},
                {"frame": 5000, "episode_return": 7.0}, {"frame": 8001, "episode_return": 1.0}]
    assert results.episode_means(episodes) == [3.0, 7.0, 1.0]


def test_the_spread_table_is_what_its_data_gives() -> None:
    results = _results_module()
    rows = results.read_rows(results.SPREAD)
    assert rows, "docs/data/action_spread.csv has rows"
    table = results.spread_table(rows)
    # One row per run, after the header's two lines; settings name only what alters learning.
    assert len(table.splitlines()) == len(rows) + 2
    r = dict(rows[0], action_std_4k_8k="0.456", deviations="eval_episodes=1; lr=0.0001")
    line = results.spread_table([r]).splitlines()[2]
    assert "| 0.46 |" in line and "`dmc-cpu` v1; lr=0.0001 |" in line and "eval_episodes" not in line


def test_every_data_row_names_its_preset_version_and_the_tables_show_it() -> None:
    results = _results_module()
    for path in sorted(results.DATA.glob("*.csv")):
        rows = results.read_rows(path)
        if rows and "preset" in rows[0]:
            assert all(r["preset_version"].isdigit() and int(r["preset_version"]) >= 1 for r in rows), path
    # Every run before dmc-cpu v2 (2026-12-24) ran at v1 (32x32, or a deviation from it).
    assert {r["preset_version"] for r in results.all_rows() if r["date"] < "2026-12-24"} == {"1"}
    doc = "".join(path.read_text() for path in results.docs())
    assert "`dmc-cpu` v1; fast frames; no other change" in doc
    assert "| `dmc-cpu`;" not in doc  # no dmc-cpu row without its version


def test_v1_and_v2_rows_are_apart_and_labelled() -> None:
    results = _results_module()
    v1 = [_row(s, 100_000, 300.0 + s, "1800") for s in (1, 2)]
    v2 = [dict(_row(s, f, ret + s, wall), image_size="64", preset_version="2")
          for s in (1, 2) for f, ret, wall in ((100_000, 500.0, "5400"), (50_000, 450.0, "1500" if s == 1 else "2700"))]
    settings = results.by_setting(v1 + v2, "dmc/cartpole_balance")
    assert [(s.preset_version, s.image_size) for s in settings] == [(1, 32), (2, 64)]
    table = results.task_table(v1 + v2, "dmc/cartpole_balance").splitlines()
    assert "| 32 | `dmc-cpu` v1; fast frames; no other change |" in table[2]
    assert "| 64 | `dmc-cpu` v2; fast frames; no other change |" in table[3]
    # The headline: one row per version; the budget is v1's (the oldest version's) wall clock,
    # 1800 s, within which only v2's seed 1 evaluated (at 50k frames).
    headline = results.headline_table(v1 + v2, []).splitlines()
    assert headline[2].startswith("| dmc/cartpole_balance | `dmc-cpu` v1, 32x32 | 100k | 1, 2 | not run | "
                                  "301.5 ± 0.5 (301.0, 302.0) |")
    assert headline[3].startswith("| dmc/cartpole_balance | `dmc-cpu` v2, 64x64 | 100k | 1, 2 | not run | "
                                  "501.5 ± 0.5 (501.0, 502.0) |")
    budget = results.budget_table(v1 + v2).splitlines()
    assert len(budget) == 4 and budget[2].endswith("| `dmc-cpu` v1; fast frames; no other change | 0.50 | "
                                                   "301.5 ± 0.5 (100k) |")
    assert budget[3].endswith("| 64 | `dmc-cpu` v2; fast frames; no other change | 0.50 | 451.0 (50k) |")
    assert results.preset_label("metaworld", 1) == "`metaworld`"


def test_an_export_reads_the_preset_version_from_config_toml(tmp_path) -> None:
    results = _results_module()
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text('{"task": "dmc/cartpole_balance", "seed": 1, "image_size": 32}')
    (run / "metrics.jsonl").write_text("")
    (run / "config.toml").write_text('name = "dmc-cpu"\nalgo = "drqv2"\n')  # before the field: v1
    cols = results.run_columns(run, "", Path("unused"), "")
    assert (cols["preset"], cols["preset_version"], cols["algo"]) == ("dmc-cpu", "1", "drqv2")
    (run / "config.toml").write_text('name = "dmc-cpu"\npreset_version = 2\n')
    assert results.run_columns(run, "", Path("unused"), "")["preset_version"] == "2"
    assert set(results.RUN_KEY) <= set(results.COLUMNS) and "preset_version" in results.RUN_KEY
    assert "preset_version" in results.SPREAD_COLUMNS


def _numbers(text: str) -> list[str]:
    """The results a text states: `mean ± std` pairs, then the other decimal numbers."""
    text = " ".join(text.split())
    pairs = re.findall(r"\d+\.\d+ ± \d+\.\d+", text)
    return pairs + re.findall(r"\d+\.\d+", re.sub(r"\d+\.\d+ ± \d+\.\d+", " ", text))


def _generated_text(results) -> str:
    rows = results.all_rows()
    return "".join(m["body"] for path in results.docs() for m in results.MARKER.finditer(results.rebuild(path.read_text(), rows)))


def test_results_md_opens_with_the_summary() -> None:
    results = _results_module()
    lines = results.DOC.read_text().splitlines()
    first = "\n".join(lines[:150])
    # the bottom line: five bullets between the title and the first section, one of them generated
    body = lines[1:next(i for i, line in enumerate(lines) if line.startswith("## "))]
    bullets = [line for line in body if line.startswith("- ")]
    assert len(bullets) == 5 and "<!-- BEGIN data:coverage -->" in body
    # the headline table and its figure, the reproduce commands with their hours, the settings
    # and the check against the authors' code, all within the first 150 lines
    for needle in ("<!-- BEGIN data:headline -->", "<!-- END data:headline -->", "figures/data_headline.png",
                   "## Reproduce", "<!-- END data:cost -->", "scripts/experiments/published.sh",
                   "scripts/experiments/release.sh", "## The settings", "## The check against the authors' code"):
        assert needle in first, needle


def test_the_bottom_line_states_only_what_the_tables_hold() -> None:
    results = _results_module()
    doc = results.DOC.read_text()
    bottom = doc[:doc.index("\n## ")]
    claims = "\n".join(line for line in bottom.splitlines() if not line.startswith("- **Machine:**"))
    generated = _generated_text(results)
    missing = [n for n in _numbers(claims) if n not in generated]
    assert _numbers(claims) and missing == []


def test_readme_learning_sentences_come_from_the_headline_table() -> None:
    results = _results_module()
    readme = " ".join((ROOT / "README.md").read_text().split())
    sentence = next(s for s in re.split(r"(?<=\.) ", readme) if "headline table" in s)
    headline = results.headline_table(results.all_rows(), results.read_rows(results.FLOORS))
    numbers = _numbers(sentence)
    assert len(numbers) >= 5 and [n for n in numbers if n not in headline] == []
    assert "220 ± 17" not in readme  # the nstep-3 runs of 2026-12-17, superseded at v1


def test_no_correction_paragraphs_and_every_log_file_is_indexed() -> None:
    results = _results_module()
    doc = results.DOC.read_text()
    logs = sorted(results.LOG.glob("*.md"))
    assert logs and all(re.fullmatch(r"\d{4}-\d{2}-\d{2}-[a-z0-9-]+\.md", p.name) for p in logs)
    index = doc[doc.index("## The notebook"):]
    assert [p.name for p in logs] == sorted(re.findall(r"\]\(log/([^)#]+)\)", index))
    for path in results.docs():
        assert "Correction" not in path.read_text(), path


def test_every_link_and_figure_of_the_results_resolves_and_every_figure_is_shown() -> None:
    results = _results_module()
    def anchors(path: Path) -> set[str]:  # GitHub's heading anchors
        return {re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower()).replace(" ", "-")
                for line in path.read_text().splitlines() if line.startswith("#")}

    shown: set[str] = set()
    for path in results.docs():
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)]*))?\)", path.read_text()):
            if target.startswith("http"):
                continue
            linked = path.parent / target if target else path
            assert linked.exists(), f"{path.name}: {target}"
            assert not anchor or anchor in anchors(linked), f"{path.name}: {target}#{anchor}"
            shown.add(linked.resolve().name)
    figures = sorted(p.name for p in results.FIGURES.glob("*.png"))
    assert [f for f in figures if f not in shown] == []


def test_the_settings_table_is_what_cp3er_config_prints() -> None:
    import subprocess
    import tomllib

    results = _results_module()
    cp3er = ROOT / "target" / "release" / "cp3er"
    if not cp3er.exists():
        pytest.skip("target/release/cp3er is not built")
    doc = results.DOC.read_text()
    table = doc[doc.index("## The settings"):doc.index("## The check")]
    rows = {line.split(" | ")[0].strip("| "): [c.strip() for c in line.strip("|").split("|")]
            for line in table.splitlines() if line.startswith("| ") and not line.startswith("| setting")}

    def config(preset: str) -> dict:
        out = subprocess.run([str(cp3er), "config", "--task", "dmc/cheetah_run", "--preset", preset],
                             capture_output=True, text=True, check=True).stdout
        return tomllib.loads(out)

    def number(x: float) -> str:  # as the table writes it: 0.1, 3e-4
        return f"{x:g}" if x >= 0.01 else f"{x:.0e}".replace("e-0", "e-")

    for column, preset in ((1, "dmc-cpu@1"), (2, "dmc-cpu@2"), (3, "dmc-cpu"), (4, "dmc-medium")):
        c = config(preset)
        assert rows["image"][column] == f"{c['image_size']}x{c['image_size']}"
        assert rows["lr"][column] == number(c["lr"])
        sizes = rows["encoder channels, hidden width, batch"][column]
        assert sizes.startswith(f"{c['encoder_channels']}, {c['hidden_dim']}, {c['batch_size']}")
        assert rows["seed frames, uniform exploration"][column].startswith(f"{c['seed_frames']}, {c['exploration_frames']}")
        scale = number(c["critic_init_scale"])
        assert rows["MoG critic's initial scale"][column].endswith(f"{scale})" if column == 4 else scale)
        assert (rows["frames"][column].startswith("fast")) == (c["render_quality"] == "fast")


def test_states_table_counts_noted_runs_and_leaves_out_changed_settings() -> None:
    """A pause or a resume written as a note keeps a run in the paper's table; a changed setting
    takes it out. The figure is per seed the mean of the evaluations at 400K-490K frames; each
    version of the preset has its row, its random floor at its action repeat, and the mean row
    gives ours once every task has its figure."""
    results = _results_module()

    def run(seed: int, base: float, deviations: str, version: str = "2") -> list[dict[str, str]]:
        return [{"task": "dmc/hopper_hop", "algo": "cp3er", "seed": str(seed), "frame": str(f),
                 "eval_return": str(base + f / 10_000), "image_size": "0", "preset": "dmc-states",
                 "preset_version": version, "render_quality": "-", "deviations": deviations,
                 "date": "2026-12-24", "source": "run", "wall_s": "1"} for f in range(10_000, 500_001, 10_000)]

    rows = (run(1, 100.0, "obs=state; paused by SIGSTOP for 106 s; resumed from checkpoint at about 270K frames")
            + run(2, 300.0, "obs=state") + run(3, 900.0, "obs=state; critic_nll_beta=1.0")
            + run(1, 0.0, "obs=state", version="1"))
    paper = [{"task": "dmc/hopper_hop", "cp3er": "299.3", "cpql": "130.1", "dreamerv3": "111.0"}]
    floor = [{"task": "dmc/hopper_hop", "policy": "random", "episodes": "100", "seed": "0", "action_repeat": a,
              "mean": m, "std": "0", "max": "0", "date": "2026-12-24"} for a, m in (("1", "0.5"), ("2", "7.0"))]
    lines = results.states_table(rows, paper, floor).splitlines()
    # v2: seed 1: 100 + mean(40..49) = 144.5; seed 2: 344.5; seed 3 is left out (a setting changed)
    # the climb: mean(40..49) - mean(30..39) = +10.0 per seed
    assert lines[2] == ("| dmc/hopper_hop | `dmc-states` v2 | 1, 2 | 500K | 244.5 ± 100.0 | 250.0 ± 100.0 | +10.0 | "
                        "299.3 | 130.1 | 111.0 | 0.5 |")
    assert lines[3] == "| dmc/hopper_hop | `dmc-states` v1 | 1 | 500K | 44.5 | 50.0 | +10.0 | 299.3 | 130.1 | 111.0 | 7.0 |"
    assert lines[4] == "| mean | `dmc-states` v2 | | | 244.5 | | | 299.3 | 130.1 | 111.0 | |"
    # No v2 run: its row says so, and the mean has no figure of ours.
    lines = results.states_table(run(1, 0.0, "obs=state", version="1"), paper, floor).splitlines()
    assert lines[2].startswith("| dmc/hopper_hop | `dmc-states` v2 | not run | – | – | – | – |")
    assert lines[4].startswith("| mean | `dmc-states` v2 | | | – |")
