"""The `cp3er` binary end to end: run directory, failover, kill -9 and resume, Ctrl-C, bad input."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
import tomllib
from pathlib import Path

import psutil
from cli_support import run, train_cmd


def rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line]


def test_binary_starts_from_plain_shell_and_names_its_device(cp3er: Path) -> None:
    # No LD_LIBRARY_PATH, no venv on PATH: libtorch comes from the embedded rpath.
    env = {"PATH": "/usr/bin:/bin", "HOME": os.environ.get("HOME", "/root")}
    p = subprocess.run([str(cp3er), "info"], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "cp3er 0.1.0" in p.stdout
    assert "device: cpu" in p.stdout or "device: cuda:0" in p.stdout
    v = subprocess.run([str(cp3er), "--version"], capture_output=True, text=True, env=env, timeout=60)
    assert v.stdout.strip() == "cp3er 0.1.0"


def test_pixel_run_leaves_every_file(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [
        str(cp3er), "train", "--task", "dmc/cartpole_swingup", "--preset", "tiny", "--image-size", "16",
        "--frames", "400", "--out", str(out), "--set", "seed_frames=100", "--set", "exploration_frames=200",
        "--set", "eval_every_frames=400", "--set", "batch_size=4", "--render-quality", "fast",
    ]
    p = run(cmd)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "no GPU: pixel training runs on the CPU at" in p.stderr and "--obs state" in p.stderr
    # the hint to draw FAST frames is left out of the warning of a run that already does
    assert "--render-quality fast" not in p.stderr
    # the run keeps its render quality (a resume and `cp3er eval` open their sessions with it)
    assert json.loads((out / "run.json").read_text())["render_quality"] == "fast"
    for name in ["config.toml", "run.json", "metrics.jsonl", "checkpoints/latest.safetensors",
                 "checkpoints/best.safetensors", "eval.gif", "curves.png"]:
        assert (out / name).is_file(), name
    assert (out / "eval.gif").read_bytes()[:6] == b"GIF89a"
    r = rows(out)
    train = [x for x in r if x["kind"] == "train"]
    evals = [x for x in r if x["kind"] == "eval"]
    assert evals and evals[-1]["frame"] == 400
    assert train and train[-1]["frame"] == 400  # the closing row of a run within one episode
    for x in train:
        for k, v in x.items():
            if isinstance(v, float):
                assert math.isfinite(v), (k, x)
    assert any("critic_loss" in x for x in train)


def test_the_cpu_preset_draws_fast_frames(cp3er: Path, tmp_path: Path) -> None:
    """Pixels without a GPU and without --preset: the CPU preset at its version 3, 64x64 FAST
    frames (no shadows, no multisampling), said in the log and kept in run.json."""
    out = tmp_path / "run"
    p = run([str(cp3er), "train", "--task", "dmc/cartpole_balance", "--frames", "200",
             "--out", str(out), "--set", "seed_frames=1000", "--set", "eval_every_frames=200",
             "--set", "eval_episodes=1"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "no GPU: training with the dmc-cpu preset v3 (image 64x64, Fast frames" in p.stderr, \
        p.stderr[-3000:]
    info = json.loads((out / "run.json").read_text())
    assert (info["image_size"], info["render_quality"]) == (64, "fast")
    assert (info["preset"], info["preset_version"]) == ("dmc-cpu", 3)
    # The settings of the pixel runs in docs/results.md, section 7 (scripts/experiments/pixels.sh),
    # at v3: v2's 64x64 images and the paper's 10000 exploration frames.
    cfg = tomllib.loads((out / "config.toml").read_text())
    want = {"name": "dmc-cpu", "preset_version": 3, "image_size": 64, "encoder_channels": 16,
            "hidden_dim": 128, "batch_size": 128, "lr": 3e-4, "critic_init_scale": 0.1, "exploration_frames": 10000,
            "stddev_schedule": "linear(1.0,0.1,100000)", "feature_dim": 50}
    # (cartpole_balance is in the releases' easy group: DrQ-v2's linear(1.0,0.1,100000))
    assert {k: cfg[k] for k in want} == want


def test_config_prints_what_train_runs(cp3er: Path) -> None:
    """`cp3er config` prints the effective TOML: the preset, the task's release settings, then
    --set; an unknown field is refused by name."""
    p = run([str(cp3er), "config", "--task", "dmc/walker_walk", "--preset", "dmc-medium",
             "--set", "hidden_dim=256"])
    assert p.returncode == 0, p.stderr
    cfg = tomllib.loads(p.stdout)
    assert (cfg["nstep"], cfg["batch_size"], cfg["hidden_dim"]) == (1, 512, 256)
    assert cfg["stddev_schedule"] == "linear(1.0,0.1,100000)"
    assert "per-task settings of walker_walk (group easy" in p.stdout
    p = run([str(cp3er), "config", "--set", "hiden_dim=3"])
    assert p.returncode == 1 and "hiden_dim" in p.stderr and "hidden_dim" in p.stderr


def test_state_run_metrics_and_eval(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = run(train_cmd(cp3er, out, frames=2000))
    assert p.returncode == 0, p.stderr[-3000:]
    r = rows(out)
    evals = [x for x in r if x["kind"] == "eval"]
    assert [e["frame"] for e in evals] == [500, 1000, 1500, 2000]
    train = [x for x in r if x["kind"] == "train" and "episode_return" in x]
    assert len(train) == 2  # cartpole: 1000 env steps = 1000 frames an episode
    assert all(math.isfinite(x["critic_loss"]) and math.isfinite(x["mean_q"]) for x in train)
    assert "done: 2000 frames" in p.stdout


def test_second_server_killed_mid_run_training_finishes(cp3er: Path, tmp_path: Path, start_server) -> None:
    a, b = start_server(), start_server()
    out = tmp_path / "run"
    proc = subprocess.Popen(
        # one evaluation, the final one (11 more would cost a minute and test nothing here)
        train_cmd(cp3er, out, "--servers", f"{a.addr},{b.addr}", "--envs-per-server", "2",
                  "--set", "eval_every_frames=1000000", frames=6000),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    # Wait until both servers delivered data, then kill the second.
    deadline = time.time() + 300
    while time.time() < deadline:
        if (out / "metrics.jsonl").exists() and any(x["frame"] >= 1000 for x in rows(out)):
            break
        time.sleep(0.5)
    b.kill()
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert "dropped out" in stderr
    assert "done: 6000 frames" in stdout
    assert max(x["frame"] for x in rows(out)) == 6000


def test_kill9_then_resume_continues_counters(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    # 2500 frames: killed past 1200, resumed from the 1000-frame checkpoint, 1500 frames after it
    proc = subprocess.Popen(train_cmd(cp3er, out, frames=2500), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    ckpt = out / "checkpoints" / "latest.safetensors"
    deadline = time.time() + 300
    while time.time() < deadline and not (ckpt.exists() and any(x["frame"] >= 1200 for x in rows(out))):
        time.sleep(0.2)
    children = psutil.Process(proc.pid).children(recursive=True)
    live = run([str(cp3er), "status", str(out)])
    assert live.returncode == 0 and f"training (pid {proc.pid})" in live.stdout, live.stdout + live.stderr
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    # The embedded server dies with its parent (PR_SET_PDEATHSIG).
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive, alive
    killed_at = max(x["frame"] for x in rows(out))
    stopped = run([str(cp3er), "status", str(tmp_path)])
    assert "stopped; `train --resume` goes on from" in stopped.stdout, stopped.stdout + stopped.stderr
    p = run([str(cp3er), "train", "--resume", str(out)])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resumed" in p.stderr
    r = rows(out)
    frames = [x["frame"] for x in r]
    assert frames == sorted(frames), "rows after the checkpoint were dropped and rewritten in order"
    assert frames[-1] == 2500
    assert killed_at < 2500, "the run ended before the kill"
    evals = [x["frame"] for x in r if x["kind"] == "eval"]
    assert evals == sorted(set(evals)), evals  # no evaluation repeated or lost
    assert evals[-1] == 2500
    assert "2.5K / 2.5K" in (done := run([str(cp3er), "status", str(out)]).stdout) and "finished" in done


def test_saved_replay_is_restored_on_resume(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = run(train_cmd(cp3er, out, "--save-replay", frames=1000))
    assert p.returncode == 0, p.stderr[-3000:]
    assert (out / "checkpoints" / "replay.bin").is_file()
    p = run([str(cp3er), "train", "--resume", str(out), "--frames", "1500"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "replay restored transitions=500" in p.stderr
    assert max(x["frame"] for x in rows(out)) == 1500


def test_ctrl_c_leaves_no_child_process(cp3er: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen(train_cmd(cp3er, out, frames=200000), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    children: list[psutil.Process] = []
    while time.time() < deadline and not (out / "metrics.jsonl").exists():
        time.sleep(0.2)
    time.sleep(1.0)
    children = psutil.Process(proc.pid).children(recursive=True)
    assert children, "the embedded env server should be a child"
    # cp3er blocks SIGINT and SIGTERM in its threads (agent/core/src/signals.rs); the server must
    # not inherit that mask, or it would not stop on our SIGTERM until SIGKILL 10 s later.
    for c in children:
        blocked = int(next(ln for ln in Path(f"/proc/{c.pid}/status").read_text().splitlines()
                           if ln.startswith("SigBlk:")).split()[1], 16)
        for sig in (signal.SIGINT, signal.SIGTERM):
            assert not blocked & (1 << (sig - 1)), f"{c.cmdline()[:2]} has {sig.name} blocked"
    proc.send_signal(signal.SIGINT)
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    assert "interrupted, checkpoint written" in stdout
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert not alive
    assert (out / "checkpoints" / "latest.safetensors").is_file()


def test_bad_options_name_the_option_and_allowed_values(cp3er: Path, tmp_path: Path) -> None:
    p = run([str(cp3er), "train", "--envs-per-server", "0"])
    assert p.returncode != 0 and "--envs-per-server" in p.stderr and "1..=256" in p.stderr
    p = run([str(cp3er), "train", "--device", "tpu"])
    assert p.returncode != 0 and "auto, cpu, cuda" in p.stderr
    p = run([str(cp3er), "train", "--preset", "nope", "--out", str(tmp_path / "a")])
    assert p.returncode == 1 and "dmc-medium" in p.stderr and "nope" in p.stderr
    p = run([str(cp3er), "train", "--set", "hiden_dim=3", "--out", str(tmp_path / "b")])
    assert p.returncode == 1 and "hiden_dim" in p.stderr and "hidden_dim" in p.stderr
    p = run([str(cp3er), "train", "--servers", "nohost", "--out", str(tmp_path / "c")])
    assert p.returncode == 1 and "host:port" in p.stderr
    p = run([str(cp3er), "eval", "--checkpoint", str(tmp_path / "missing.safetensors")])
    assert p.returncode == 1 and "missing.safetensors" in p.stderr


def test_unknown_task_is_a_clear_error(cp3er: Path, tmp_path: Path) -> None:
    p = run(train_cmd(cp3er, tmp_path / "run", task="dmc/cheetah_runn"), timeout=300)
    assert p.returncode == 1
    assert "NotFound" in p.stderr and "dmc/cheetah_run" in p.stderr


def test_integer_action_task_is_refused_by_name(cp3er: Path, tmp_path: Path) -> None:
    """gym/CartPole-v1 has Discrete actions (DTYPE_INT64): refused at start, naming the task, the
    dtype and why (CP3ER / DrQ-v2 act in continuous spaces), with exit code 1 and no panic."""
    p = run(train_cmd(cp3er, tmp_path / "run", task="gym/CartPole-v1"), timeout=300)
    assert p.returncode == 1, p.stderr[-3000:]
    for needle in ("gym/CartPole-v1", "DTYPE_INT64", "Discrete(2): a scalar in [0, 1]",
                   "CP3ER and DrQ-v2 need continuous actions"):
        assert needle in p.stderr, (needle, p.stderr[-3000:])
    assert "panicked" not in p.stderr


def test_eval_command_and_plot(cp3er: Path, tmp_path: Path) -> None:
    runs = []
    for seed in (1, 2):
        out = tmp_path / f"run{seed}"
        # FAST frames for the video (as every test's servers): 2 envs x 500 steps of suite frames
        # cost 44 CPU-seconds of the eval's 15 (2-core AMD EPYC, 2026-12-21)
        cmd = train_cmd(cp3er, out, "--render-quality", "fast", frames=1000)
        cmd[cmd.index("--seed") + 1] = str(seed)
        p = run(cmd)
        assert p.returncode == 0, p.stderr[-2000:]
        runs.append(out)
    p = run([str(cp3er), "eval", "--checkpoint", str(runs[0]), "--episodes", "2", "--video", str(tmp_path / "v.gif")])
    assert p.returncode == 0, p.stderr[-2000:]
    assert "dmc/cartpole_swingup: 2 episodes, return" in p.stdout
    assert (tmp_path / "v.gif").read_bytes()[:6] == b"GIF89a"
    png = tmp_path / "curves.png"
    p = run([str(cp3er), "plot", *map(str, runs), "--out", str(png)])
    assert p.returncode == 0, p.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

