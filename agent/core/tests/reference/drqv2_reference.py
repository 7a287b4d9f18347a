"""Independent PyTorch reference for three DrQ-v2 updates, written from the DrQ-v2 paper and
release (drqv2.py: Actor, Critic, update_critic, update_actor, soft_update_params), not from
the Rust crate.

Usage: drqv2_reference.py IN.safetensors OUT.safetensors
IN holds the weights (prefixes encoder., actor., critic., critic_target.), the batch (batch.*),
the noise of each update (noise.<i>.*) and the settings in the metadata. OUT gets each update's
losses (loss.<i>.critic, loss.<i>.actor, loss.<i>.mean_q, loss.<i>.actor_q), the gradients of the
first update (grad.<name>, encoder and critic from the critic loss, actor from the actor loss)
and every weight after the last update (after.<name>). float64 on the CPU, torch.optim.Adam.
"""
import json
import sys

import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import save_file

torch.set_default_dtype(torch.float64)


def linear(w, p, x):
    return F.linear(x, w[p + ".weight"], w[p + ".bias"])


def trunk(w, p, h):
    x = linear(w, p + ".trunk", h)
    return torch.tanh(F.layer_norm(x, (x.shape[-1],), w[p + ".trunk_ln.weight"], w[p + ".trunk_ln.bias"], 1e-5))


def mlp(w, p, x):
    x = F.relu(linear(w, p + ".l1", x))
    x = F.relu(linear(w, p + ".l2", x))
    return linear(w, p + ".l3", x)


def aug(x, s, pad):
    """DrQ-v2's RandomShiftsAug as an integer crop of the replicate-padded image."""
    b, c, h, wd = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    return torch.stack([xp[i, :, pad + int(s[i, 0]):pad + int(s[i, 0]) + h,
                           pad + int(s[i, 1]):pad + int(s[i, 1]) + wd] for i in range(b)])


def encoder(w, obs):
    x = obs / 255.0 - 0.5
    x = F.relu(F.conv2d(x, w["encoder.conv0.weight"], w["encoder.conv0.bias"], stride=2))
    for i in (1, 2, 3):
        x = F.relu(F.conv2d(x, w[f"encoder.conv{i}.weight"], w[f"encoder.conv{i}.bias"]))
    return x.flatten(1)


def actor(w, h):
    return torch.tanh(mlp(w, "actor.policy", trunk(w, "actor", h)))


def critic(w, p, h, a):
    x = torch.cat([trunk(w, p, h), a], 1)
    return mlp(w, p + ".q1", x), mlp(w, p + ".q2", x)


def truncated_sample(mu, std, z, clip):
    """utils.TruncatedNormal.sample: clipped noise, clamp with a straight-through gradient."""
    eps = z * std
    if clip is not None:
        eps = torch.clamp(eps, -clip, clip)
    x = mu + eps
    clamped = torch.clamp(x, -1.0 + 1e-6, 1.0 - 1e-6)
    return x - x.detach() + clamped.detach()


def main(inp, out):
    with safe_open(inp, "pt") as f:
        st = json.loads(f.metadata()["settings"])
        t = {k: f.get_tensor(k) for k in f.keys()}
    w = {k: v.clone().requires_grad_(True) for k, v in t.items()
         if k.split(".")[0] in ("encoder", "actor", "critic")}
    target = {k: v.clone() for k, v in t.items() if k.startswith("critic_target.")}
    groups = {g: [v for k, v in sorted(w.items()) if k.startswith(g + ".")]
              for g in ("encoder", "actor", "critic")}
    opt = {g: torch.optim.Adam(ps, lr=st["lr"], betas=(st["beta1"], st["beta2"]), eps=st["eps"])
           for g, ps in groups.items() if ps}
    pixels = st["pixels"]

    def enc(x):
        return encoder(w, x.double()) if pixels else x

    wt = dict(w)
    res = {}
    for i in range(st["updates"]):
        n = lambda k: t[f"noise.{i}.{k}"]  # noqa: E731
        obs, next_obs = t["batch.obs"], t["batch.next_obs"]
        if pixels:
            obs, next_obs = aug(obs.double(), n("shift_obs"), st["pad"]), aug(next_obs.double(), n("shift_next"), st["pad"])
        std, clip = st["std"], st["clip"]
        # update_critic
        h = enc(obs)
        with torch.no_grad():
            next_h = enc(next_obs)
            next_a = truncated_sample(actor(w, next_h), std, n("next_z"), clip)
            wt.update(target)
            t1, t2 = critic(wt, "critic_target", next_h, next_a)
            y = t["batch.reward"] + t["batch.discount"] * torch.min(t1, t2)
        q1, q2 = critic(w, "critic", h, t["batch.action"])
        closs = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        for g in ("encoder", "critic"):
            if g in opt:
                opt[g].zero_grad(set_to_none=True)
        closs.backward()
        if i == 0:
            for k, v in w.items():
                if k.split(".")[0] in ("encoder", "critic") and v.grad is not None:
                    res[f"grad.{k}"] = v.grad.detach().clone()
        opt["critic"].step()
        if "encoder" in opt:
            opt["encoder"].step()
        # update_actor
        hd = h.detach()
        a = truncated_sample(actor(w, hd), std, n("actor_z"), clip)
        qa1, qa2 = critic(w, "critic", hd, a)
        q = torch.min(qa1, qa2).mean()
        aloss = -q
        opt["actor"].zero_grad(set_to_none=True)
        aloss.backward()
        if i == 0:
            for k, v in w.items():
                if k.startswith("actor."):
                    res[f"grad.{k}"] = v.grad.detach().clone()
        opt["actor"].step()
        # soft update of the target critic
        with torch.no_grad():
            for k in target:
                target[k] = st["tau"] * w["critic." + k[len("critic_target."):]] + (1 - st["tau"]) * target[k]
        res[f"loss.{i}.critic"] = closs.detach().reshape(1)
        res[f"loss.{i}.actor"] = aloss.detach().reshape(1)
        res[f"loss.{i}.mean_q"] = q1.detach().mean().reshape(1)
        res[f"loss.{i}.actor_q"] = q.detach().reshape(1)
    for k, v in list(w.items()) + list(target.items()):
        res[f"after.{k}"] = v.detach().clone().contiguous()
    save_file({k: v.double().contiguous() for k, v in res.items()}, out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
