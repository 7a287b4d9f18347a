"""Independent PyTorch reference for the CP3ER losses and updates, written from the spec
(/work/shared/spec/cp3er.md), not from the Rust crate.

Usage: reference.py IN.safetensors OUT.safetensors
IN holds the weights (prefixes encoder., critic., critic_target., actor., actor_target.), the
batch (batch.*), the noise of each update (noise0.*, noise1.*, ...) and the settings (with
"updates", the number of updates) in the metadata. OUT gets the losses at the initial weights
with the first update's noise (loss.critic, loss.consistency, loss.actor, loss.actor_q,
loss.mean_q), the gradients of every update (grad<u>.<name>: the critic loss's for encoder.* and
critic.*, the actor loss's for actor.*) and every weight after the last update (after.<name>).
Everything runs in float64 on the CPU.

reference.py bench [options] serves the same update at full size in float32 for
scripts/bench_update.py (see bench_reference.py).
"""
import json
import math
import sys

import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file

torch.set_default_dtype(torch.float64)


def load(path):
    with safe_open(path, "pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    return tensors, meta


def linear(w, p, x):
    return F.linear(x, w[p + ".weight"], w[p + ".bias"])


def layer_norm(w, p, x):
    return F.layer_norm(x, (x.shape[-1],), w[p + ".weight"], w[p + ".bias"], 1e-5)


def shift(x, s):
    """Pad 4 by replicating the border, crop at offset (dy, dx) + pad (spec: Augmentation)."""
    pad = 4
    b, c, h, wd = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    out = torch.empty_like(x)
    for i in range(b):
        dy, dx = int(s[i, 0]) + pad, int(s[i, 1]) + pad
        out[i] = xp[i, :, dy:dy + h, dx:dx + wd]
    return out


def encoder(w, obs):
    x = obs / 255.0 - 0.5
    x = F.relu(F.conv2d(x, w["encoder.conv0.weight"], w["encoder.conv0.bias"], stride=2))
    for i in (1, 2, 3):
        x = F.relu(F.conv2d(x, w[f"encoder.conv{i}.weight"], w[f"encoder.conv{i}.bias"], stride=1))
    return x.flatten(1)


def critic(w, p, h, a, init_scale):
    """MoG critic: returns (mu, sigma, log_w), each [B, K]."""
    f = layer_norm(w, p + ".trunk_ln", linear(w, p + ".trunk", h))
    x = torch.cat([f, a], 1)
    x = F.relu(layer_norm(w, p + ".ln1", linear(w, p + ".l1", x)))
    x = F.relu(layer_norm(w, p + ".ln2", linear(w, p + ".l2", x)))
    mu = linear(w, p + ".mu", x)
    sigma = init_scale * F.softplus(linear(w, p + ".scale", x)) / F.softplus(torch.zeros(())) + 1e-4
    log_w = F.log_softmax(linear(w, p + ".logits", x), 1)
    return mu, sigma, log_w


def mog_mean(m):
    mu, _, log_w = m
    return (log_w.exp() * mu).sum(1, keepdim=True)


def mog_log_prob(m, y):
    mu, sigma, log_w = m
    d = torch.distributions.Normal(mu.unsqueeze(1), sigma.unsqueeze(1))
    return torch.logsumexp(d.log_prob(y.unsqueeze(2)) + log_w.unsqueeze(1), 2)


def mog_sample(m, u, eps):
    """Component by inverse CDF of the mixture weights, then mu + sigma * eps."""
    mu, sigma, log_w = m
    cdf = torch.cumsum(log_w.exp(), 1)
    b, mm = u.shape
    out = torch.empty(b, mm)
    k = mu.shape[1]
    for i in range(b):
        for j in range(mm):
            c = min(int((cdf[i] < u[i, j]).sum()), k - 1)
            out[i, j] = mu[i, c] + sigma[i, c] * eps[i, j]
    return out


class Policy:
    def __init__(self, w, p, s):
        self.w, self.p, self.s = w, p, s

    def cond(self, h):
        if self.s["actor_input"] == "trunk":
            return torch.tanh(layer_norm(self.w, self.p + ".trunk_ln", linear(self.w, self.p + ".trunk", h)))
        return h

    def denoise(self, cond, x, sig):
        s = self.s
        smin, sd = s["sigma_min"], s["sigma_data"]
        c_skip = sd ** 2 / ((sig - smin) ** 2 + sd ** 2)
        c_out = (sig - smin) * sd / torch.sqrt(sig ** 2 + sd ** 2)
        c_in = 1.0 / torch.sqrt(sig ** 2 + sd ** 2)
        t = 250.0 * torch.log(sig + 1e-44)
        half = s["time_embed_dim"] // 2
        freqs = torch.exp(torch.arange(half) * -(math.log(10000.0) / (half - 1)))
        arg = t * freqs[None, :]
        emb = torch.cat([arg.sin(), arg.cos()], 1)
        emb = linear(self.w, self.p + ".time2", F.mish(linear(self.w, self.p + ".time1", emb)))
        y = torch.cat([c_in * x, emb, cond], 1)
        for i in range(3):
            y = F.mish(linear(self.w, f"{self.p}.hidden{i}", y))
        f = linear(self.w, self.p + ".out", y)
        return torch.clamp(c_out * f + c_skip * x, -1.0, 1.0)

    def sample(self, cond, z):
        smax = self.s["sigma_max"]
        return self.denoise(cond, smax * z, torch.full((z.shape[0], 1), smax))


def sigmas(s):
    n, smin, smax, rho = s["num_noise_levels"], s["sigma_min"], s["sigma_max"], s["rho"]
    return [(smax ** (1 / rho) + k / (n - 1) * (smin ** (1 / rho) - smax ** (1 / rho))) ** rho for k in range(n)]


def losses(w, s, batch, noise):
    """Returns dict of tensors (with graph) and h."""
    pixels = s["pixels"]
    if pixels:
        h = encoder(w, shift(batch["obs"], noise["shift_obs"]))
        with torch.no_grad():
            next_h = encoder(w, shift(batch["next_obs"], noise["shift_next"]))
    else:
        h = batch["obs"]
        next_h = batch["next_obs"]
    actor = Policy(w, "actor", s)
    with torch.no_grad():
        a_next = actor.sample(actor.cond(next_h), noise["next_action_z"])
        zt = critic(w, "critic_target", next_h, a_next, s["critic_init_scale"])
        z = mog_sample(zt, noise["target_u"], noise["target_eps"])
        y = batch["reward"] + batch["discount"] * z
    zo = critic(w, "critic", h, batch["action"], s["critic_init_scale"])
    critic_loss = -mog_log_prob(zo, y).mean()
    mean_q = mog_mean(zo).mean()
    return h, critic_loss, mean_q


def actor_losses(w, s, batch, noise, h):
    actor = Policy(w, "actor", s)
    cond = actor.cond(h)
    a_hat = actor.sample(cond, noise["actor_z"])
    q = mog_mean(critic(w, "critic", h, a_hat, s["critic_init_scale"])).mean()
    a = noise["proxy_action"] if s["proxy"] == "uniform-action" else batch["action"]
    sg = sigmas(s)
    k = noise["k"].long()
    s_k = torch.tensor([sg[i] for i in k.tolist()])[:, None]
    s_k1 = torch.tensor([sg[i + 1] for i in k.tolist()])[:, None]
    z = noise["consistency_z"]
    x_k = a + s_k * z
    x_k1 = x_k + (x_k - a) / s_k * (s_k1 - s_k)
    target = Policy(w, "actor_target", s) if s["consistency_target"] == "ema" else actor
    with torch.no_grad():
        d_t = target.denoise(target.cond(h), x_k1, s_k1)
    d = actor.denoise(cond, x_k, s_k)
    wgt = 1.0 / s_k ** 2 + 1.0 / s["sigma_data"] ** 2
    lc = (wgt * ((d - d_t) ** 2).mean(1, keepdim=True)).mean()
    eta = 0.0 if s["proxy"] == "none" else s["eta"]
    loss = -q + eta * lc
    return loss, q, lc


def step_groups(w):
    """The trainable weights by optimizer: encoder, critic, actor (sorted names)."""
    return {g: sorted(k for k in w if k.startswith(g + ".")) for g in ("encoder", "critic", "actor")}


def soft_update(w, tau):
    with torch.no_grad():
        for k in list(w):
            for tgt, onl in (("critic_target.", "critic."), ("actor_target.", "actor.")):
                if k.startswith(tgt):
                    w[k].mul_(1 - tau).add_(tau * w[onl + k[len(tgt):]])


def main():
    src, dst = sys.argv[1], sys.argv[2]
    t, meta = load(src)
    s = json.loads(meta["settings"])
    n_updates = int(s.get("updates", 1))
    w = {k: v.clone() for k, v in t.items() if not k.startswith(("batch.", "noise"))}
    batch = {k[6:]: v for k, v in t.items() if k.startswith("batch.")}
    noises = [{k[len(f"noise{u}."):]: v for k, v in t.items() if k.startswith(f"noise{u}.")}
              for u in range(n_updates)]
    if s["pixels"]:
        batch["obs"] = batch["obs"].double()
        batch["next_obs"] = batch["next_obs"].double()

    groups = step_groups(w)
    for g in groups.values():
        for k in g:
            w[k].requires_grad_(True)
    opt = {g: torch.optim.Adam([w[k] for k in ks], lr=s["lr"], betas=(s["beta1"], s["beta2"]), eps=s["eps"])
           for g, ks in groups.items() if ks}

    out = {}
    # n_updates updates, each: critic + encoder on eq. 9, then actor on eq. 6 (h detached, from
    # before the critic step), then soft updates. The losses at the initial weights (with the
    # first update's noise) and every update's gradients are written out.
    for u, noise in enumerate(noises):
        h, cl, mq = losses(w, s, batch, noise)
        if u == 0:
            al, aq, lc = actor_losses(w, s, batch, noise, h.detach())
            out.update({
                "loss.critic": cl.detach().reshape(1),
                "loss.mean_q": mq.detach().reshape(1),
                "loss.actor": al.detach().reshape(1),
                "loss.actor_q": aq.detach().reshape(1),
                "loss.consistency": lc.detach().reshape(1),
            })
        for o in opt.values():
            o.zero_grad()
        cl.backward()
        for k in groups["encoder"] + groups["critic"]:
            g = w[k].grad
            out[f"grad{u}.{k}"] = (torch.zeros_like(w[k]) if g is None else g).detach().clone()
        if "encoder" in opt:
            opt["encoder"].step()
        opt["critic"].step()
        for o in opt.values():
            o.zero_grad()
        al, _, _ = actor_losses(w, s, batch, noise, h.detach())
        al.backward()
        for k in groups["actor"]:
            g = w[k].grad
            out[f"grad{u}.{k}"] = (torch.zeros_like(w[k]) if g is None else g).detach().clone()
        opt["actor"].step()
        soft_update(w, s["tau"])
    for k, v in w.items():
        out["after." + k] = v.detach().contiguous()
    save_file(out, dst)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "bench":
        import bench_reference

        bench_reference.serve(sys.argv[2:])
    else:
        main()
