"""The PyTorch side of scripts/bench_update.py: the update of reference.py at full size, in
float32, run the way users run PyTorch (torch.optim.Adam with its defaults, zero_grad, backward,
step; DrQ-v2's grid_sample random shift and soft_update_params; metrics read with .item()).

Started as `reference.py bench [--device cpu|cuda] [--threads N]`; speaks the protocol of
`cargo run --example bench -- --serve` (one JSON object per line on stdin, one reply per line):
- {"cmd": "case", "actor_input": "raw"|"trunk", "target": "online"|"ema", "batch": B,
  "channels_last": false} builds fresh weights (9x84x84 pixels, action dim 6, hidden 1024,
  feature 50, 32 conv channels, K = 3, M = 20) and a random batch; replies {"init_s": s}.
- {"cmd": "run", "updates": N} runs N updates; replies {"times": [s, ...], "phases": [{phase: s}],
  "host_syncs_per_update": x} (x: CUDA syncs counted by torch's sync debug mode, null on the CPU).
- {"cmd": "quit"}.
The phases are those of the Rust agent: upload, augment, encoder, critic_target,
critic_forward, critic_backward, critic_step, actor_forward, actor_backward, actor_step,
target_update, readback.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings

import reference as R
import torch
import torch.nn.functional as F

C, H, W, A = 9, 84, 84, 6
FEATURE, HIDDEN, CHANNELS, K, M = 50, 1024, 32, 3, 20
SETTINGS = {
    "sigma_min": 0.002, "sigma_max": 80.0, "sigma_data": 0.5, "rho": 7.0, "num_noise_levels": 40,
    "time_embed_dim": 16, "critic_init_scale": 1e-3, "eta": 0.05, "tau": 0.01, "proxy": "ppe",
    "lr": 1e-4, "pixels": True,
}


def drq_shift(x: torch.Tensor, shift: torch.Tensor, pad: int = 4) -> torch.Tensor:
    """DrQ-v2's RandomShiftsAug with the integer shifts given: replicate pad, then grid_sample
    at the shifted grid (the release's augmentation, as users run it)."""
    n, _, h, w = x.size()
    x = F.pad(x, (pad, pad, pad, pad), "replicate")
    eps = 1.0 / (h + 2 * pad)
    arange = torch.linspace(-1.0 + eps, 1.0 - eps, h + 2 * pad, device=x.device, dtype=x.dtype)[:h]
    arange = arange.unsqueeze(0).repeat(h, 1).unsqueeze(2)
    base_grid = torch.cat([arange, arange.transpose(1, 0)], dim=2)
    base_grid = base_grid.unsqueeze(0).repeat(n, 1, 1, 1)
    s = (shift.to(x.dtype) + pad).view(n, 1, 1, 2).flip(-1) * (2.0 / (h + 2 * pad))
    return F.grid_sample(x, base_grid + s, padding_mode="zeros", align_corners=False)


def mog_sample(m, u: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """reference.mog_sample without its Python loops: component by inverse CDF, then
    mu + sigma * eps."""
    mu, sigma, log_w = m
    cdf = torch.cumsum(log_w.exp(), 1)
    comp = (cdf.unsqueeze(1) < u.unsqueeze(2)).sum(2).clamp_max(mu.shape[1] - 1)
    return mu.gather(1, comp) + sigma.gather(1, comp) * eps


def soft_update_params(net: list[torch.Tensor], target: list[torch.Tensor], tau: float) -> None:
    """DrQ-v2's utils.soft_update_params."""
    for param, target_param in zip(net, target):
        target_param.data.copy_(tau * param.data + (1 - tau) * target_param.data)


class Clock:
    def __init__(self, cuda: bool) -> None:
        self.cuda = cuda
        self.sync()
        self.t = time.perf_counter()
        self.times: dict[str, float] = {}

    def sync(self) -> None:
        if self.cuda:
            torch.cuda.synchronize()

    def mark(self, name: str) -> None:
        self.sync()
        now = time.perf_counter()
        self.times[name] = now - self.t
        self.t = now


class Case:
    def __init__(self, actor_input: str, target: str, batch: int, device: str, channels_last: bool):
        self.s = dict(SETTINGS, actor_input=actor_input, consistency_target=target)
        self.device, self.b, self.cl = device, batch, channels_last
        torch.manual_seed(0)
        out = (H - 3) // 2 + 1 - 6
        repr_dim = CHANNELS * out * out
        w: dict[str, torch.Tensor] = {}

        def lin(name: str, i: int, o: int) -> None:
            w[name + ".weight"] = torch.nn.init.orthogonal_(torch.empty(o, i))
            w[name + ".bias"] = torch.zeros(o)

        def ln(name: str, d: int) -> None:
            w[name + ".weight"], w[name + ".bias"] = torch.ones(d), torch.zeros(d)

        for i in range(4):
            wt = torch.empty(CHANNELS, C if i == 0 else CHANNELS, 3, 3)
            w[f"encoder.conv{i}.weight"] = torch.nn.init.orthogonal_(wt, math.sqrt(2))
            w[f"encoder.conv{i}.bias"] = torch.zeros(CHANNELS)
        lin("critic.trunk", repr_dim, FEATURE)
        ln("critic.trunk_ln", FEATURE)
        lin("critic.l1", FEATURE + A, HIDDEN)
        ln("critic.ln1", HIDDEN)
        lin("critic.l2", HIDDEN, HIDDEN)
        ln("critic.ln2", HIDDEN)
        for head in ("mu", "scale", "logits"):
            lin(f"critic.{head}", HIDDEN, K)
        cond = repr_dim
        if actor_input == "trunk":
            lin("actor.trunk", repr_dim, FEATURE)
            ln("actor.trunk_ln", FEATURE)
            cond = FEATURE
        td = SETTINGS["time_embed_dim"]
        lin("actor.time1", td, 2 * td)
        lin("actor.time2", 2 * td, td)
        inp = A + td + cond
        for i in range(3):
            lin(f"actor.hidden{i}", inp, HIDDEN)
            inp = HIDDEN
        lin("actor.out", HIDDEN, A)
        for k in [k for k in w if k.startswith("critic.")]:
            w["critic_target." + k[7:]] = w[k].clone()
        if target == "ema":
            for k in [k for k in w if k.startswith("actor.")]:
                w["actor_target." + k[6:]] = w[k].clone()
        self.w = {k: v.to(device) for k, v in w.items()}
        if channels_last:
            for k in self.w:
                if k.startswith("encoder.") and k.endswith(".weight"):
                    self.w[k] = self.w[k].contiguous(memory_format=torch.channels_last)
        self.groups = R.step_groups(self.w)
        for g in self.groups.values():
            for k in g:
                self.w[k].requires_grad_(True)
        self.opt = {g: torch.optim.Adam([self.w[k] for k in ks], lr=SETTINGS["lr"]) for g, ks in self.groups.items()}
        self.pairs = [(["critic." + k[14:] for k in sorted(self.w) if k.startswith("critic_target.")],
                       [k for k in sorted(self.w) if k.startswith("critic_target.")])]
        if target == "ema":
            self.pairs.append((["actor." + k[13:] for k in sorted(self.w) if k.startswith("actor_target.")],
                               [k for k in sorted(self.w) if k.startswith("actor_target.")]))
        g = torch.Generator().manual_seed(1)
        self.batch = {  # the replay's batch, on the host as the replay gives it
            "obs": torch.randint(0, 256, (batch, C, H, W), dtype=torch.uint8, generator=g),
            "next_obs": torch.randint(0, 256, (batch, C, H, W), dtype=torch.uint8, generator=g),
            "action": torch.rand(batch, A, generator=g) * 2 - 1,
            "reward": torch.rand(batch, 1, generator=g),
            "discount": torch.rand(batch, 1, generator=g) * 0.99,
        }
        self.sigmas = R.sigmas(self.s)

    def update(self) -> dict[str, float]:
        w, s, b, dev = self.w, self.s, self.b, self.device
        clock = Clock(dev.startswith("cuda"))
        batch = {k: v.to(dev) for k, v in self.batch.items()}
        batch["obs"], batch["next_obs"] = batch["obs"].float(), batch["next_obs"].float()
        noise = {
            "shift_obs": torch.randint(-4, 5, (b, 2)),
            "shift_next": torch.randint(-4, 5, (b, 2)),
            "next_action_z": torch.randn(b, A),
            "target_u": torch.rand(b, M),
            "target_eps": torch.randn(b, M),
            "actor_z": torch.randn(b, A),
            "k": torch.randint(0, s["num_noise_levels"] - 1, (b,)),
            "consistency_z": torch.randn(b, A),
        }
        clock.mark("upload")
        obs = drq_shift(batch["obs"], noise["shift_obs"])
        next_obs = drq_shift(batch["next_obs"], noise["shift_next"])
        if self.cl:
            obs = obs.contiguous(memory_format=torch.channels_last)
            next_obs = next_obs.contiguous(memory_format=torch.channels_last)
        clock.mark("augment")
        h = R.encoder(w, obs)
        with torch.no_grad():
            next_h = R.encoder(w, next_obs)
        clock.mark("encoder")
        actor = R.Policy(w, "actor", s)
        with torch.no_grad():
            a_next = actor.sample(actor.cond(next_h), noise["next_action_z"])
            zt = R.critic(w, "critic_target", next_h, a_next, s["critic_init_scale"])
            y = batch["reward"] + batch["discount"] * mog_sample(zt, noise["target_u"], noise["target_eps"])
        clock.mark("critic_target")
        zo = R.critic(w, "critic", h, batch["action"], s["critic_init_scale"])
        critic_loss = -R.mog_log_prob(zo, y).mean()
        mean_q = R.mog_mean(zo).mean()
        clock.mark("critic_forward")
        self.opt["encoder"].zero_grad(set_to_none=True)
        self.opt["critic"].zero_grad(set_to_none=True)
        critic_loss.backward()
        clock.mark("critic_backward")
        with torch.device("cpu"):  # the optimizers' own tensors where a user's would be
            self.opt["critic"].step()
            self.opt["encoder"].step()
        clock.mark("critic_step")
        actor_loss, actor_q, lc = R.actor_losses(w, s, batch, noise, h.detach())
        clock.mark("actor_forward")
        self.opt["actor"].zero_grad(set_to_none=True)
        actor_loss.backward()
        clock.mark("actor_backward")
        with torch.device("cpu"):
            self.opt["actor"].step()
        clock.mark("actor_step")
        with torch.no_grad():
            for online, target in self.pairs:
                soft_update_params([w[k] for k in online], [w[k] for k in target], s["tau"])
        clock.mark("target_update")
        metrics = {"critic_loss": critic_loss.item(), "mean_q": mean_q.item(), "actor_loss": actor_loss.item(),
                   "actor_q": actor_q.item(), "consistency_loss": lc.item()}
        clock.mark("readback")
        if not all(math.isfinite(v) for v in metrics.values()):
            raise RuntimeError(f"non-finite metrics {metrics}")
        return clock.times


def serve(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="reference.py bench")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=0)
    a = p.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    torch.set_default_dtype(torch.float32)
    cuda = a.device.startswith("cuda")
    # reference.py's functions make their constants without a device: make them on the device.
    # Weights, batch and optimizer state are made where a user's would be (see Case).
    torch.set_default_device(a.device)
    case = None
    for line in sys.stdin:
        if not line.strip():
            continue
        cmd = json.loads(line)
        if cmd["cmd"] == "case":
            case = None
            t = time.perf_counter()
            with torch.device("cpu"):
                case = Case(cmd["actor_input"], cmd["target"], int(cmd["batch"]), a.device,
                            bool(cmd.get("channels_last", False)))
            reply = {"init_s": time.perf_counter() - t}
        elif cmd["cmd"] == "run":
            assert case is not None, "run before case"
            times, phases, syncs = [], [], 0
            for _ in range(int(cmd.get("updates", 1))):
                t = time.perf_counter()
                # On a GPU, count the syncs of an update without the per-phase marks: time it
                # unmarked with torch's sync debug mode on, then once more marked for the phases.
                if cuda:
                    with warnings.catch_warnings(record=True) as caught:
                        warnings.simplefilter("always")
                        torch.cuda.set_sync_debug_mode("warn")
                        _update_unmarked(case)
                        torch.cuda.set_sync_debug_mode("default")
                    syncs += len(caught)
                    times.append(time.perf_counter() - t)
                    phases.append(case.update())
                else:
                    phases.append(case.update())
                    times.append(time.perf_counter() - t)
            n = max(len(times), 1)
            reply = {"times": times, "phases": phases, "host_syncs_per_update": syncs / n if cuda else None}
        elif cmd["cmd"] == "quit":
            break
        else:
            raise SystemExit(f"unknown command {cmd['cmd']!r}")
        print(json.dumps(reply), flush=True)


def _update_unmarked(case: Case) -> None:
    """case.update() with the phase marks' synchronizations turned off."""
    sync = Clock.sync
    Clock.sync = lambda self: None  # type: ignore[method-assign]
    try:
        case.update()
    finally:
        Clock.sync = sync  # type: ignore[method-assign]
