"""scripts/gpu_check.sh (issue 6, part 4) runs to the end on a machine without CUDA.

On the CPU the script always takes its shortened path (tiny nets, 32x32 pixels); this test runs
that path with a smaller budget and no update benchmark, and checks the figures it prints: the
device, the frames of the budget, the milliseconds per update and one line per evaluation.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
from cli_support import ROOT

FRAMES = 1200
BENCH = ROOT / "target" / "release" / "examples" / "bench"


@pytest.fixture()
def built(cp3er: Path) -> dict[str, str]:
    """The script's environment: BUILD=0, the binaries as they are built, like every test here
    (scripts/test.sh builds them first; a cargo build of its own would cost a minute or more)."""
    if not BENCH.exists():
        pytest.fail(f"{BENCH} is missing: run cargo test --release --workspace --no-run")
    return dict(os.environ, BUILD="0")


def test_gpu_check_cpu_path_prints_its_figures(tmp_path: Path, built: dict[str, str]) -> None:
    if os.path.exists("/dev/nvidia0"):
        pytest.skip("a CUDA machine runs the full check: scripts/gpu_check.sh")
    out = tmp_path / "gpu_check"
    env = dict(built, FRAMES=str(FRAMES), SKIP_BENCH="1", OUT=str(out), TRAIN_TIMEOUT="400")
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--quick"],
        capture_output=True, text=True, timeout=500, env=env, cwd=ROOT,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text
    # One pixel run per algorithm (issue 14: CP3ER and DrQ-v2 side by side), each its own section.
    sections = re.split(r"^=== result: (\w+)$", text, flags=re.M)
    assert sections[1::2] == ["cp3er", "drqv2"], text
    for algo, part in zip(sections[1::2], sections[2::2]):
        assert re.search(rf"^device cpu: {FRAMES} of {FRAMES} frames in \d+ s = \d+ fps overall$", part, re.M), part
        m = re.search(r"^updates: (\d+), ([0-9.]+) ms per update", part, re.M)
        assert m and int(m.group(1)) > 0 and float(m.group(2)) > 0, part
        evals = re.findall(r"^eval at frame (\d+): return (-?[0-9.]+)", part, re.M)
        # The shortened run evaluates every 1000 frames, and once more at the end of the budget.
        assert [int(f) for f, _ in evals][:1] == [1000], part
        rows = [json.loads(line) for line in (out / algo / "metrics.jsonl").read_text().splitlines() if line.strip()]
        assert max(r["frame"] for r in rows) == FRAMES
        # The printed returns are the metrics' eval rows, not numbers of the script's own.
        printed = [round(float(r), 1) for _, r in evals]
        logged = [round(r["episode_return"], 1) for r in rows if r["kind"] == "eval"]
        assert printed == logged, algo


def test_gpu_check_compares_the_update_with_pytorch(tmp_path: Path, built: dict[str, str]) -> None:
    """The comparison section (issue 16) on the CPU: one small case, both sides run, and the
    line it prints has both medians, the ratio and our one host sync per update."""
    if os.path.exists("/dev/nvidia0"):
        pytest.skip("a CUDA machine runs the full check: scripts/gpu_check.sh")
    env = dict(built, SKIP_TRAIN="1", OUT=str(tmp_path / "gpu_check"))
    proc = subprocess.run(
        ["bash", str(ROOT / "scripts" / "gpu_check.sh"), "--quick"],
        capture_output=True, text=True, timeout=900, env=env, cwd=ROOT,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text
    m = re.search(
        r"^trunk-online-32: ours ([0-9,]+) ms \[.*\], pytorch ([0-9,]+) ms \[.*\], ours/pytorch ([0-9.]+), "
        r"host syncs per update: ours ([0-9.]+), pytorch None$",
        text, re.M,
    )
    assert m, text
    ours, theirs, ratio = (float(m.group(i).replace(",", "")) for i in (1, 2, 3))
    assert ours > 0 and theirs > 0
    assert abs(ratio - ours / theirs) <= 0.01 + 0.01 * ratio, (ratio, ours, theirs)
    assert float(m.group(4)) == 1.0
    # The phase table names every phase for the case.
    assert re.search(r"^\| trunk-online-32 \|( [0-9,]+ / [0-9,]+ \|){12}$", text, re.M), text
    assert "SKIP_TRAIN=1: skipping the pixel run" in text
